"""`derivscope tune`: search each method's parameters for the least MSE.

The search space comes from each method's registry parameters, so a new method is
tuned with no change here: window parameters by a narrowing log-spaced integer search,
positive scales by a narrowing log-spaced search, other floats (shape parameters) by a
narrowing linear one, integers and choices by enumeration,
coordinate by coordinate (two sweeps). Tuples (gains) are kept at their defaults. A
setting whose estimate is not finite over the whole scored interval is never chosen.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import estimators

MAX_WINDOW = 2000  # samples: the search never looks further back than this


@dataclass(frozen=True)
class Bounds:
    """The search interval (or choices) of one parameter."""

    name: str
    kind: str
    low: float = 0.0
    high: float = 0.0
    choices: tuple = ()

    def contains(self, v: Any) -> bool:
        if self.kind == "choice":
            return v in self.choices
        return self.low <= v <= self.high


def search_bounds(method: str, h: float, n: int, start_index: int) -> list[Bounds]:
    """The box the tuner searches for ``method`` on ``n`` samples scored from
    ``start_index``: windows short enough that even the longest (4 windows for the
    three-point acceleration) has filled before scoring starts."""
    out = []
    for p in estimators.param_specs(method):
        if not p.tunable:
            continue
        if p.kind == "window":
            hi = min(p.high, MAX_WINDOW, max(p.low, start_index // 4), max(p.low, n // 4))
            out.append(Bounds(p.name + "_samples", "window", p.low, hi))
        elif p.kind == "float" and p.default > 0 and p.low > 0:  # a scale: search in log
            lo, hi = max(p.low, p.default / 1e3), min(p.high, p.default * 1e3)
            out.append(Bounds(p.name, "float", lo, hi))
        elif p.kind == "float":  # a shape parameter (may be <= 0): search linearly
            lo, hi = p.low, min(p.high, p.low + 10.0)
            out.append(Bounds(p.name, "linear", lo, hi))
        elif p.kind == "int":
            out.append(Bounds(p.name, "int", p.low, min(p.high, p.low + 3)))
        elif p.kind == "choice":
            out.append(Bounds(p.name, "choice", choices=p.choices))
    return out


def defaults(method: str) -> dict[str, Any]:
    """The method's own (study) settings, as the tuner spells them."""
    out = {}
    for p in estimators.param_specs(method):
        if not p.tunable:
            continue
        if p.kind == "window":
            out[p.name + "_samples"] = int(p.default)
        elif p.kind != "floats":
            out[p.name] = p.default
    return out


@dataclass
class Objective:
    """MSE over ``sel`` of the ``quantity`` estimate against ``target`` (memoised)."""

    y: np.ndarray
    h: float
    target: np.ndarray
    quantity: str
    sel: np.ndarray
    method: str
    cache: dict = field(default_factory=dict)

    def __call__(self, params: dict[str, Any]) -> float:
        key = tuple(sorted(params.items()))
        if key not in self.cache:
            try:
                est = estimators.differentiate(self.y, self.h, self.method, **params)
            except ValueError:
                self.cache[key] = math.inf
                return math.inf
            e = getattr(est, self.quantity)[self.sel] - self.target[self.sel]
            self.cache[key] = float(np.mean(e * e)) if np.isfinite(e).all() else math.inf
        return self.cache[key]


def _int_search(f: Callable[[int], float], lo: int, hi: int) -> int:
    """Argmin of ``f`` on the integers of ``[lo, hi]``: a log-spaced grid narrowed around
    its best point until the bracket is small enough to scan."""
    lo, hi = int(lo), int(hi)
    while True:
        if hi - lo <= 24:
            pts = list(range(lo, hi + 1))
        else:
            pts = sorted(set(np.round(np.geomspace(lo, hi, 17)).astype(int).tolist()) | {lo, hi})
        vals = [f(p) for p in pts]
        i = int(np.argmin(vals))
        if hi - lo <= 24:
            return pts[i]
        lo, hi = pts[max(i - 1, 0)], pts[min(i + 1, len(pts) - 1)]


def _log_search(
    f: Callable[[float], float], lo: float, hi: float, rounds: int = 4, spacing=np.geomspace
) -> float:
    """Argmin of ``f`` on ``[lo, hi]`` by grids (log-spaced by default) narrowed around
    the best."""
    best = lo
    for _ in range(rounds):
        pts = spacing(lo, hi, 13)
        vals = [f(float(p)) for p in pts]
        i = int(np.argmin(vals))
        best = float(pts[i])
        lo, hi = float(pts[max(i - 1, 0)]), float(pts[min(i + 1, len(pts) - 1)])
    return best


@dataclass
class TuneResult:
    method: str
    params: dict[str, Any]
    mse: float
    default_params: dict[str, Any]
    default_mse: float
    evaluations: int


def tune_method(obj: Objective, bounds: list[Bounds], sweeps: int = 2) -> TuneResult:
    """Coordinate search from the method's defaults, within ``bounds``."""
    start = defaults(obj.method)
    params = dict(start)
    for b in bounds:  # a default outside the box starts at the nearest edge
        if b.kind in ("window", "int", "float", "linear") and not b.contains(params[b.name]):
            params[b.name] = min(max(params[b.name], b.low), b.high)
            if b.kind != "float":
                params[b.name] = int(params[b.name])
    for _ in range(sweeps):
        for b in bounds:

            def at(v, b=b):
                return obj({**params, b.name: v})

            if b.kind in ("window", "int"):
                params[b.name] = _int_search(at, b.low, b.high)
            elif b.kind == "float":
                params[b.name] = _log_search(at, b.low, b.high)
            elif b.kind == "linear":
                params[b.name] = _log_search(at, b.low, b.high, spacing=np.linspace)
            else:
                params[b.name] = min(b.choices, key=at)
    return TuneResult(obj.method, params, obj(params), start, obj(start), len(obj.cache))


def config_toml(results: list[TuneResult], header: str) -> str:
    """The best settings as a `derivscope serve --config` file."""
    lines = [f"# {line}" for line in header.splitlines()] + [""]
    for r in results:
        lines.append(f"[methods.{r.method}]")
        for k, v in r.params.items():
            lines.append(f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"')
        lines.append("")
    return "\n".join(lines)


def param_text(p: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.items())
