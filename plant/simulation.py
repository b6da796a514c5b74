"""The simulated rig: physics, controller and state, advanced a block of samples at a time."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import dynamics
from .params import ControllerParams, RigParams

MAX_SUBSTEP = 1e-4  # s: RK4 sub-step ceiling (the 0.1 ms)


def rest_pressure(p: RigParams) -> float:
    """Chamber pressure (Pa) where the null-spool leaks in and out balance (bisection)."""
    P = dynamics.pack_rig(p)
    lo, hi = p.p_exhaust, p.p_supply
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if dynamics.chamber_flow(mid, 0.0, P) > 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class Truth:
    """Per-sample true position (m), velocity (m/s), acceleration (m/s^2), shape (n, R)."""

    y: np.ndarray
    v: np.ndarray
    a: np.ndarray


@dataclass
class PlantSimulation:
    """``rigs`` independent copies of the bench tracking ``A sin(2 pi f t)``.

    Each call to :meth:`advance` integrates the next ``n`` sampling periods of ``h`` (s)
    with RK4 sub-steps of at most 0.1 ms and returns the truth and the reference at the
    sampling instants. Time is ``sample_index * h``.
    """

    h: float = 1e-3
    f: float = 0.5
    A: float = 0.04
    rigs: int = 1
    rig: RigParams = field(default_factory=RigParams)
    controller: ControllerParams = field(default_factory=ControllerParams)

    def __post_init__(self) -> None:
        for name in ("h", "f", "A"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.h > 0.1:
            raise ValueError(f"h must be <= 0.1 s for a position loop, got {self.h}")
        if not 0 < self.A < self.rig.stroke / 2:
            raise ValueError(f"A must be in (0, {self.rig.stroke / 2}) m, got {self.A}")
        if not (isinstance(self.rigs, int) and 1 <= self.rigs <= 10_000):
            raise ValueError(f"rigs must be an integer in [1, 10000], got {self.rigs!r}")
        self.rig.validate()
        self.controller.validate()
        self._P = dynamics.pack_rig(self.rig)
        self._G = dynamics.pack_controller(self.controller)
        self.substeps = max(1, math.ceil(self.h / MAX_SUBSTEP - 1e-9))
        self._amp = np.full(self.rigs, float(self.A))
        self._omega = np.full(self.rigs, 2 * math.pi * self.f)
        self.reset()

    def reset(self) -> None:
        """Carriage at rest at mid-stroke, chambers at the leak-balance pressure."""
        p0 = rest_pressure(self.rig)
        self.state = np.tile(np.array([0.0, 0.0, p0, p0, 0.0]), (self.rigs, 1))
        self.gain = np.full(self.rigs, self.controller.r1)
        self.index = 0

    @property
    def substep(self) -> float:
        """The RK4 step actually used (s)."""
        return self.h / self.substeps

    def advance(self, n: int) -> tuple[Truth, Truth, np.ndarray]:
        """Simulate ``n`` samples; returns ``(truth, reference, u)``, each ``(n, rigs)``."""
        truth = np.empty((3, n, self.rigs))
        ref = np.empty((3, n, self.rigs))
        u = np.empty((n, self.rigs))
        dynamics.simulate(
            self.state,
            self.gain,
            self.index,
            n,
            self.h,
            self.substeps,
            self._P,
            self._G,
            self._amp,
            self._omega,
            truth,
            ref,
            u,
        )
        self.index += n
        return Truth(*truth), Truth(*ref), u
