"""The box the tuner searches: one interval (or set of choices) per parameter, made
from the method's registry parameters, widened or narrowed by ``--bounds``, and what a
chosen value on its edge means.

Windows and positive scales are log-scaled, shape parameters linear, integers and
choices enumerated; tuples (gains, taps) are not searched. The Jacobi family's
``theta`` is searched as the delay it gives, in whole samples ``D <= max_delay / h``
(``theta = 1 - 2 D / T``), a smoother's ``lag`` likewise; with no delay budget both
stay at their delay-free value (``theta = 1``, ``lag = 0``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import estimators
from estimators.params import ParamKind

from .objective import DELAY, MAX_WINDOW

RATIO_SPAN = 1e6  # a ratio_only numerator searched over default / this .. default x this


class BoundKind(StrEnum):
    """How a search coordinate maps the unit interval to a parameter value."""

    WINDOW = "window"  # whole samples, log-spaced
    FLOAT = "float"  # a positive scale, log-spaced
    LINEAR = "linear"  # a shape parameter (may be <= 0), linear
    INT = "int"  # every whole number of the interval
    CHOICE = "choice"  # every choice
    DELAY = "delay"  # whole samples of delay, linear, within the user's budget


WHOLE = (BoundKind.WINDOW, BoundKind.DELAY)  # continuous in the search, rounded to samples
ENUMERATED = (BoundKind.CHOICE, BoundKind.INT)
LOG = (BoundKind.WINDOW, BoundKind.FLOAT)


@dataclass(frozen=True)
class Bounds:
    """The search interval (or choices) of one parameter, and the estimator's limits."""

    name: str
    kind: BoundKind
    low: float = 0.0
    high: float = 0.0
    choices: tuple = ()
    limit_low: float = -math.inf  # the estimator's own range
    limit_high: float = math.inf

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", BoundKind(self.kind))

    def contains(self, v: Any) -> bool:
        if self.kind == BoundKind.CHOICE:
            return v in self.choices
        return self.low <= v <= self.high

    def values(self) -> list:
        """Every value of an enumerated dimension."""
        if self.kind == BoundKind.CHOICE:
            return list(self.choices)
        return list(range(int(self.low), int(self.high) + 1))

    @property
    def enumerated(self) -> bool:
        return self.kind in ENUMERATED

    def at(self, u: float) -> Any:
        """The parameter value at unit coordinate ``u``."""
        u = min(max(float(u), 0.0), 1.0)
        if self.enumerated:
            vals = self.values()
            return vals[min(int(u * len(vals)), len(vals) - 1)]
        lo, hi = float(self.low), float(self.high)
        if self.kind in LOG and lo > 0:
            x = math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))
        else:
            x = lo + u * (hi - lo)
        if self.kind in WHOLE:
            return int(min(max(round(x), lo), hi))
        return x

    def unit(self, v: Any) -> float:
        """The unit coordinate of value ``v`` (inverse of :meth:`at`)."""
        if self.enumerated:
            vals = self.values()
            return (vals.index(v) + 0.5) / len(vals) if v in vals else 0.5
        lo, hi = float(self.low), float(self.high)
        if hi <= lo:
            return 0.0
        v = min(max(float(v), lo), hi)
        if self.kind in LOG and lo > 0:
            return (math.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo))
        return (v - lo) / (hi - lo)

    def edge(self, v: Any) -> str | None:
        """``"lower"``/``"upper"`` when ``v`` sits on that edge of a continuous box."""
        if self.enumerated or self.high <= self.low:
            return None
        if self.kind in WHOLE:  # whole samples: within half of one
            lower, upper = v <= self.low + 0.5, v >= self.high - 0.5
        else:  # in the unit coordinate: relative to the box (a box of 1e-14 .. 1e-8 too)
            u = self.unit(v)
            lower, upper = u <= 1e-9, u >= 1.0 - 1e-9
        return "lower" if lower else "upper" if upper else None


def _param_bounds(p, method: str, delayed: bool, hi_window: int, max_lag: int, noise_var):
    """The box of one registry parameter ``p`` (None: not searched)."""
    lim = dict(limit_low=p.low, limit_high=p.high)
    if p.kind == ParamKind.WINDOW:
        name = p.name + "_samples"
        if delayed and p.name == "lag":
            return Bounds(name, BoundKind.DELAY, 0, max_lag, limit_low=0, limit_high=p.high)
        hi = min(p.high, MAX_WINDOW, max(p.low, hi_window))
        return Bounds(name, BoundKind.WINDOW, p.low, hi, **lim)
    if method == "algebraic" and p.name == "theta":
        if max_lag == 0:  # theta < 1 makes the estimate late: held at 1 (delay-free)
            return None
        return Bounds(DELAY, BoundKind.DELAY, 0, max_lag, limit_low=0, limit_high=max_lag)
    if p.kind == ParamKind.FLOAT and p.default > 0 and p.low > 0:  # a scale: log
        centre = p.default
        if p.unit == "m^2" and noise_var:  # a measurement variance: around the data's
            centre = min(max(noise_var, p.low), p.high)
        lo, hi = max(p.low, centre / 1e3), min(p.high, centre * 1e3)
        return Bounds(p.name, BoundKind.FLOAT, lo, hi, **lim)
    if p.kind == ParamKind.FLOAT:  # a shape parameter (may be <= 0): linear
        return Bounds(p.name, BoundKind.LINEAR, p.low, min(p.high, p.low + 10.0), **lim)
    if p.kind == ParamKind.INT:
        return Bounds(p.name, BoundKind.INT, p.low, min(p.high, p.low + 3), **lim)
    if p.kind == ParamKind.CHOICE:
        return Bounds(p.name, BoundKind.CHOICE, choices=p.choices)
    return None


