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
estimate at sample ``k`` is scored against the target at ``k - D``. Without a budget
(``max_delay = 0``) every candidate's estimator must be on time at ``h``: its ``delay``,
rounded to samples as the service rounds it, is 0 (``objective.py``). A fitted method
(``Estimator.fitted``: the Wiener FIR) is not searched but fitted (``fitted.py``).

The box is ``search_box.py``'s, the objective and the result ``objective.py``'s; this
module re-exports their names, so ``tune`` is the tuner's one entry point.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize
from scipy.stats import qmc

import estimators
from estimators.params import short_text

from .fitted import tune_fitted
from .objective import (
    DEAD_R2,
    DEAD_SPREAD,
    DELAY,
    MAX_WINDOW,
    Objective,
    TuneResult,
    defaults,
    delay_samples,
    estimator_params,
    is_dead,
    late_samples,
)
from .reference_window import noise_std
from .search_box import (
    WHOLE,
    BoundKind,
    Bounds,
    edge_notes,
    fixed_params,
    parse_bounds,
    search_bounds,
)

__all__ = [
    "DEAD_R2",
    "DEAD_SPREAD",
    "DELAY",
    "MAX_WINDOW",
    "BoundKind",
    "Bounds",
    "Objective",
    "Plan",
    "TuneResult",
    "config_toml",
    "defaults",
    "delay_samples",
    "edge_notes",
    "estimator_params",
    "fixed_params",
    "is_dead",
    "late_samples",
    "param_text",
    "parse_bounds",
    "search_bounds",
    "tune_all",
    "tune_method",
]

FINEST_STEP = 2.0**-7
EXHAUSTIVE = 2048  # a discrete box with at most this many points is searched whole
STARTS = 3  # local searches, from the best global points of distinct basins
APART = 0.25  # ... at least this far apart in some coordinate of the unit cube
GLOBAL_PER_DIM = 32  # Sobol points per dimension (rounded up to a power of two)
GAIN = 1e-4  # a move must lower the MSE by this fraction to count


@dataclass(frozen=True)
class Plan:
    """How much the search spends: a discrete box of at most ``exhaustive`` points is
    tried whole; otherwise ``starts`` local searches, of which the ``refine`` best after
    their first compass search (down to ``rank_step``, None: its finest) go on to the
    rest (the others stop there), each
    Nelder-Mead stage stopping
    after ``simplex_evals`` evaluations per continuous dimension or when its simplex is
    both ``simplex_xatol`` wide (unit cube) and its values within ``simplex_ftol`` of
    the objective where it started (relative; 0: only the budget stops it)."""

    exhaustive: int = EXHAUSTIVE
    starts: int = STARTS
    refine: int = STARTS  # of the starts, the best this many after their first compass
    rank_step: float | None = None  # the starts' first compass stops here (None: finest)
    simplex_evals: int = 100
    simplex_xatol: float = 1e-5
    simplex_ftol: float = 0.0


def _sobol(d: int, seed: int = 0) -> np.ndarray:
    m = max(5, math.ceil(math.log2(GLOBAL_PER_DIM * max(d, 1))))
    return qmc.Sobol(d, scramble=True, seed=seed).random_base2(m)


def _start(obj: Objective, bounds: list[Bounds], fixed: dict[str, Any]) -> dict[str, Any]:
    """Where the search starts: the method's own settings (``fixed`` in place), the
    delay coordinate at 0 when it is searched, a default outside the box at its nearest
    edge."""
    start = {**defaults(obj.method), **fixed}
    if DELAY in {b.name for b in bounds}:
        start.pop("theta", None)
        start[DELAY] = 0
    for b in bounds:
        if b.name in start and not b.enumerated and not b.contains(start[b.name]):
            start[b.name] = b.at(b.unit(start[b.name]))
    return start


def _search(
    obj: Objective,
    bounds: list[Bounds],
    start: dict[str, Any],
    seed: int,
    plan: Plan,
) -> dict:
    """The best point of the module's search within ``bounds``, from ``start``, as
    ``plan`` spends it."""

    def point(u: np.ndarray) -> dict[str, Any]:
        return {**start, **{b.name: b.at(x) for b, x in zip(bounds, u, strict=True)}}

    def score(u: np.ndarray) -> float:
        return obj(point(u))

    ahead = getattr(obj, "prefetch", None)  # an objective that runs candidates together
    if ahead is not None:
        score.prefetch = lambda us: ahead([point(u) for u in us])
    grid = _exhaustive(bounds, plan.exhaustive)
    if grid is not None:  # a small discrete box: try every point
        _prefetch(score, grid)
        return min((point(u) for u in grid), key=obj)
    if not bounds:
        return dict(start)
    u0 = np.array([b.unit(start[b.name]) for b in bounds])
    cloud = [u0, *_sobol(len(bounds), seed)]
    _prefetch(score, cloud)
    scored = sorted(((score(u), i) for i, u in enumerate(cloud)), key=lambda s: s[0])
    starts: list[np.ndarray] = []
    for f, i in scored:  # the best points of distinct basins (far apart in the cube)
        far = all(np.max(np.abs(cloud[i] - u)) >= APART for u in starts)
        if far and math.isfinite(f):
            starts.append(cloud[i])
        if len(starts) == plan.starts:
            break
    best_u, best_f = (cloud[scored[0][1]], scored[0][0])
    coarse = [_compass(score, bounds, u.copy(), 0.25, plan.rank_step) for u in starts]
    refined = sorted(range(len(coarse)), key=lambda k: coarse[k][1])[: plan.refine]
    for k in range(len(coarse)):
        u, f = coarse[k]
        if k in refined:
            if plan.rank_step is not None:  # the compass on down to its finest step
                u, f = _compass(score, bounds, u, plan.rank_step / 2)
            u, f = _refine(score, bounds, u, f, plan)
        if f < best_f:
            best_u, best_f = u, f
    return point(best_u)


