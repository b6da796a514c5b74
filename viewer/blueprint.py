"""The dashboard: one tab per rig with position, velocity, acceleration, errors,
rolling MSE/STD, a table of the current figures and bar charts of the rolling MSE.

Entity paths come from :mod:`service.entities`, never re-spelled here.
"""

from __future__ import annotations

from pathlib import Path

import rerun.blueprint as rrb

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
                plot_legend=rrb.PlotLegend(visible=False),  # bars in table order and colour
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


def attach_blueprint(recorder, live_window: float | None = None) -> None:
    """Send the dashboard with the recording, again whenever a new rig appears."""

    def send(rigs: list[str]) -> None:
        recorder.rec.send_blueprint(build(rigs, live_window), make_active=True, make_default=True)

    recorder.on_new_rig = send
    send(recorder.rigs)
