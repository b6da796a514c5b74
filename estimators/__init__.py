"""Causal numerical differentiators, streaming and batch (pure numerics, no I/O).

>>> import numpy as np, estimators
>>> est = estimators.create("backward", h=1e-3)          # H = 100 h by default
>>> out = est.update(np.zeros(10))                        # .position .velocity .acceleration
"""

from .base import DERIVATIVE_ORDER, QUANTITIES, Estimate, Estimator
from .params import Param
from .registry import (
    METHODS,
    REGISTRY,
    causal_methods,
    create,
    differentiate,
    expand,
    method_class,
    param_specs,
    register,
    study_methods,
    unregister,
)

__all__ = [
    "DERIVATIVE_ORDER",
    "METHODS",
    "QUANTITIES",
    "REGISTRY",
    "Estimate",
    "causal_methods",
    "Estimator",
    "Param",
    "create",
    "differentiate",
    "expand",
    "method_class",
    "param_specs",
    "register",
    "study_methods",
    "unregister",
]
