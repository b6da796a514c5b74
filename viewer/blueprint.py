"""The dashboard: one tab per rig with position, velocity, acceleration, errors,
rolling MSE/STD, a table of the current figures and bar charts of the rolling MSE.

Entity paths come from :mod:`viewer.entities`, never re-spelled here.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb
from rerun import bindings
from rerun.blueprint.archetypes import ContainerBlueprint, ViewportBlueprint

from . import entities as ent

LIVE_WINDOW = 10.0  # s of sample time shown by a live view


def _series(origin: str, name: str, live_window: float | None) -> rrb.TimeSeriesView:
    ranges = None
    if live_window:
        ranges = rrb.VisibleTimeRange(
            ent.TIMELINE,
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-live_window),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
    return rrb.TimeSeriesView(
        origin=origin, name=name, time_ranges=ranges, plot_legend=rrb.PlotLegend(visible=True)
    )


def rig_view(rig: str, live_window: float | None = None) -> rrb.Container:
    """The dashboard of one rig."""
    root = ent.rig_root(rig)
    q_unit = {"velocity": "m/s", "acceleration": "m/s²"}
    signals = [_series(f"{root}/position", "position (m)", live_window)] + [
        _series(f"{root}/{q}", f"{q} ({q_unit[q]})", live_window) for q in ent.QUANTITIES
    ]
    errors = [
        _series(f"{root}/error/{q}", f"{q} error ({q_unit[q]})", live_window)
        for q in ent.QUANTITIES
    ]
    stats = [
        _series(f"{root}/metrics/{s}/{q}", f"rolling {s.upper()} of {q} error", live_window)
        for s in ent.STATS
        for q in ent.QUANTITIES
    ]
    now = [
        rrb.TextDocumentView(origin=ent.summary(rig), name="current figures"),
        *[
            rrb.BarChartView(
                origin=ent.bars(rig, q),
                name=f"rolling MSE, {q}",
                plot_legend=rrb.PlotLegend(visible=True),  # a bar per method: its name
            )
            for q in ent.QUANTITIES
        ],
        rrb.TextLogView(origin=ent.log(rig), name="log"),
    ]
    return rrb.Vertical(
        rrb.Horizontal(*signals),
        rrb.Horizontal(*errors),
        rrb.Horizontal(*stats),
        rrb.Horizontal(*now, column_shares=[2, 1, 1, 1]),
        row_shares=[3, 2, 2, 4],
        name=rig,
    )


def loop_view(rig: str, live_window: float | None = None) -> rrb.Container:
    """The tab of a rig's position loop: command, sliding variable, tracking error, the
    loop's current figures and the rig's log."""
    views = [
        _series(ent.loop(rig, name), f"{what} ({unit})", live_window)
        for name, (what, unit) in ent.LOOP_SIGNALS.items()
    ]
    return rrb.Vertical(
        rrb.Horizontal(*views[:2]),
        rrb.Horizontal(
            views[2],
            rrb.TextDocumentView(origin=ent.loop(rig, "summary"), name="loop figures"),
            rrb.TextLogView(origin=ent.log(rig), name="log"),
            column_shares=[2, 1, 1],
        ),
        name=f"{rig} loop",
    )


def build(rigs: list[str], live_window: float | None = None) -> rrb.Blueprint:
    """A tab per rig (``live_window`` s scrolling window when live; whole range if None)."""
    tabs = [rig_view(r, live_window) for r in rigs] or [
        rrb.TextLogView(origin=ent.log(None), name="waiting for rigs")
    ]
    return rrb.Blueprint(
        rrb.Tabs(*tabs) if len(tabs) > 1 else tabs[0],
        rrb.TimePanel(timeline=ent.TIMELINE),
        rrb.SelectionPanel(expanded=False),
        collapse_panels=False,
    )


def view_origins(bp: rrb.Blueprint) -> list[str]:
    """Every view's origin entity path, depth first (for checks against a recording)."""
    out: list[str] = []

    def walk(node) -> None:
        if hasattr(node, "origin"):
            out.append(str(node.origin).strip("/"))
        for child in getattr(node, "contents", None) or []:
            if not isinstance(child, str):
                walk(child)

    walk(bp.root_container)
    return out


def save(path: str | Path, rigs: list[str], live_window: float | None = None) -> Path:
    """Write the blueprint as a ``.rbl`` file."""
    path = Path(path)
    build(rigs, live_window).save("derivscope", path)
    return path


class BlueprintStream:
    """The dashboard sent with a recording one rig at a time, into one blueprint store.

    :func:`build` makes the whole blueprint; resending it for every new rig costs
    O(rigs) each time (at 160 rigs ~1 s of CPU and ~10 MB of file per send, and the SDK
    keeps ~20 MB per send). Here each rig's tab is logged once, then only the root
    ``Tabs`` container's list of tabs is logged again, at the next step of the
    ``blueprint`` timeline; the viewer shows the latest. ~6 ms and ~66 kB per new rig.

    Uses rerun-sdk's own building blocks of ``send_blueprint`` (a blueprint stream with
    a memory sink, ``Container._log_to_stream``), kept in this one class.
    """

    def __init__(self, rec: rr.RecordingStream, live_window: float | None = None) -> None:
        self.rec = rec
        self.live_window = live_window
        self._stream = rr.RecordingStream._from_native(
            bindings.new_blueprint(
                application_id=rec.get_application_id() or "derivscope",
                make_default=False,
                make_thread_default=False,
                default_enabled=True,
            )
        )
        self._storage = self._stream.memory_recording().storage
        self._root = uuid.uuid4()
        self._tabs: list[str] = []
        self._rigs: set[str] = set()
        self._loops: set[str] = set()
        self._tab_of: dict[str, str] = {}
        self._step = 0

    def add(self, rigs: list[str]) -> None:
        """Send the tabs of the rigs not sent yet (in order) and the new list of tabs."""
        new = [r for r in rigs if r not in self._rigs]
        if not new:
            return
        self._stream.set_time("blueprint", sequence=self._step)
        for rig in new:
            tab = rig_view(rig, self.live_window)
            tab._log_to_stream(self._stream)
            self._tabs.append(tab.blueprint_path())
            self._tab_of[rig] = tab.blueprint_path()
            self._rigs.add(rig)
        self._send_tabs()

    def add_loop(self, rig: str) -> None:
        """A tab for the rig's position loop, right after the rig's own tab."""
        if rig in self._loops or rig not in self._rigs:
            return
        self._loops.add(rig)
        self._stream.set_time("blueprint", sequence=self._step)
        tab = loop_view(rig, self.live_window)
        tab._log_to_stream(self._stream)
        self._tabs.insert(self._tabs.index(self._tab_of[rig]) + 1, tab.blueprint_path())
        self._send_tabs()

    def _send_tabs(self) -> None:
        self._stream.log(
            f"container/{self._root}",
            ContainerBlueprint(container_kind="tabs", contents=self._tabs),
        )
        if self._step == 0:
            self._stream.log("viewport", ViewportBlueprint(root_container=self._root.bytes))
            rrb.TimePanel(timeline=ent.TIMELINE)._log_to_stream(self._stream)
            rrb.SelectionPanel(expanded=False)._log_to_stream(self._stream)
        self._step += 1
        bindings.send_blueprint(self._storage, True, True, recording=self.rec.to_native())


def attach_blueprint(recorder, live_window: float | None = None) -> None:
    """Send the dashboard with the recording, a tab more whenever a new rig appears."""
    stream = BlueprintStream(recorder.rec, live_window)
    recorder.on_new_rig = stream.add
    recorder.on_new_loop = stream.add_loop
