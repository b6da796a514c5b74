"""The estimator bank of one rig: one estimator per configured method, at the rig's
sampling period, all stepped on the same samples.

A rig's estimators are its channels in the channel banks
(:class:`~estimators.channels.ChannelBank`) that the rigs of one service share (a
:class:`ChannelPool`: one bank per method config and ``h``), so that
:func:`estimate_rigs` steps every rig that has new samples in one call per method; a
rig's numbers are bit for bit what its own estimators would give.
"""

from __future__ import annotations

import json
from collections.abc import Hashable

import numpy as np

import estimators
from estimators.channels import ChannelBank

from .budget import method_refusal
from .config import MethodConfig
from .kinds import RejectKind, StreamWarning


class ChannelPool:
    """The channel banks of one service (or of one pipeline on its own): one per method
    config (name, method, parameters) and sampling period; a bank whose last channel
    leaves is dropped."""

    def __init__(self) -> None:
        self._banks: dict[tuple, ChannelBank] = {}

    def __len__(self) -> int:
        return len(self._banks)

    def join(self, m: MethodConfig, h: float, key: Hashable) -> ChannelBank:
        """Channel ``key`` in the bank of ``m`` at ``h`` (s), made if new; ValueError
        from the method when its parameters cannot run at ``h``."""
        which = (m.name, m.method, json.dumps(m.params, sort_keys=True, default=repr), h)
        bank = self._banks.get(which)
        if bank is None:
            bank = self._banks[which] = ChannelBank(m.method, h, **m.params)
        bank.join(key)
        return bank

    def leave(self, bank: ChannelBank, key: Hashable) -> None:
        bank.leave(key)
        if not len(bank):
            self._banks = {k: b for k, b in self._banks.items() if b is not bank}


class EstimatorBank:
    """The estimators of one rig (``bank[name]``), the methods that cannot run at its
    ``h`` (``unavailable``: name -> why) and each method's delay in whole samples."""

    def __init__(
        self,
        methods: tuple[MethodConfig, ...],
        key: Hashable = "rig",
        pool: ChannelPool | None = None,
    ) -> None:
        self.methods = tuple(methods)
        self.names = [m.name for m in self.methods]
        self.h: float | None = None  # s (None: no stream yet)
        self.key = key  # this rig's channel in the pool's banks
        self.pool = pool if pool is not None else ChannelPool()
        self.estimators: dict[str, ChannelBank] = {}  # by method name
        self.unavailable: dict[str, str] = {}
        self.delays: tuple[int, ...] = ()  # per method, samples late (none late: ())

    def __getitem__(self, name: str) -> estimators.Estimator:
        """The method ``name`` as configured (parameters, ``delay``)."""
        return self.estimators[name].estimator

    def start(self, h: float) -> list[StreamWarning]:
        """Every method afresh at sampling period ``h`` (s); a warning (``bad_params``)
        for each that cannot run at it."""
        self.h = h
        self._leave_all()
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
            self.estimators[m.name] = self.pool.join(m, h, self.key)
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
            if name in self.estimators:
                self.pool.leave(self.estimators.pop(name), self.key)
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
        for bank in self.estimators.values():
            bank.reset(self.key)

    def forget(self) -> None:
        """A new run: no estimators until its ``h`` is known (:meth:`start`)."""
        self.h = None
        self._leave_all()
        self.delays = ()

    def _leave_all(self) -> None:
        for bank in self.estimators.values():
            self.pool.leave(bank, self.key)
        self.estimators.clear()

    def _set_delays(self) -> None:
        """Each method's delay in whole samples: its estimator's ``delay`` (s) over
        ``h``, rounded (0 for a method that cannot run)."""
        h = self.h
        delays = tuple(
            int(round((self.estimators[n].estimator.delay if n in self.estimators else 0.0) / h))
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
        key, block, steps = self.key, {self.key: (y, t)}, {}  # (steps: once for all methods)
        return {name: bank.update(block, steps)[key] for name, bank in self.estimators.items()}

    def restarts(self) -> dict[str, dict]:
        """Per running method that restarted (a pause, or a step it cannot take): how
        often and at which sample time (s) last."""
        key = self.key
        return {
            name: {"count": bank.restarts[key], "last_t": bank.last_restart[key]}
            for name, bank in self.estimators.items()
            if bank.restarts[key]
        }


def estimate_rigs(
    items: list[tuple[EstimatorBank, np.ndarray, np.ndarray | None]],
) -> list[dict[str, estimators.Estimate] | ValueError]:
    """Every running method's estimates for each ``(bank, y, t)`` (rigs' banks, one item
    per rig), in one :meth:`ChannelBank.update` per shared channel bank; per item, its
    estimates by method name, or the ValueError its samples gave (the others go on)."""
    blocks: dict[ChannelBank, dict] = {}  # each shared bank's blocks, by rig key
    for bank, y, t in items:
        block = (y, t)
        for cb in bank.estimators.values():
            part = blocks.get(cb)
            if part is None:
                part = blocks[cb] = {}
            part[bank.key] = block
    done: dict[ChannelBank, dict] = {}  # each bank's estimates, by rig key
    failed: dict[Hashable, ValueError] = {}
    steps: dict = {}  # (each rig's steps, computed once for its methods of the same clock rules)
    for cb, part in blocks.items():
        try:
            done[cb] = cb.update(part, steps)
        except ValueError:  # one rig's bad block: the others of this bank one by one
            got = done[cb] = {}
            for key, block in part.items():
                try:
                    got.update(cb.update({key: block}))
                except ValueError as exc:
                    failed.setdefault(key, exc)
    out: list = []
    for bank, _, _ in items:
        key = bank.key
        if key in failed:
            out.append(failed[key])
        else:
            out.append({name: done[cb][key] for name, cb in bank.estimators.items()})
    return out
