"""`derivscope tune`: search each method's parameters for the least MSE.

The box comes from each method's registry parameters, so a new method is tuned with no
change here: windows and positive scales log-scaled, shape parameters linear, integers
and choices enumerated. Tuples (gains) stay at their defaults.

A box of whole numbers and choices alone with at most 2048 points (a single window) is
searched whole. Otherwise the search has two stages in the unit cube of the box (each
coordinate ``u in [0, 1]`` maps to a parameter, log-spaced where the box is):

1. **global**: a scrambled Sobol sample (``32 d`` points at least, rounded up to a power
   of two, ``d`` dimensions) plus the method's own settings;
2. **local**: from the three best points at least 0.25 apart in some coordinate (three
   basins, not one basin three times): a compass search (each coordinate moved by
   ``+-s``, every value of an enumerated one, the best move kept if it lowers the MSE by
   0.01 % or more, ``s`` halved when none does, down to ``2^-7``; ``2^-9`` up to three
   dimensions), then Nelder-Mead over the continuous coordinates (it follows a valley
   across the axes, where a compass search stalls), the compass again, and every window
   within 5 % (3 samples at least) of the best (the MSE is rugged in whole samples).

A candidate is never chosen when its estimate is not finite over the scored interval, or
when it is **dead**: it explains next to none of the target (``MSE >= 0.95 var(target)``:
R^2 below 5 %) or its output barely moves (``var(estimate) < 1 % var(target)``). Both are
counted. A chosen value on the edge of the box is reported, with whether the edge is the
estimator's own limit or only the search box (``--bounds`` widens that).

With ``max_delay > 0`` delayed estimators take part: the Jacobi family's delay parameter
is searched as a whole number of samples ``D <= max_delay / h`` (``theta = 1 - 2 D / T``:
delay ``(1 - theta) T / 2 = D h`` exactly), a smoother's ``lag`` likewise, and each
estimate at sample ``k`` is scored against the target at ``k - D``. A fitted method
(``Estimator.fitted``: the Wiener FIR) is not searched but fitted (``fitted.py``).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import minimize
from scipy.stats import qmc

import estimators
from estimators.params import short_text

from .reference_window import noise_std

MAX_WINDOW = 2000  # samples: the search never looks further back than this
DEAD_R2 = 0.05  # a candidate explaining less of the target's variance than this is dead
DEAD_SPREAD = 0.01  # ... and so is one whose output variance is below this share of it
RATIO_SPAN = 1e6  # a ratio_only numerator searched over default / this .. default x this
DELAY = "delay_samples"  # the tuner's own coordinate for the Jacobi family's theta
FINEST_STEP = 2.0**-7
EXHAUSTIVE = 2048  # a discrete box with at most this many points is searched whole
STARTS = 3  # local searches, from the best global points of distinct basins
APART = 0.25  # ... at least this far apart in some coordinate of the unit cube
GLOBAL_PER_DIM = 32  # Sobol points per dimension (rounded up to a power of two)
GAIN = 1e-4  # a move must lower the MSE by this fraction to count


@dataclass(frozen=True)
class Bounds:
    """The search interval (or choices) of one parameter, and the estimator's limits."""

    name: str
    kind: str  # window | float (log) | linear | int | choice | delay
    low: float = 0.0
    high: float = 0.0
    choices: tuple = ()
    limit_low: float = -math.inf  # the estimator's own range
    limit_high: float = math.inf

    def contains(self, v: Any) -> bool:
        if self.kind == "choice":
            return v in self.choices
        return self.low <= v <= self.high

    def values(self) -> list:
        """Every value of an enumerated dimension."""
        if self.kind == "choice":
            return list(self.choices)
        return list(range(int(self.low), int(self.high) + 1))

    @property
    def enumerated(self) -> bool:
        return self.kind in ("choice", "int")

    def at(self, u: float) -> Any:
        """The parameter value at unit coordinate ``u``."""
        u = min(max(float(u), 0.0), 1.0)
        if self.enumerated:
            vals = self.values()
            return vals[min(int(u * len(vals)), len(vals) - 1)]
        lo, hi = float(self.low), float(self.high)
        if self.kind in ("window", "float") and lo > 0:
            x = math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))
        else:
            x = lo + u * (hi - lo)
        if self.kind in ("window", "delay"):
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
        if self.kind in ("window", "float") and lo > 0:
            return (math.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo))
        return (v - lo) / (hi - lo)

    def edge(self, v: Any) -> str | None:
        """``"lower"``/``"upper"`` when ``v`` sits on that edge of a continuous box."""
        if self.enumerated or self.high <= self.low:
            return None
        if self.kind in ("window", "delay"):  # whole samples: within half of one
            lower, upper = v <= self.low + 0.5, v >= self.high - 0.5
        else:  # in the unit coordinate: relative to the box (a box of 1e-14 .. 1e-8 too)
            u = self.unit(v)
            lower, upper = u <= 1e-9, u >= 1.0 - 1e-9
        return "lower" if lower else "upper" if upper else None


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
    out = []
    for p in estimators.param_specs(method):
        if not p.tunable or p.name in held:
            continue
        if ratio and p.name == ratio[0]:  # the ratio's whole former range, by itself
            lo, hi = max(p.low, p.default / RATIO_SPAN), min(p.high, p.default * RATIO_SPAN)
            out.append(Bounds(p.name, "float", lo, hi, limit_low=p.low, limit_high=p.high))
            continue
        if p.kind == "window":
            name = p.name + "_samples"
            if delayed and p.name == "lag":
                out.append(Bounds(name, "delay", 0, max_lag, limit_low=0, limit_high=p.high))
                continue
            hi = min(p.high, MAX_WINDOW, max(p.low, start_index, n // 4))
            out.append(Bounds(name, "window", p.low, hi, limit_low=p.low, limit_high=p.high))
        elif method == "algebraic" and p.name == "theta":
            if max_lag > 0:  # searched as the delay it gives, in whole samples
                out.append(Bounds(DELAY, "delay", 0, max_lag, limit_low=0, limit_high=max_lag))
            else:
                out.append(Bounds(p.name, "linear", p.low, p.high, limit_low=p.low, limit_high=1))
        elif p.kind == "float" and p.default > 0 and p.low > 0:  # a scale: search in log
            centre = p.default
            if p.unit == "m^2" and noise_var:  # a measurement variance: around the data's
                centre = min(max(noise_var, p.low), p.high)
            lo, hi = max(p.low, centre / 1e3), min(p.high, centre * 1e3)
            out.append(Bounds(p.name, "float", lo, hi, limit_low=p.low, limit_high=p.high))
        elif p.kind == "float":  # a shape parameter (may be <= 0): search linearly
            lo, hi = p.low, min(p.high, p.low + 10.0)
            out.append(Bounds(p.name, "linear", lo, hi, limit_low=p.low, limit_high=p.high))
        elif p.kind == "int":
            hi = min(p.high, p.low + 3)
            out.append(Bounds(p.name, "int", p.low, hi, limit_low=p.low, limit_high=p.high))
        elif p.kind == "choice":
            out.append(Bounds(p.name, "choice", choices=p.choices))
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
    ``--bounds`` by parameter name) asks for it searched. Searching both was redundant:
    the pair drifted along the ratio to an edge of ``r``'s box, and the tuner said to
    widen a box that did not matter."""
    ratio = getattr(estimators.method_class(method), "ratio_only", None)
    if not ratio or not noise_var or ratio[1] in (overrides or {}):
        return {}
    spec = next(p for p in estimators.param_specs(method) if p.name == ratio[1])
    return {ratio[1]: min(max(noise_var, spec.low), spec.high)}


def defaults(method: str) -> dict[str, Any]:
    """The method's own (study) settings, as the tuner spells them."""
    out = {}
    for p in estimators.param_specs(method):
        if not p.tunable:
            continue
        if p.kind == "window":
            out[p.name + "_samples"] = int(p.default)
        elif p.kind not in ("floats", "coefficients"):
            out[p.name] = p.default
    return out


def estimator_params(params: dict[str, Any]) -> dict[str, Any]:
    """The tuner's coordinates as the estimator's parameters (``delay_samples`` ->
    ``theta = 1 - 2 D / T``)."""
    if DELAY not in params:
        return dict(params)
    out = {k: v for k, v in params.items() if k != DELAY}
    n_taps = int(out["T_samples"])
    out["theta"] = 1.0 - 2.0 * min(int(params[DELAY]), n_taps) / n_taps
    return out


def delay_samples(method: str, params: dict[str, Any]) -> int:
    """The estimate's delay in whole samples (0 for a causal setting)."""
    if DELAY in params:
        return min(int(params[DELAY]), int(params["T_samples"]))
    if "lag_samples" in params and getattr(estimators.method_class(method), "delayed", False):
        return int(params["lag_samples"])
    return 0


def is_dead(mse: float, estimate: np.ndarray, target_var: float) -> bool:
    """A candidate that explains next to none of the target (``MSE >= 0.95 var``: R^2
    below ``DEAD_R2``) or whose output barely moves (``var < DEAD_SPREAD var``)."""
    return mse >= (1.0 - DEAD_R2) * target_var or np.var(estimate) < DEAD_SPREAD * target_var


@dataclass
class Objective:
    """MSE over ``sel`` of the ``quantity`` estimate against ``target`` (memoised); an
    estimate ``D`` samples late is compared with the target ``D`` samples back, over the
    same target samples for every candidate (``sel`` less the last ``max_lag``)."""

    y: np.ndarray
    h: float
    target: np.ndarray
    quantity: str
    sel: np.ndarray
    method: str
    max_lag: int = 0
    cache: dict = field(default_factory=dict)
    dead: int = 0
    not_finite: int = 0
    invalid: int = 0

    def __post_init__(self) -> None:
        idx = np.flatnonzero(self.sel)
        self._idx = idx[idx < len(self.y) - self.max_lag]
        t = self.target[self._idx]
        self._var = float(np.var(t))

    @property
    def scored(self) -> np.ndarray:
        """The target samples every candidate is scored at (indices into ``y``)."""
        return self._idx

    @property
    def evaluations(self) -> int:
        return len(self.cache)

    def error(self, params: dict[str, Any]) -> np.ndarray:
        """The estimate minus the target at the scored samples (ValueError if invalid)."""
        d = delay_samples(self.method, params)
        if d > self.max_lag:
            raise ValueError(f"a delay of {d} samples is beyond the budget of {self.max_lag}")
        est = estimators.differentiate(self.y, self.h, self.method, **estimator_params(params))
        return getattr(est, self.quantity)[self._idx + d] - self.target[self._idx]

    def __call__(self, params: dict[str, Any]) -> float:
        key = tuple(sorted(params.items()))
        if key not in self.cache:
            self.cache[key] = self._score(params)
        return self.cache[key]

    def _score(self, params: dict[str, Any]) -> float:
        try:
            e = self.error(params)
        except ValueError:
            self.invalid += 1
            return math.inf
        if not np.isfinite(e).all():
            self.not_finite += 1
            return math.inf
        mse = float(np.mean(e * e))
        est = e + self.target[self._idx]
        if is_dead(mse, est, self._var):
            self.dead += 1
            return math.inf
        return mse


@dataclass
class TuneResult:
    method: str
    params: dict[str, Any]  # as the tuner spells them (see estimator_params)
    mse: float
    default_params: dict[str, Any]
    default_mse: float
    evaluations: int
    dead: int = 0
    not_finite: int = 0
    wall_s: float = 0.0
    delay_s: float = 0.0
    edges: list[str] = field(default_factory=list)

    @property
    def found(self) -> bool:
        return math.isfinite(self.mse)

    @property
    def settings(self) -> dict[str, Any]:
        """The estimator's parameters (what a config file holds)."""
        return estimator_params(self.params)


def _sobol(d: int, seed: int = 0) -> np.ndarray:
    m = max(5, math.ceil(math.log2(GLOBAL_PER_DIM * max(d, 1))))
    return qmc.Sobol(d, scramble=True, seed=seed).random_base2(m)


def tune_method(
    obj: Objective, bounds: list[Bounds], seed: int = 0, fixed: dict[str, Any] | None = None
) -> TuneResult:
    """The search of the module's docstring within ``bounds``: every point of a small
    discrete box, else a Sobol global stage and local searches from distinct basins.
    ``fixed`` (see :func:`fixed_params`) replaces defaults that are not searched."""
    t0 = time.perf_counter()
    own = defaults(obj.method)
    start = {**own, **(fixed or {})}
    if DELAY in {b.name for b in bounds}:
        start.pop("theta", None)
        start[DELAY] = 0
    for b in bounds:  # a default outside the box starts at the nearest edge
        if b.name in start and not b.enumerated and not b.contains(start[b.name]):
            start[b.name] = b.at(b.unit(start[b.name]))

    def point(u: np.ndarray) -> dict[str, Any]:
        return {**start, **{b.name: b.at(x) for b, x in zip(bounds, u, strict=True)}}

    def score(u: np.ndarray) -> float:
        return obj(point(u))

    grid = _exhaustive(bounds)
    if grid is not None:  # a small discrete box: try every point
        params = min((point(u) for u in grid), key=obj)
    elif bounds:
        u0 = np.array([b.unit(start[b.name]) for b in bounds])
        cloud = [u0, *_sobol(len(bounds), seed)]
        scored = sorted(((score(u), i) for i, u in enumerate(cloud)), key=lambda s: s[0])
        starts: list[np.ndarray] = []
        for f, i in scored:  # the best points of distinct basins (far apart in the cube)
            far = all(np.max(np.abs(cloud[i] - u)) >= APART for u in starts)
            if far and math.isfinite(f):
                starts.append(cloud[i])
            if len(starts) == STARTS:
                break
        best_u, best_f = (cloud[scored[0][1]], scored[0][0])
        for u in starts:
            u, f = _local(score, bounds, u.copy())
            if f < best_f:
                best_u, best_f = u, f
        params = point(best_u)
    else:
        params = dict(start)
    mse = obj(params)
    default = {**start, **{k: own[k] for k in fixed or {}}}  # (in the box, unfixed)
    res = TuneResult(
        obj.method,
        params,
        mse,
        default,
        obj(default),
        obj.evaluations,
        dead=obj.dead,
        not_finite=obj.not_finite,
        delay_s=delay_samples(obj.method, params) * obj.h,
    )
    if res.found:
        res.edges = edge_notes(obj.method, bounds, params)
    res.wall_s = time.perf_counter() - t0
    return res


def tune_all(
    y: np.ndarray,
    h: float,
    target: np.ndarray,
    quantity: str,
    sel: np.ndarray,
    methods: list[str],
    max_delay: float = 0.0,
    bounds: list[str] | None = None,
) -> list[TuneResult]:
    """Each of ``methods`` tuned for the least MSE of its ``quantity`` estimate of ``y``
    (m, period ``h`` s) against ``target`` over ``sel``, estimates up to ``max_delay`` s
    late, each box as :func:`search_bounds` makes it (a measurement variance around the
    data's own noise) with the ``--bounds`` specs ``bounds`` applied."""
    if max_delay < 0:
        raise ValueError(f"--max-delay must be >= 0 s, got {max_delay:g}")
    first = int(np.argmax(sel))
    noise_var = noise_std(y) ** 2  # m^2

    def box(m: str, overrides=None) -> list[Bounds]:
        return search_bounds(m, h, len(y), first, max_delay, overrides, noise_var=noise_var)

    def searched(m: str) -> set[str]:
        if estimators.method_class(m).fitted:
            return set()
        return {b.name for b in box(m)} | set(fixed_params(m, noise_var))

    names = {m: searched(m) for m in methods}
    overrides = parse_bounds(bounds, names)
    max_lag = int(round(max_delay / h))
    from .fitted import tune_fitted  # (it builds on this module)

    out = []
    for m in methods:
        obj = Objective(y, h, target, quantity, sel, m, max_lag=max_lag)
        if estimators.method_class(m).fitted:  # its taps by least squares, not a search
            if overrides[m]:
                raise ValueError(
                    f"--bounds {m}.{next(iter(overrides[m]))}: {m} is fitted, not searched "
                    "(its delay is --max-delay; its window and ridge are cross-validated)"
                )

            out.append(tune_fitted(obj))
            continue
        out.append(
            tune_method(obj, box(m, overrides[m]), fixed=fixed_params(m, noise_var, overrides[m]))
        )
    return out


def _exhaustive(bounds: list[Bounds]) -> list[np.ndarray] | None:
    """Every point of a box of whole numbers and choices with at most ``EXHAUSTIVE``
    points (unit coordinates), else None."""
    axes = []
    for b in bounds:
        if b.enumerated:
            axes.append([b.unit(v) for v in b.values()])
        elif b.kind in ("window", "delay"):
            axes.append([b.unit(x) for x in range(int(b.low), int(b.high) + 1)])
        else:
            return None
    if not axes or math.prod(len(a) for a in axes) > EXHAUSTIVE:
        return None
    return [np.array(p) for p in itertools.product(*axes)]


def _local(score, bounds: list[Bounds], u: np.ndarray) -> tuple[np.ndarray, float]:
    """From ``u``: a compass search, Nelder-Mead over the continuous coordinates (it
    follows a valley across the axes, where a compass search stalls), the compass again,
    and a scan of each window's neighbourhood."""
    u, f = _compass(score, bounds, u, 0.25)
    free = [i for i, b in enumerate(bounds) if b.kind in ("float", "linear")]
    if free:

        def on_free(x: np.ndarray) -> float:
            v = u.copy()
            v[free] = np.clip(x, 0.0, 1.0)
            return score(v)

        x0 = u[free]
        steps = np.where(x0 + 0.05 <= 1.0, 0.05, -0.05)  # a simplex inside the cube
        simplex = np.vstack([x0, x0 + np.diag(steps)])
        r = minimize(
            on_free,
            x0,
            method="Nelder-Mead",
            bounds=[(0.0, 1.0)] * len(free),
            options={
                "maxfev": 100 * len(free),
                "xatol": 1e-5,
                "fatol": 0.0,
                "initial_simplex": simplex,
            },
        )
        if r.fun < f:
            u = u.copy()
            u[free] = np.clip(r.x, 0.0, 1.0)
            f = score(u)
        u, f = _compass(score, bounds, u, 1 / 64)
    return _scan_windows(score, bounds, u, f)


def _compass(score, bounds: list[Bounds], u: np.ndarray, step: float) -> tuple[np.ndarray, float]:
    """Coordinate-wise pattern search in the unit cube from ``u``."""
    f = score(u)
    finest = FINEST_STEP if len(bounds) > 3 else FINEST_STEP / 4
    while step >= finest:
        improved = False
        for i, b in enumerate(bounds):
            if b.enumerated:
                trials = [b.unit(v) for v in b.values()]
            else:
                trials = [u[i] - step, u[i] + step]
            best = None
            for x in trials:
                x = min(max(x, 0.0), 1.0)
                if x == u[i]:
                    continue
                v = u.copy()
                v[i] = x
                fv = score(v)
                if fv < f * (1 - GAIN) and (best is None or fv < best[1]):
                    best = (v, fv)
            if best is not None:
                u, f = best
                improved = True
        if not improved:
            step /= 2
    return u, f


def _scan_windows(score, bounds: list[Bounds], u: np.ndarray, f: float):
    """Every window within 5 % (3 samples at least) of the best: the MSE is rugged in
    a whole number of samples."""
    for i, b in enumerate(bounds):
        if b.kind not in ("window", "delay"):
            continue
        while True:
            w = b.at(u[i])
            reach = max(3, round(0.05 * w))
            trials = []
            for x in range(max(int(b.low), w - reach), min(int(b.high), w + reach) + 1):
                v = u.copy()
                v[i] = b.unit(x)
                if b.at(v[i]) == x and x != w:
                    trials.append((score(v), x, v))
            better = min((t for t in trials if t[0] < f), default=None, key=lambda t: t[0])
            if better is None:
                break
            f, _, u = better
            if abs(better[1] - w) < reach:
                break
    return u, f


def edge_notes(method: str, bounds: list[Bounds], params: dict[str, Any]) -> list[str]:
    """A sentence per chosen value on the edge of its box."""
    notes = []
    for b in bounds:
        side = b.edge(params.get(b.name))
        if side is None or b.kind == "delay":  # the delay budget is the user's own limit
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


def config_toml(results: list[TuneResult], header: str) -> str:
    """The best settings as a `derivscope serve --config` file."""
    lines = [f"# {line}" for line in header.splitlines()] + [""]
    for r in results:
        if not r.found:
            lines += [f"# {r.method}: no setting explains the target (left out)", ""]
            continue
        lines.append(f"[methods.{r.method}]")
        for k, v in r.settings.items():
            if isinstance(v, str):
                lines.append(f'{k} = "{v}"')
            elif isinstance(v, (tuple, list)):  # a TOML array (fitted taps: one line)
                lines.append(f"{k} = [{', '.join(repr(float(x)) for x in v)}]")
            else:
                lines.append(f"{k} = {v!r}")
        lines.append("")
    return "\n".join(lines)


param_text = short_text  # the settings on one line (long taps shortened)
