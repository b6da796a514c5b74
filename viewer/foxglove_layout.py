"""A Foxglove layout with the views of the Rerun dashboard (:mod:`viewer.blueprint`), on
the channels of :mod:`viewer.foxglove_topics`.

One tab per rig: position, velocity and acceleration with the references and every
method; each method's errors; the rolling MSE and STD per method (each legend shows the
value at the playback time, the reading the Rerun dashboard's bar charts give); a table
of the current figures (with the sample time they are of) and the rig's log. A rig with
a position loop gets a second tab. Each method has its colour and name of the Rerun
dashboard (:func:`viewer.style.method_color`, in method order).
"""

from __future__ import annotations

import json
from pathlib import Path

import foxglove.layouts as fl

from estimators import QUANTITIES

from . import foxglove_topics as fx
from . import style

_REFERENCES = (("analytic", style.ANALYTIC), ("truth", style.TRUTH))


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def _series(path: str, label: str, rgb, width: float = style.EST_WIDTH) -> fl.PlotSeries:
    return fl.PlotSeries(value=path, label=label, color=_hex(rgb), line_size=width)


def _plot(title: str, series: list[fl.PlotSeries], values: bool = False) -> fl.PlotPanel:
    config = fl.PlotConfig(
        paths=series, show_legend=True, legend_display="floating", y_axis_label=title
    )
    if values:
        config.show_plot_values_in_legend = True
    return fl.PlotPanel(title=title, config=config)


def _row(*panels, proportions: list[float] | None = None) -> fl.SplitContainer:
    shares = proportions or [1.0] * len(panels)
    items = [fl.SplitItem(content=p, proportion=s) for p, s in zip(panels, shares, strict=True)]
    return fl.SplitContainer(direction="row", items=items)


def _column(*rows, proportions: list[float]) -> fl.SplitContainer:
    items = [fl.SplitItem(content=r, proportion=s) for r, s in zip(rows, proportions, strict=True)]
    return fl.SplitContainer(direction="column", items=items)


def rig_tab(rig: str, methods: list[str]) -> fl.SplitContainer:
    """The dashboard of one rig."""
    pos, est = fx.rig_topic(rig, "position"), fx.rig_topic(rig, "estimates")
    met = fx.rig_topic(rig, "metrics")
    colors = [style.method_color(i) for i in range(len(methods))]
    refs = lambda part: [  # noqa: E731
        _series(f"{pos}.{r}.{part}", r, c, style.REF_WIDTH) for r, c in _REFERENCES
    ]
    signals = [
        _plot(
            "position (m)",
            [_series(f"{pos}.measured", "measured", style.MEASURED), *refs("position")],
        )
    ]
    for q in QUANTITIES:
        ests = [
            _series(f"{est}.methods.{m}.{q}", m, c) for m, c in zip(methods, colors, strict=True)
        ]
        signals.append(_plot(f"{q} ({fx.QUANTITY_UNIT[q]})", refs(q) + ests))
    errors = [
        _plot(
            f"{q} error ({fx.QUANTITY_UNIT[q]})",
            [
                _series(f"{est}.methods.{m}.{q}_error", m, c)
                for m, c in zip(methods, colors, strict=True)
            ],
        )
        for q in QUANTITIES
    ]
    stats = [
        _plot(
            f"rolling {s.upper()} of {q} error",
            [
                _series(f"{met}.methods.{m}.{q}.{s}", m, c)
                for m, c in zip(methods, colors, strict=True)
            ],
            values=True,
        )
        for s in ("mse", "std")
        for q in QUANTITIES
    ]
    table = fl.TablePanel(
        title="current figures (t: the sample time they are of)",
        config=fl.TableConfig(topic_path=f"{met}.table"),
    )
    log = fl.LogPanel(title="log", config=fl.LogConfig(topic_to_render=fx.rig_topic(rig, "log")))
    return _column(
        _row(*signals),
        _row(*errors),
        _row(*stats),
        _row(table, log, proportions=[2, 1]),
        proportions=[3, 2, 2, 3],
    )


def loop_tab(rig: str) -> fl.SplitContainer:
    """The tab of a rig's position loop: command, sliding variable, tracking error, the
    loop's figures."""
    loop = fx.rig_topic(rig, "loop")
    plots = [
        _plot(f"{what} ({unit})", [_series(f"{loop}.{key}", what, style.MEASURED)])
        for key, what, unit in (
            ("u", "valve command u", "V"),
            ("sigma", "sliding variable sigma", "m/s"),
            ("e", "tracking error e", "m"),
        )
    ]
    figures = fl.RawMessagesPanel(
        title="loop figures",
        config=fl.RawMessagesConfig(topic_path=fx.rig_topic(rig, "loop_figures")),
    )
    return _column(_row(*plots[:2]), _row(plots[2], figures), proportions=[1, 1])


def build(rigs: list[str], methods: list[str], loops: list[str] = ()) -> fl.Layout:
    """A tab per rig (and one per rig of ``loops`` after it), the service's log last."""
    tabs = []
    for rig in rigs:
        tabs.append(fl.TabItem(title=rig, content=rig_tab(rig, methods)))
        if rig in loops:
            tabs.append(fl.TabItem(title=f"{rig} loop", content=loop_tab(rig)))
    service = fl.LogPanel(title="service log", config=fl.LogConfig(topic_to_render=fx.SERVICE_LOG))
    tabs.append(fl.TabItem(title="service log", content=service))
    return fl.Layout(content=fl.TabContainer(tabs=tabs))


def topics_of(layout: dict) -> set[str]:
    """Every channel a layout's panels read (from its JSON), for checks."""
    out: set[str] = set()

    def walk(node) -> None:
        if isinstance(node, dict):
            for key, v in node.items():
                if key in ("value", "topicPath", "topicToRender") and isinstance(v, str):
                    out.add(v if key == "topicToRender" else _topic(v))
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(layout)
    return out


def _topic(path: str) -> str:
    """The topic of a message path: what comes before its first field (``.``)."""
    head, rest = path[:1], path[1:]
    return head + rest.split(".", 1)[0]


def save(path: str | Path, rigs: list[str], methods: list[str], loops: list[str] = ()) -> Path:
    """Write the layout as JSON (the file the Foxglove app imports)."""
    path = Path(path)
    text = build(rigs, methods, loops).to_json()
    path.write_text(json.dumps(json.loads(text), indent=2) + "\n")
    return path
