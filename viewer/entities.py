"""Rerun entity layout and timeline: the one place they are spelled.

One entity per dashboard view; each holds its traces as the series of one 2-D scalar
column (names and colours from :mod:`viewer.style`), so a rig costs a handful of
``send_columns`` per flush and the views share one time column each:

* ``rig/<rig>/position``: measured, analytic, truth (m)
* ``rig/<rig>/velocity``, ``rig/<rig>/acceleration``: analytic, truth, then every method
* ``rig/<rig>/error/<quantity>``: every method (estimate minus the primary reference)
* ``rig/<rig>/metrics/<mse|std>/<quantity>``: every method (rolling figures)
* ``rig/<rig>/loop/<command|sliding|tracking>`` and ``rig/<rig>/loop/summary``: what
  the rig's position loop did (rigs that publish it: ``rig --feedback``)
* ``rig/<rig>/summary`` (markdown table), ``rig/<rig>/bars/<quantity>/<method>`` (one bar
  each: its place in method order and its colour static), ``rig/<rig>/log``
"""

from __future__ import annotations

from estimators import QUANTITIES  # noqa: F401 - one view per estimated derivative

TIMELINE = "time"  # sample time, a duration in s
STATS = ("mse", "std")
SIGNALS = ("analytic", "truth")  # analytic: the reference trajectory's own derivatives
POSITION_SERIES = ("measured", *SIGNALS)


def rig_root(rig: str) -> str:
    return f"rig/{rig}"


def position(rig: str) -> str:
    """Series :data:`POSITION_SERIES`."""
    return f"rig/{rig}/position"


def derivative(rig: str, quantity: str) -> str:
    """Series :data:`SIGNALS` then the methods, in configuration order."""
    return f"rig/{rig}/{quantity}"


def derivative_series(methods: list[str]) -> list[str]:
    return [*SIGNALS, *methods]


def error(rig: str, quantity: str) -> str:
    """One series per method."""
    return f"rig/{rig}/error/{quantity}"


def metric(rig: str, stat: str, quantity: str) -> str:
    """One series per method: rolling ``stat`` of the ``quantity`` error."""
    return f"rig/{rig}/metrics/{stat}/{quantity}"


#: the loop's signals: entity name -> (what it is, unit)
LOOP_SIGNALS = {
    "command": ("valve command u", "V"),
    "sliding": ("sliding variable sigma", "m/s"),
    "tracking": ("tracking error e", "m"),
}


def loop(rig: str, signal: str) -> str:
    """One of :data:`LOOP_SIGNALS` (one series), or ``summary`` (markdown)."""
    return f"rig/{rig}/loop/{signal}"


def summary(rig: str) -> str:
    """Markdown table of the current figures per method."""
    return f"rig/{rig}/summary"


def bars(rig: str, quantity: str, method: str | None = None) -> str:
    """Bar charts of the current rolling MSE (``method``: that method's bar; the view's
    origin without it)."""
    return f"rig/{rig}/bars/{quantity}" + (f"/{method}" if method else "")


def log(rig: str | None) -> str:
    """Text log (rig events and warnings) of a rig, or of the service."""
    return f"rig/{rig}/log" if rig else "service/log"
