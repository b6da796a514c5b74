"""Rerun entity paths and timeline: the one place they are spelled.

The service logs under these names and the dashboard (viewer/) points at them.
"""

from __future__ import annotations

TIMELINE = "time"  # sample time, a duration in s
QUANTITIES = ("velocity", "acceleration")
STATS = ("mse", "std")
SIGNALS = ("reference", "truth")  # reference = analytic derivative of y_ref


def rig_root(rig: str) -> str:
    return f"rig/{rig}"


def position(rig: str, which: str) -> str:
    """``which`` in measured, reference, truth."""
    return f"rig/{rig}/position/{which}"


def derivative(rig: str, quantity: str, which: str) -> str:
    """``quantity`` velocity/acceleration; ``which`` reference, truth or a method name."""
    return f"rig/{rig}/{quantity}/{which}"


def error(rig: str, quantity: str, method: str) -> str:
    return f"rig/{rig}/error/{quantity}/{method}"


def metric(rig: str, stat: str, quantity: str, method: str) -> str:
    return f"rig/{rig}/metrics/{stat}/{quantity}/{method}"


def summary(rig: str) -> str:
    """Markdown table of the current figures per method."""
    return f"rig/{rig}/summary"


def bars(rig: str, quantity: str, method: str | None = None) -> str:
    """Bar charts of the current rolling MSE: one bar per method, in method order."""
    return f"rig/{rig}/bars/{quantity}" + (f"/{method}" if method else "")


def log(rig: str | None) -> str:
    """Text log (rig events and warnings) of a rig, or of the service."""
    return f"rig/{rig}/log" if rig else "service/log"
