"""The one registry of methods: name -> estimator class (with its parameter specs).

Adding a method is adding a class here (or calling :func:`register`); the service,
the dashboard and the benchmarks read :data:`METHODS` and nothing else.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .algebraic import Algebraic
from .base import Estimate, Estimator
from .filtering_differentiator import FilteringDifferentiator
from .finite_difference import Backward, ThreePoint
from .fixed_lag import KalmanSmoother
from .matern import MaternSmoother
from .observers import HighGainObserver, Kalman
from .params import Param
from .sliding_mode import SlidingMode
from .tracking_differentiator import TrackingDifferentiator
from .wiener import WienerFIR

REGISTRY: dict[str, type[Estimator]] = {}
METHODS: list[str] = []  # registry keys, in registration order (kept in sync by register)


def register(cls: type[Estimator]) -> type[Estimator]:
    """Add an :class:`Estimator` subclass under ``cls.name`` (usable as a decorator)."""
    if not cls.name or not cls.name.isidentifier():
        raise ValueError(f"method name must be an identifier, got {cls.name!r}")
    if cls.name not in REGISTRY:
        METHODS.append(cls.name)
    REGISTRY[cls.name] = cls
    return cls


def unregister(name: str) -> None:
    """Remove a method (for tests that register a toy one)."""
    REGISTRY.pop(name, None)
    if name in METHODS:
        METHODS.remove(name)


for _cls in (
    Backward,
    ThreePoint,
    Algebraic,
    SlidingMode,
    Kalman,
    TrackingDifferentiator,
    HighGainObserver,
    FilteringDifferentiator,
    KalmanSmoother,
    MaternSmoother,
    WienerFIR,
):
    register(_cls)


def study_methods() -> list[str]:
    """The source study's four methods, in registry order (the service's default)."""
    return [m for m in METHODS if REGISTRY[m].study]


def causal_methods() -> list[str]:
    """Every registered method that is not a (delayed) smoother, in registry order."""
    return [m for m in METHODS if not REGISTRY[m].delayed]


def expand(names: list[str] | None) -> list[str]:
    """Method names with ``all`` (every causal method: smoothers are named, or
    ``delayed``), ``delayed`` (the smoothers) and ``study`` expanded."""
    groups = {
        "all": causal_methods,
        "study": study_methods,
        "delayed": lambda: [m for m in METHODS if REGISTRY[m].delayed],
    }
    out: list[str] = []
    for n in names or []:
        for m in groups[n]() if n in groups else [n]:
            if m not in out:
                out.append(m)
    return out


def method_class(method: str) -> type[Estimator]:
    """The class registered under ``method``; ValueError naming the known ones otherwise."""
    try:
        return REGISTRY[method]
    except (KeyError, TypeError):
        raise ValueError(f"unknown method {method!r}; allowed: {', '.join(METHODS)}") from None


def param_specs(method: str) -> tuple[Param, ...]:
    """Parameter specifications of ``method`` (defaults and allowed ranges)."""
    return method_class(method).PARAMS


def create(method: str, h: float, **params: Any) -> Estimator:
    """A fresh streaming estimator for ``method`` at sampling period ``h`` (s).

    Defaults are the study's settings; window parameters take seconds (``H=0.1``) or
    samples (``H_samples=100``). Raises ValueError for bad parameters.
    """
    return method_class(method)(h, **params)


def differentiate(y: np.ndarray, h: float, method: str, **params: Any) -> Estimate:
    """Run ``method`` over a whole array ``y`` (shape ``(n,)`` or ``(n, channels)``)."""
    return create(method, h, **params).update(y)