def tune_method(
    obj: Objective,
    bounds: list[Bounds],
    seed: int = 0,
    fixed: dict[str, Any] | None = None,
    plan: Plan = Plan(),
) -> TuneResult:
    """The search of the module's docstring within ``bounds``: every point of a small
    discrete box, else a Sobol global stage and local searches from distinct basins, as
    ``plan`` spends them. ``fixed`` (see :func:`fixed_params`) replaces defaults that
    are not searched."""
    t0 = time.perf_counter()
    fixed = fixed or {}
    start = _start(obj, bounds, fixed)
    params = _search(obj, bounds, start, seed, plan)
    mse = obj(params)
    own = defaults(obj.method)
    default = {**start, **{k: own[k] for k in fixed}}  # (in the box, unfixed)
    res = TuneResult(
        obj.method,
        params,
        mse,
        default,
        obj(default),
        obj.evaluations,
        dead=obj.dead,
        not_finite=obj.not_finite,
    )
    if res.found:
        res.delay_s = delay_samples(obj.method, obj.h, params) * obj.h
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


def _prefetch(score, points: list[np.ndarray]) -> None:
    """Hand ``points`` to an objective that runs candidates together (in parallel)
    before they are scored one by one; nothing for one that does not."""
    ahead = getattr(score, "prefetch", None)
    if ahead is not None:
        ahead(points)


def _exhaustive(bounds: list[Bounds], most: int = EXHAUSTIVE) -> list[np.ndarray] | None:
    """Every point of a box of whole numbers and choices with at most ``most`` points
    (unit coordinates), else None."""
    axes = []
    for b in bounds:
        if b.enumerated:
            axes.append([b.unit(v) for v in b.values()])
        elif b.kind in WHOLE:
            axes.append([b.unit(x) for x in range(int(b.low), int(b.high) + 1)])
        else:
            return None
    if not axes or math.prod(len(a) for a in axes) > most:
        return None
    return [np.array(p) for p in itertools.product(*axes)]


def _refine(score, bounds: list[Bounds], u: np.ndarray, f: float, plan: Plan):
    """From ``u`` (objective ``f``), where a compass search ended: Nelder-Mead over the
    continuous coordinates (it follows a valley across the axes, where a compass search
    stalls), the compass again, and a scan of each window's neighbourhood."""
    free = [i for i, b in enumerate(bounds) if b.kind in (BoundKind.FLOAT, BoundKind.LINEAR)]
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
                "maxfev": plan.simplex_evals * len(free),
                "xatol": plan.simplex_xatol,
                "fatol": plan.simplex_ftol * abs(f) if math.isfinite(f) else 0.0,
                "initial_simplex": simplex,
            },
        )
        if r.fun < f:
            u = u.copy()
            u[free] = np.clip(r.x, 0.0, 1.0)
            f = score(u)
        u, f = _compass(score, bounds, u, 1 / 64)
    return _scan_windows(score, bounds, u, f)


def _compass(
    score, bounds: list[Bounds], u: np.ndarray, step: float, finest: float | None = None
) -> tuple[np.ndarray, float]:
    """Coordinate-wise pattern search in the unit cube from ``u``, its step halved down
    to ``finest`` (None: the module's finest for the box's dimensions)."""
    f = score(u)
    if finest is None:
        finest = FINEST_STEP if len(bounds) > 3 else FINEST_STEP / 4
    while step >= finest:
        improved = False
        for i, b in enumerate(bounds):
            if b.enumerated:
                trials = [b.unit(v) for v in b.values()]
            else:
                trials = [u[i] - step, u[i] + step]
            best = None
            moves = []
            for x in trials:
                x = min(max(x, 0.0), 1.0)
                if x == u[i]:
                    continue
                v = u.copy()
                v[i] = x
                moves.append(v)
            _prefetch(score, moves)
            for v in moves:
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
        if b.kind not in WHOLE:
            continue
        while True:
            w = b.at(u[i])
            reach = max(3, round(0.05 * w))
            near = []
            for x in range(max(int(b.low), w - reach), min(int(b.high), w + reach) + 1):
                v = u.copy()
                v[i] = b.unit(x)
                if b.at(v[i]) == x and x != w:
                    near.append((x, v))
            _prefetch(score, [v for _, v in near])
            trials = [(score(v), x, v) for x, v in near]
            better = min((t for t in trials if t[0] < f), default=None, key=lambda t: t[0])
            if better is None:
                break
            f, _, u = better
            if abs(better[1] - w) < reach:
                break
    return u, f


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
