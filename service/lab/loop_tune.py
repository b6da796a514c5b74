"""`derivscope tune --feedback`: each method's parameters searched for the closed loop.

A candidate setting runs the simulated bench's loop on that differentiator
(``loop_study.run_loop``) once per reference frequency ``f`` and sensor seed; over the
steady state of each run ``k`` the loop's own figures (``rms_tracking_k`` m,
``valve_tv_k`` V/s, the live service's ``LoopMetrics``). The objective, in m:

    J = rms_tracking + W * valve_tv,
    rms_tracking = sqrt(mean_k rms_tracking_k^2),   valve_tv = mean_k valve_tv_k,

``W`` (``--valve-weight``) in mm of RMS tracking error per V/s of valve activity (held
here in m per V/s). A candidate is **invalid**, never a pick, when any of its runs is
unstable (the rig's own test: an end stop, or ``|y - y_ref| > 2 A``), when the loop is
**lost** though held (``rms_tracking > A / 4``, 10 mm at the protocol's ``A = 40 mm``: the
carriage oscillates across the stroke rather than following), when a figure is not
finite, or when ``valve_tv`` exceeds the budget ``max_valve_tv`` (``--max-valve-tv``,
V/s); each is counted.

Every candidate runs on the same seeds (common random numbers: two candidates are
compared on the same sensor noise, not on their luck); a candidate's seeds at one ``f``
are simulated together, one rig per seed (``loop_study.run_loops``, each seed's figures
bit for bit its own run's), and its runs stop as soon as the candidate is sure to be
invalid (``loop_study.GiveUp``: a run unstable, the pooled tracking already past
``A / 4`` or the valve activity past the budget; a candidate stopped as lost before a
run would have gone unstable is counted lost).

The search is the tuner's own (``tune.tune_method``: its box, its Sobol global stage,
its local searches, with this module's :data:`PLAN`), at the loop's period
``control_h``; the candidates a stage hands over together are spread over processes
(``parallel.Workers``), a lone candidate's seeds split over them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

import estimators
from plant.rig_file import RigDescription
from plant.simulation import PlantSimulation

from .loop_study import GiveUp, LoopRuns, LoopSpec, run_loops
from .parallel import Workers
from .search_box import fixed_params, parse_bounds, search_bounds
from .tune import Plan, TuneResult, config_toml, param_text, tune_method

FIGURES = ("rms_tracking", "rms_chattering", "valve_tv")  # m, m, V/s
LOST_SHARE = 0.25  # RMS tracking above this share of the amplitude: a lost loop
# how the tuner's search spends its candidates here (each is ~0.2 s of simulation per
# frequency): a discrete box of at most 64 is run whole; the three local starts are
# ranked after a compass search down to steps of 1/16 and only the best goes on (the
# compass to its finest step, the simplex, ...); a simplex stops once 1e-3 of the
# unit cube wide and within 0.1 % of J (the figures differ by ~0.5 % from seed to seed:
# finer steps chase the sensor noise of the seeds)
PLAN = Plan(
    exhaustive=64, starts=3, refine=1, rank_step=1 / 16, simplex_xatol=1e-3, simplex_ftol=1e-3
)


class Rejection(StrEnum):
    """Why a loop candidate is invalid."""

    UNSTABLE = "unstable"  # a run lost the reference or hit an end stop
    LOST = "lost"  # held, but tracking worse than LOST_SHARE of the amplitude (RMS)
    NOT_FINITE = "not_finite"  # a figure is not finite
    OVER_BUDGET = "over_budget"  # valve_tv above --max-valve-tv
    REFUSED = "refused"  # the estimator refuses the setting at control_h


@dataclass(frozen=True)
class LoopGoal:
    """What a loop candidate is scored on: runs of ``duration`` s at each of ``fs`` (Hz)
    and ``seeds``, figures over ``[start, duration]`` s; the valve's budget (V/s, None:
    none) and weight (mm per V/s)."""

    fs: tuple[float, ...] = (0.5,)
    seeds: tuple[int, ...] = (0, 1)
    duration: float = 10.0
    start: float = 4.0
    max_valve_tv: float | None = None
    valve_weight: float = 0.0

    def __post_init__(self) -> None:
        if self.max_valve_tv is not None and self.max_valve_tv <= 0:
            raise ValueError(f"--max-valve-tv must be > 0 V/s, got {self.max_valve_tv:g}")
        if self.valve_weight < 0:
            raise ValueError(f"--valve-weight must be >= 0 mm per V/s, got {self.valve_weight:g}")
        if not self.fs or not self.seeds:
            raise ValueError("the loop objective needs a frequency and a seed at least")

    def describe(self) -> str:
        """The objective in words (the TOML's header, the report)."""
        cost = "RMS tracking error"
        if self.valve_weight:
            cost += f" + {self.valve_weight:g} mm per V/s of valve activity"
        budget = f", valve activity <= {self.max_valve_tv:g} V/s" if self.max_valve_tv else ""
        return (
            f"closed loop: {cost}{budget}, over [{self.start:g}, {self.duration:g}] s at "
            f"f = {', '.join(f'{f:g}' for f in self.fs)} Hz, seeds "
            f"{', '.join(str(s) for s in self.seeds)}; a lost loop is invalid"
        )


def feedback_spec(method: str, settings: dict[str, Any]) -> str:
    """``"METHOD P=V ..."``: ``settings`` as ``rig --feedback`` words."""
    return " ".join([method, *(f"{k}={_word(v)}" for k, v in settings.items())])


def _word(v: Any) -> str:
    if isinstance(v, (tuple, list)):
        return ",".join(repr(float(x)) for x in v)
    return str(v) if isinstance(v, str) else repr(v)


def loop_figures(runs: list[dict], stopped: str = "") -> dict[str, Any]:
    """The figures of one candidate from its runs: RMS of the runs' RMS tracking and
    chattering (m), mean valve activity (V/s), whether every run held, the first
    failure, and why its runs stopped early (a ``loop_study.Stop``, "": they ran out)."""
    n = len(runs)
    failed = [r["condition"] for r in runs if not r["stable"]]
    return {
        "rms_tracking": math.sqrt(sum(r["rms_tracking"] ** 2 for r in runs) / n),
        "rms_chattering": math.sqrt(sum(r["rms_chattering"] ** 2 for r in runs) / n),
        "valve_tv": sum(r["valve_tv"] for r in runs) / n,
        "stable": not failed,
        "condition": failed[0] if failed else "",
        "stopped": str(stopped),
    }


@dataclass
class LoopObjective:
    """The objective ``J`` of the module's docstring for ``method`` on ``bench`` (memoised
    by setting); the tuner's ``Objective`` interface (``method``, ``h``, ``evaluations``,
    ``dead``, ``not_finite``, called with the tuner's coordinates)."""

    method: str
    bench: RigDescription
    goal: LoopGoal
    pool: Workers | None = None
    figures: dict = field(default_factory=dict)
    dead: int = 0

    @property
    def h(self) -> float:
        return self.bench.control_h or 1e-3

    @property
    def evaluations(self) -> int:
        return len(self.figures)

    @property
    def rejected(self) -> dict[Rejection, int]:
        """The candidates run so far that are invalid, by why."""
        out = {r: 0 for r in Rejection}
        for fig in self.figures.values():
            why = self.rejection(fig)
            if why is not None:
                out[why] += 1
        return out

    @property
    def not_finite(self) -> int:
        return self.rejected[Rejection.NOT_FINITE]

    def runs(self, params: dict[str, Any]) -> list[LoopRuns] | None:
        """The runs of one candidate, one task per frequency over every seed (None: the
        estimator refuses it), each to stop as soon as the candidate is invalid."""
        from ..core.feedback import parse_feedback
        from .objective import estimator_params

        spec = feedback_spec(self.method, estimator_params(params))
        try:
            parse_feedback(spec, self.h)
        except ValueError:
            return None
        g = self.goal
        give_up = GiveUp(len(g.fs) * len(g.seeds), LOST_SHARE * PlantSimulation.A, g.max_valve_tv)
        return [
            LoopRuns(
                LoopSpec(self.h, f, spec, g.duration, g.start, 0, self.bench), g.seeds, give_up
            )
            for f in g.fs
        ]

    def prefetch(self, candidates: list[dict[str, Any]]) -> None:
        """Run every new candidate of ``candidates`` at once (over the pool)."""
        todo, tasks = [], []
        for params in candidates:
            key = _key(params)
            if key in self.figures or any(k == key for k, _ in todo):
                continue
            runs = self.runs(params)
            if runs is None:
                self.figures[key] = None
                continue
            todo.append((key, len(runs)))
            tasks += runs
        tasks, parts = self._spread(tasks)
        done = self.pool.map(run_loops, tasks) if self.pool else [run_loops(t) for t in tasks]
        done = _joined(done, parts)
        at = 0
        for key, n in todo:
            part = done[at : at + n]
            stops = [why for _, why in part if why]
            self.figures[key] = loop_figures([r for rows, _ in part for r in rows], *stops[:1])
            at += n

    def _spread(self, tasks: list[LoopRuns]) -> tuple[list[LoopRuns], list[int]]:
        """``tasks`` with their seeds split so that there are as many tasks as workers
        where there are fewer (a lone candidate of a local search still uses every core;
        otherwise a task's seeds run together, one simulation for all), and how many
        pieces each task became."""
        workers = self.pool.workers if self.pool else 1
        if not tasks or len(tasks) >= workers:
            return tasks, [1] * len(tasks)
        out, parts = [], []
        for task in tasks:
            k = min(len(task.seeds), math.ceil(workers / len(tasks)))
            groups = [g.tolist() for g in np.array_split(np.array(task.seeds), k)]
            out += [LoopRuns(task.spec, tuple(g), task.give_up) for g in groups]
            parts.append(k)
        return out, parts

    def pick_figures(self, params: dict[str, Any]) -> dict[str, Any] | None:
        """The loop figures of a setting (None: refused at ``control_h``)."""
        self.prefetch([params])
        return self.figures[_key(params)]

    def __call__(self, params: dict[str, Any]) -> float:
        fig = self.pick_figures(params)
        if self.rejection(fig) is not None:
            return math.inf
        return fig["rms_tracking"] + self.goal.valve_weight * 1e-3 * fig["valve_tv"]

    def rejection(self, fig: dict[str, Any] | None) -> Rejection | None:
        """Why the candidate of figures ``fig`` is invalid (None: it is valid)."""
        if fig is None:
            return Rejection.REFUSED
        if not fig["stable"]:
            return Rejection.UNSTABLE
        if fig["stopped"]:  # lost or over budget before the runs' end (GiveUp)
            return Rejection(fig["stopped"])
        if not all(math.isfinite(fig[k]) for k in FIGURES):
            return Rejection.NOT_FINITE
        if fig["rms_tracking"] > LOST_SHARE * PlantSimulation.A:
            return Rejection.LOST
        if self.goal.max_valve_tv is not None and fig["valve_tv"] > self.goal.max_valve_tv:
            return Rejection.OVER_BUDGET
        return None


def _joined(done: list[tuple[list[dict], str]], parts: list[int]):
    """The results of tasks split into ``parts`` pieces each, joined back (rows in
    order, the first piece's reason to stop)."""
    out, at = [], 0
    for k in parts:
        pieces = done[at : at + k]
        stops = [why for _, why in pieces if why]
        out.append(([r for rows, _ in pieces for r in rows], stops[0] if stops else ""))
        at += k
    return out


def _key(params: dict[str, Any]) -> tuple:
    return tuple(sorted(params.items()))


@dataclass
class LoopTuneResult:
    """One method tuned for the loop: the tuner's result (``mse`` holds ``J``, m), the
    pick's and the method's own settings' loop figures, and the candidates rejected."""

    result: TuneResult
    goal: LoopGoal
    figures: dict[str, Any] | None
    default_figures: dict[str, Any] | None
    rejected: dict[str, int]

    @property
    def method(self) -> str:
        return self.result.method

    @property
    def found(self) -> bool:
        return self.result.found

    @property
    def feedback(self) -> str:
        return feedback_spec(self.method, self.result.settings)


def noise_variance(bench: RigDescription) -> float:
    """The sensor's measurement variance, m^2: white noise and quantisation,
    ``noise_std^2 + step^2 / 12`` (where a Kalman filter's ``r`` is held)."""
    s = bench.sensor
    return s.noise_std**2 + s.step**2 / 12


def tune_loop(
    methods: list[str],
    bench: RigDescription,
    goal: LoopGoal,
    bounds: list[str] | None = None,
    workers: int | None = None,
    progress=lambda m: None,
) -> list[LoopTuneResult]:
    """Each of ``methods`` tuned for ``goal`` on ``bench`` (the module's docstring), each
    box the tuner's (:func:`search_bounds` at ``control_h``, windows up to the samples
    before the steady state) with the ``--bounds`` specs ``bounds`` applied."""
    ch = bench.control_h or 1e-3
    n, first = round(goal.duration / ch), round(goal.start / ch)
    noise_var = noise_variance(bench)
    fitted = [m for m in methods if estimators.method_class(m).fitted]
    if fitted:
        raise ValueError(
            f"{', '.join(fitted)}: fitted to an open-loop target, not searched; tune it "
            "without --feedback"
        )

    def box(m: str, overrides=None):
        return search_bounds(m, ch, n, first, 0.0, overrides, noise_var=noise_var)

    names = {m: {b.name for b in box(m)} | set(fixed_params(m, noise_var)) for m in methods}
    overrides = parse_bounds(bounds, names)
    out = []
    with Workers(workers) as pool:
        for m in methods:
            t0 = time.perf_counter()
            obj = LoopObjective(m, bench, goal, pool)
            fixed = fixed_params(m, noise_var, overrides[m])
            res = tune_method(obj, box(m, overrides[m]), fixed=fixed, plan=PLAN)
            res.wall_s = time.perf_counter() - t0
            out.append(
                LoopTuneResult(
                    res,
                    goal,
                    obj.pick_figures(res.params) if res.found else None,
                    obj.pick_figures(res.default_params),
                    {str(k): v for k, v in obj.rejected.items()},
                )
            )
            progress(result_line(out[-1]))
    return out


def result_line(r: LoopTuneResult) -> str:
    """One method's pick on a line: its settings, loop figures, the runs it took."""
    res = r.result
    rejected = ", ".join(f"{v} {k}" for k, v in r.rejected.items() if v) or "none"
    if not r.found:
        return (
            f"{r.method:14} no valid setting in the box ({res.evaluations} candidates, "
            f"rejected: {rejected}, {res.wall_s:.1f} s)"
        )
    f = r.figures
    return (
        f"{r.method:14} {param_text(res.settings):28} RMS tracking "
        f"{f['rms_tracking'] * 1e3:6.3f} mm, chattering {f['rms_chattering'] * 1e3:.3f} mm, "
        f"valve {f['valve_tv']:6.0f} V/s ({res.evaluations} candidates, rejected: "
        f"{rejected}; {res.wall_s:.1f} s)"
    )


def loop_toml(results: list[LoopTuneResult], bench: RigDescription) -> str:
    """The picks as a `serve --config` file; the header says the objective, the
    frequencies, the seeds and each pick's loop figures and ``rig --feedback`` words."""
    goal = results[0].goal if results else LoopGoal()
    lines = [
        f"derivscope tune --feedback: {goal.describe()}",
        f"bench: {bench.source or 'the default rig'}, control_h = "
        f"{(bench.control_h or 1e-3) * 1e3:g} ms, controller {bench.controller.law}",
        "load with: derivscope serve --config THIS_FILE; run a loop on a pick with "
        "derivscope rig --feedback WORDS (below)",
    ]
    for r in results:
        if not r.found:
            lines.append(f"{r.method}: no valid setting (left out)")
            continue
        f = r.figures
        lines.append(
            f"{r.method}: rms_tracking = {f['rms_tracking'] * 1e3:.4f} mm, rms_chattering = "
            f"{f['rms_chattering'] * 1e3:.4f} mm, valve_tv = {f['valve_tv']:.1f} V/s; "
            f"rig --feedback {r.feedback}"
        )
    return config_toml([r.result for r in results], "\n".join(lines))


def tuned_feedbacks(path: str) -> list[str]:
    """A tuned TOML's ``[methods.*]`` as ``rig --feedback`` specs, one per method."""
    import tomllib
    from pathlib import Path

    data = tomllib.loads(Path(path).read_text())
    return [feedback_spec(m, dict(p)) for m, p in data.get("methods", {}).items()]
