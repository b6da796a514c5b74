"""A segment: contiguous position messages of one rig estimated as one batch (as the gate
let them through), and what estimating and scoring it produced."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import estimators
from plant.wire import LoopSignals, PositionBatch, Signals

from .gate import Decision


@dataclass
class BatchResult:
    """What one processed segment produced.

    ``errors`` has shape ``(n, methods, 2)``: estimate minus ``primary`` reference for
    velocity (m/s) and acceleration (m/s^2), NaN for a method that cannot run; None
    when the stream carries no reference. A delayed method's (``delays``) estimate at
    row ``k`` is of sample ``k - D``, and its error is taken against that sample.
    """

    batch: PositionBatch
    estimates: dict[str, estimators.Estimate]
    errors: np.ndarray | None
    primary: str | None  # "truth", "analytic" or None: what ``errors`` are against
    messages: int = 1  # position messages merged into this segment
    methods: tuple[str, ...] = ()  # the methods of ``errors``' second axis, in order
    delays: tuple[int, ...] = ()  # samples each of ``methods`` is late (a smoother); () none


@dataclass(slots=True)
class Segment:
    """Accepted batches of one rig estimated as one, and the gate's decision before them."""

    opening: Decision  # of its first batch (NEXT: the stream goes on, other signals)
    batches: list[PositionBatch]
    indices: list[int]  # which of the batches given to the gate in one call

    def batch(self) -> PositionBatch:
        """Its batches as one."""
        return concat(self.batches)


def concat(batches: list[PositionBatch]) -> PositionBatch:
    """Contiguous batches of one rig (same ``h``, same signals) as one batch."""
    if len(batches) == 1:
        return batches[0]
    first = batches[0]

    def signals(name: str) -> Signals | None:
        if getattr(first, name) is None:
            return None
        parts = [getattr(b, name) for b in batches]
        return Signals(*(np.concatenate([getattr(p, k) for p in parts]) for k in "yva"))

    loop = None
    if first.loop is not None:
        last = batches[-1].loop
        loop = LoopSignals(
            *(np.concatenate([getattr(b.loop, k) for b in batches]) for k in ("u", "sigma", "e")),
            last.feedback,
            last.unstable,
        )
    return PositionBatch(
        first.rig,
        first.seq,
        first.h,
        np.concatenate([b.t for b in batches]),
        np.concatenate([b.y for b in batches]),
        signals("analytic"),
        signals("truth"),
        loop,
    )
