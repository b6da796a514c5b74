"""Parameter specifications and their validation, shared by every method.

A window-like parameter (``H``, ``T``) may be given in seconds (``H=0.1``) or in
samples (``H_samples=100``); :func:`resolve` turns either into both, checks the
allowed range and raises :class:`ValueError` naming the parameter otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

MAX_COEFFICIENTS = 20_000  # the longest "coefficients" parameter (FIR taps)


class ParamKind(StrEnum):
    """What a parameter's value is (a string too: ``ParamKind.WINDOW == "window"``)."""

    WINDOW = "window"  # a duration held as a whole number of samples
    FLOAT = "float"
    INT = "int"
    CHOICE = "choice"
    FLOATS = "floats"  # a tuple of ``length`` positive floats (gains)
    COEFFICIENTS = "coefficients"  # 1 to MAX_COEFFICIENTS finite floats (FIR taps)


@dataclass(frozen=True)
class Param:
    """One tunable parameter of a method.

    ``kind`` (a :class:`ParamKind`, or its string) is ``window`` (a duration held as a
    whole number of samples, default and bounds in samples), ``float``, ``int``,
    ``choice``, ``floats`` (a tuple of ``length`` positive floats, e.g. gains) or
    ``coefficients`` (a tuple of 1 to ``MAX_COEFFICIENTS`` finite floats of any sign,
    e.g. fitted FIR taps).
    """

    name: str
    kind: ParamKind
    default: Any
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    unit: str = ""
    doc: str = ""
    length: int | None = None  # for "floats"
    tunable: bool = True  # False: not searched (another's alternative spelling, a bank's size)

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", ParamKind(self.kind))  # ValueError if unknown

    def range_text(self, h: float | None = None) -> str:
        if self.kind == ParamKind.WINDOW:
            return f"{self.name}_samples in [{int(self.low)}, {int(self.high)}]" + (
                f" (i.e. {self.name} in [{self.low * h:g}, {self.high * h:g}] s)" if h else ""
            )
        if self.kind == ParamKind.CHOICE:
            return f"one of {', '.join(self.choices)}"
        if self.kind == ParamKind.FLOATS:
            return f"{self.length} finite values > 0"
        if self.kind == ParamKind.COEFFICIENTS:
            return f"1 to {MAX_COEFFICIENTS} finite values"
        return f"[{self.low:g}, {self.high:g}]" + (f" {self.unit}" if self.unit else "")


def shortened(params: Mapping[str, Any]) -> dict[str, Any]:
    """``params`` for a log line: a long sequence (fitted taps) as ``"<N values>"``."""
    return {
        k: f"<{len(v)} values>" if isinstance(v, (tuple, list)) and len(v) > 4 else v
        for k, v in params.items()
    }


def short_text(params: Mapping[str, Any]) -> str:
    """``k=v, ...`` for a log line (floats to 4 figures, long sequences shortened)."""
    return ", ".join(
        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in shortened(params).items()
    )


def check_h(h: float) -> float:
    """Validate the sampling period ``h`` (s)."""
    try:
        h = float(h)
    except (TypeError, ValueError):
        raise ValueError(f"h must be a number of seconds > 0, got {h!r}") from None
    if not math.isfinite(h) or h <= 0.0:
        raise ValueError(f"h must be a finite number of seconds > 0, got {h!r}")
    return h


def _finite_number(name: str, value: Any, allowed: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a number in {allowed}, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in {allowed}, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, in {allowed}, got {value!r}")
    return x


def resolve(
    method: str, specs: tuple[Param, ...], h: float, given: Mapping[str, Any]
) -> dict[str, Any]:
    """Resolve user parameters against ``specs`` for sampling period ``h`` (s).

    Returns a dict with every parameter; a window parameter ``X`` appears as both
    ``X`` (s) and ``X_samples`` (int).
    """
    h = check_h(h)
    known = {}
    for p in specs:
        known[p.name] = p
        if p.kind == ParamKind.WINDOW:
            known[p.name + "_samples"] = p
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise ValueError(
            f"unknown parameter {unknown[0]!r} for method {method!r}; "
            f"allowed: {', '.join(sorted(known))}"
        )
    out: dict[str, Any] = {"h": h}
    for p in specs:
        allowed = p.range_text(h)
        if p.kind == ParamKind.WINDOW:
            n = _window_samples(p, h, given, allowed)
            out[p.name] = n * h
            out[p.name + "_samples"] = n
        else:
            out[p.name] = _CHECKS.get(p.kind, _number)(p, given.get(p.name, p.default), allowed)
    return out


def _window_samples(p: Param, h: float, given: Mapping[str, Any], allowed: str) -> int:
    """A window given as ``X`` (s, a whole number of samples of ``h``), as ``X_samples``
    or by its default; its length in samples, within the parameter's range."""
    secs, samp = given.get(p.name), given.get(p.name + "_samples")
    if secs is not None and samp is not None:
        raise ValueError(f"give {p.name} (s) or {p.name}_samples, not both")
    if secs is not None:
        x = _finite_number(p.name, secs, allowed)
        n = round(x / h)
        if abs(n * h - x) > 1e-6 * max(x, h):
            raise ValueError(
                f"{p.name} = {x:g} s is not a whole number of samples of h = {h:g} s; "
                f"allowed: {allowed}"
            )
        label = p.name
    elif samp is not None:
        x = _finite_number(p.name + "_samples", samp, allowed)
        if x != round(x):
            raise ValueError(f"{p.name}_samples must be a whole number, got {samp!r}")
        n, label = int(x), p.name + "_samples"
    else:
        n, label = int(p.default), p.name
    if not (p.low <= n <= p.high):
        raise ValueError(f"{label} out of range: must satisfy {allowed}, got {n} samples")
    return n


def _choice(p: Param, v: Any, allowed: str) -> Any:
    if v not in p.choices:
        raise ValueError(f"{p.name} must be {allowed}, got {v!r}")
    return v


def _floats(p: Param, v: Any, allowed: str) -> tuple[float, ...]:
    """``p.length`` finite positive numbers."""
    try:
        vals = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"{p.name} must be {allowed}, got {v!r}") from None
    if len(vals) != p.length or not all(math.isfinite(x) and x > 0 for x in vals):
        raise ValueError(f"{p.name} must be {allowed}, got {v!r}")
    return vals


def _coefficients(p: Param, v: Any, allowed: str) -> tuple[float, ...]:
    """1 .. :data:`MAX_COEFFICIENTS` finite numbers (a filter's taps)."""
    if isinstance(v, (str, bytes)):
        raise ValueError(f"{p.name} must be {allowed}, got a string")
    try:
        vals = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"{p.name} must be {allowed}, got {v!r:.80}") from None
    if not 1 <= len(vals) <= MAX_COEFFICIENTS or not all(map(math.isfinite, vals)):
        raise ValueError(f"{p.name} must be {allowed}, got {len(vals)} value(s)")
    return vals


def _number(p: Param, v: Any, allowed: str) -> float | int:
    """A finite number in ``[p.low, p.high]`` (a whole one for an integer parameter)."""
    v = _finite_number(p.name, v, allowed)
    if p.kind == ParamKind.INT:
        if v != round(v):
            raise ValueError(f"{p.name} must be a whole number in {allowed}, got {v!r}")
        v = int(v)
    if not (p.low <= v <= p.high):
        raise ValueError(f"{p.name} out of range: must be in {allowed}, got {v!r}")
    return v


_CHECKS = {
    ParamKind.CHOICE: _choice,
    ParamKind.FLOATS: _floats,
    ParamKind.COEFFICIENTS: _coefficients,
}
