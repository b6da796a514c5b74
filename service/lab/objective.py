"""What the tuner minimises, shared by the search (``tune.py``) and the fitted path
(``fitted.py``): the MSE of one method's estimate against a target, a dead candidate's
test, the tuner's coordinates and its result.

An estimate ``D`` samples late (its estimator's ``delay``, rounded to whole samples as
the service rounds it) is scored against the target ``D`` samples back; a candidate
later than the budget ``max_lag`` is invalid, so a budget of 0 admits only estimates
the service runs on time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import estimators
from estimators import Estimator
from estimators.params import ParamKind

MAX_WINDOW = 2000  # samples: the search never looks further back than this
DEAD_R2 = 0.05  # a candidate explaining less of the target's variance than this is dead
DEAD_SPREAD = 0.01  # ... and so is one whose output variance is below this share of it
DELAY = "delay_samples"  # the tuner's own coordinate for the Jacobi family's theta


def defaults(method: str) -> dict[str, Any]:
    """The method's own (study) settings, as the tuner spells them."""
    out = {}
    for p in estimators.param_specs(method):
        if not p.tunable:
            continue
        if p.kind == ParamKind.WINDOW:
            out[p.name + "_samples"] = int(p.default)
        elif p.kind not in (ParamKind.FLOATS, ParamKind.COEFFICIENTS):
            out[p.name] = p.default
    return out


def estimator_params(params: dict[str, Any]) -> dict[str, Any]:
    """The tuner's coordinates as the estimator's parameters (``delay_samples`` ->
    ``theta = 1 - 2 D / T``, the Jacobi estimator's delay ``(1 - theta) T / 2 = D h``)."""
    if DELAY not in params:
        return dict(params)
    out = {k: v for k, v in params.items() if k != DELAY}
    n_taps = int(out["T_samples"])
    out["theta"] = 1.0 - 2.0 * min(int(params[DELAY]), n_taps) / n_taps
    return out


def late_samples(est: Estimator, h: float) -> int:
    """How many whole samples late ``est``'s estimate is: ``round(delay / h)``, the
    service's own rounding (a delay under half a sample counts as none)."""
    return int(round(getattr(est, "delay", 0.0) / h))


def delay_samples(method: str, h: float, params: dict[str, Any]) -> int:
    """The delay in whole samples of ``method`` at the tuner's coordinates ``params``
    and sampling period ``h`` (s), read off the estimator itself."""
    return late_samples(estimators.create(method, h, **estimator_params(params)), h)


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
        """The estimate minus the target at the scored samples (ValueError if the
        setting is invalid or later than the budget)."""
        est = estimators.create(self.method, self.h, **estimator_params(params))
        d = late_samples(est, self.h)
        if d > self.max_lag:
            raise ValueError(f"a delay of {d} samples is beyond the budget of {self.max_lag}")
        out = getattr(est.update(self.y), self.quantity)
        return out[self._idx + d] - self.target[self._idx]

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
    """One method's tuning: the best setting, its MSE, the method's own for comparison."""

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