def search_bounds(
    method: str,
    h: float,
    n: int,
    start_index: int,
    max_delay: float = 0.0,
    overrides: dict[str, tuple[float, float]] | None = None,
    noise_var: float | None = None,
) -> list[Bounds]:
    """The box the tuner searches for ``method`` on ``n`` samples scored from
    ``start_index``: windows up to the samples before scoring starts (a setting whose
    estimate has not filled by then scores as not finite); ``overrides`` (by the
    tuner's parameter name) replace an interval, within the estimator's limits; a
    measurement variance (unit m^2) is searched around ``noise_var`` (m^2) if given."""
    overrides = dict(overrides or {})
    max_lag = int(round(max_delay / h))
    cls = estimators.method_class(method)
    delayed = bool(getattr(cls, "delayed", False))
    held = fixed_params(method, noise_var, overrides)
    ratio = getattr(cls, "ratio_only", None) if held else None
    hi_window = max(start_index, n // 4)
    out = []
    for p in estimators.param_specs(method):
        if not p.tunable or p.name in held:
            continue
        if ratio and p.name == ratio[0]:  # the ratio's whole range, by itself
            lo, hi = max(p.low, p.default / RATIO_SPAN), min(p.high, p.default * RATIO_SPAN)
            out.append(Bounds(p.name, BoundKind.FLOAT, lo, hi, limit_low=p.low, limit_high=p.high))
            continue
        b = _param_bounds(p, method, delayed, hi_window, max_lag, noise_var)
        if b is not None:
            out.append(b)
    return _overridden(method, out, overrides)


def _overridden(method: str, box: list[Bounds], overrides: dict) -> list[Bounds]:
    """``box`` with the ``--bounds`` intervals ``overrides`` (by name) in place."""
    out = list(box)
    for i, b in enumerate(out):
        if b.name in overrides:
            lo, hi = overrides.pop(b.name)
            if not (b.limit_low <= lo < hi <= b.limit_high):
                raise ValueError(
                    f"--bounds {method}.{b.name}={lo:g}:{hi:g}: needs low < high within "
                    f"the estimator's range [{b.limit_low:g}, {b.limit_high:g}]"
                )
            out[i] = Bounds(b.name, b.kind, lo, hi, b.choices, b.limit_low, b.limit_high)
    if overrides:
        names = ", ".join(b.name for b in out if not b.enumerated)
        raise ValueError(f"--bounds: {method} has no {', '.join(overrides)} (it has: {names})")
    return out


def fixed_params(
    method: str, noise_var: float | None, overrides: dict | None = None
) -> dict[str, Any]:
    """What the tuner holds rather than searches: for a method whose estimate depends on
    two parameters only through their ratio (``Estimator.ratio_only``, a Kalman model's
    ``q / r``), the denominator, a measurement variance, at the data's own ``noise_var``
    (m^2; the other is searched over the ratio's whole range), unless ``overrides`` (the
    ``--bounds`` by parameter name) asks for it searched. Searching both would only
    move the pair along the ratio, to an edge of the denominator's box that does not
    change the estimate."""
    ratio = getattr(estimators.method_class(method), "ratio_only", None)
    if not ratio or not noise_var or ratio[1] in (overrides or {}):
        return {}
    spec = next(p for p in estimators.param_specs(method) if p.name == ratio[1])
    return {ratio[1]: min(max(noise_var, spec.low), spec.high)}


def edge_notes(method: str, bounds: list[Bounds], params: dict[str, Any]) -> list[str]:
    """A sentence per chosen value on the edge of its box."""
    notes = []
    for b in bounds:
        side = b.edge(params.get(b.name))
        if side is None or b.kind == BoundKind.DELAY:  # the delay budget is the user's own
            continue
        limit = b.limit_low if side == "lower" else b.limit_high
        edge = b.low if side == "lower" else b.high
        if edge == limit or abs(edge - limit) <= 1e-9 * max(abs(edge), abs(limit)):
            notes.append(f"at the {side} bound of {b.name} ({edge:g}, the estimator's own limit)")
        else:
            notes.append(
                f"at the {side} bound of {b.name} ({edge:g}): widen the box with "
                f"--bounds {method}.{b.name}=LOW:HIGH (the estimator allows "
                f"[{b.limit_low:g}, {b.limit_high:g}])"
            )
    return notes


def parse_bounds(specs: list[str] | None, names: dict[str, set[str]]) -> dict[str, dict]:
    """``[METHOD.]PARAM=LOW:HIGH`` options as ``{method: {param: (low, high)}}``;
    ``names`` holds each tuned method's coordinates (an unqualified ``PARAM`` applies to
    every method that has it)."""
    out: dict[str, dict] = {m: {} for m in names}
    for spec in specs or []:
        try:
            name, rng = spec.split("=", 1)
            lo, hi = (float(x) for x in rng.split(":"))
        except ValueError:
            raise ValueError(f"--bounds {spec!r}: expected [METHOD.]PARAM=LOW:HIGH") from None
        method, _, param = name.rpartition(".")
        if method and method not in out:
            raise ValueError(f"--bounds {spec!r}: {method} is not a tuned method")
        targets = [method] if method else [m for m in names if param in names[m]]
        if not targets:
            raise ValueError(f"--bounds {spec!r}: no tuned method has {param}")
        for m in targets:
            out[m][param] = (lo, hi)
    return out
