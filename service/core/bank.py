"""The estimator bank of one rig: one estimator per configured method, at the rig's
sampling period, all stepped on the same samples."""

from __future__ import annotations

import numpy as np

import estimators

from .budget import method_refusal
from .config import MethodConfig
from .kinds import RejectKind, StreamWarning


class EstimatorBank:
    """The estimators of one rig (``bank[name]``), the methods that cannot run at its
    ``h`` (``unavailable``: name -> why) and each method's delay in whole samples."""

    def __init__(self, methods: tuple[MethodConfig, ...]) -> None:
        self.methods = tuple(methods)
        self.names = [m.name for m in self.methods]
        self.h: float | None = None  # s (None: no stream yet)
        self.estimators: dict[str, estimators.Estimator] = {}
        self.unavailable: dict[str, str] = {}
        self.delays: tuple[int, ...] = ()  # per method, samples late (none late: ())

    def __getitem__(self, name: str) -> estimators.Estimator:
        return self.estimators[name]

    def start(self, h: float) -> list[StreamWarning]:
        """Every method afresh at sampling period ``h`` (s); a warning (``bad_params``)
        for each that cannot run at it."""
        self.h = h
        self.estimators.clear()
        self.unavailable.clear()
        warnings = []
        for m in self.methods:
            warning = self._create(m, h)
            if warning is not None:
                warnings.append(warning)
        self._set_delays()
        return warnings

    def _create(self, m: MethodConfig, h: float) -> StreamWarning | None:
        """``m``'s estimator at ``h`` (s), unless its parameters cannot run there
        (``bad_params``) or its windows would exceed the per-method budget (``budget``):
        then it is named in ``unavailable`` and the warning returned."""
        over = method_refusal(m.method, h, m.params)
        if over is not None:
            self.unavailable[m.name] = over
            return (RejectKind.BUDGET, f"method {m.name} does not run: {over}")
        try:
            self.estimators[m.name] = estimators.create(m.method, h, **m.params)
        except ValueError as exc:
            self.unavailable[m.name] = str(exc)
            return (RejectKind.BAD_PARAMS, f"method {m.name} cannot run at h = {h:g} s: {exc}")
        return None

    def set_methods(
        self, methods: tuple[MethodConfig, ...]
    ) -> tuple[list[int], list[StreamWarning]]:
        """Run ``methods`` from now on: the ones kept go on untouched, the ones gone are
        dropped, the new ones (last) start afresh at this ``h``. Returns the kept ones'
        old indices, in order, and a warning for each new one that cannot run."""
        old = self.names
        names = [m.name for m in methods]
        kept = [n for n in old if n in names]
        added = [m for m in methods if m.name not in old]
        if [n for n in names if n in old] != kept or names[len(kept) :] != [m.name for m in added]:
            raise ValueError("kept methods keep their order; new ones come last")
        for name in set(old) - set(names):
            self.estimators.pop(name, None)
            self.unavailable.pop(name, None)
        self.methods = tuple(methods)
        self.names = names
        warnings = []
        if self.h is not None:
            for m in added:
                warning = self._create(m, self.h)
                if warning is not None:
                    warnings.append(warning)
            self._set_delays()
        return [old.index(n) for n in kept], warnings

    def reset(self) -> None:
        """A gap: every estimator starts afresh on the next sample (same ``h``)."""
        for est in self.estimators.values():
            est.reset()

    def forget(self) -> None:
        """A new run: no estimators until its ``h`` is known (:meth:`start`)."""
        self.h = None
        self.estimators.clear()
        self.delays = ()

    def _set_delays(self) -> None:
        """Each method's delay in whole samples: its estimator's ``delay`` (s) over
        ``h``, rounded (0 for a method that cannot run)."""
        h = self.h
        delays = tuple(
            int(round((self.estimators[n].delay if n in self.estimators else 0.0) / h))
            for n in self.names
        )
        self.delays = delays if max(delays, default=0) else ()

    def delays_s(self) -> dict[str, float]:
        """The delayed methods' delays (s): their estimate at ``t`` is of ``t - delay``."""
        if not self.delays:
            return {}
        return {n: d * self.h for n, d in zip(self.names, self.delays, strict=True) if d}

    def estimate(
        self, y: np.ndarray, t: np.ndarray | None = None
    ) -> dict[str, estimators.Estimate]:
        """Every running method's estimates of the positions ``y`` (m) taken at the times
        ``t`` (s; None: each ``h`` after the one before), in order."""
        return {name: est.update(y, t) for name, est in self.estimators.items()}

    def restarts(self) -> dict[str, dict]:
        """Per running method that restarted (a pause, or a step it cannot take): how
        often and at which sample time (s) last."""
        return {
            name: {"count": est.restarts, "last_t": est.last_restart}
            for name, est in self.estimators.items()
            if est.restarts
        }
