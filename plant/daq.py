"""The data acquisition's clock: when a free-running DAQ samples and which samples it loses.

A sampling loop of nominal period ``h`` that no clock disciplines: step ``i`` (from
sample ``i`` to sample ``i + 1``) lasts

    dt_i = h (1 + F u_i) + n_i L,    u_i ~ U[-1, 1],    n_i ~ Poisson(h (1 + F u_i) / E)

(``F`` the jitter, ``E`` = ``pause_every``, ``L`` = ``pause_length``: the stalls are a
Poisson process of rate ``1 / E`` on the loop's running time, ``n_i`` of them falling in
step ``i``), and the instants are their running sum from ``t_0 = 0``, written
``t_i = i h + D_i`` with ``D_i = sum_{k < i} (dt_k - h)``: on a perfect clock (no
jitter, no stalls) ``t_i = i h`` exactly. ``seq`` counts the samples taken (``i``); a
stall takes none, so ``seq`` does not count it. Each sample is lost with probability
``drop`` (taken, so it keeps its ``seq``, but never published).

Every mechanism draws from its own generator (:class:`DaqStream`), seeded with the rig's
seed under its own spawn key: independent of the sensor's noise (seeded with the same
number) and of each other (turning the drops on leaves the instants as they were), and
the same seed gives the same clock whatever the blocks it is read in.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from .params import DaqParams

BLOCK = 1024  # samples generated ahead (the same draws in any read sizes)


class DaqStream(StrEnum):
    """The DAQ's random streams, one generator each."""

    JITTER = "jitter"  # u_i, one per step
    DROP = "drop"  # one uniform per sample: lost when below the drop probability
    PAUSE = "pause"  # n_i, one per step
    NOISE = "noise"  # the DAQ's own sensor noise (a closed loop reads the sensor itself)


def seed_sequence(seed: int, stream: DaqStream) -> np.random.SeedSequence:
    """The seed of ``stream`` for a rig seeded with ``seed``: ``seed`` under the spawn
    key of the stream's name (as an integer), which no plain seeding of ``seed`` has."""
    return np.random.SeedSequence(seed, spawn_key=(int.from_bytes(f"daq.{stream}".encode()),))


def generator(seed: int, stream: DaqStream) -> np.random.Generator:
    """The generator of ``stream`` for a rig seeded with ``seed``."""
    return np.random.default_rng(seed_sequence(seed, stream))


@dataclass(frozen=True)
class Samples:
    """Consecutive samples a DAQ took: ``seq`` of the first, their instants ``t`` (s)
    and ``kept`` (False: lost, never published)."""

    seq: int
    t: np.ndarray
    kept: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    def runs(self) -> list[tuple[int, int]]:
        """``(lo, hi)`` index ranges of the kept samples with consecutive ``seq``: one
        message each (a lost sample splits a batch)."""
        if self.kept.all():  # the usual case, without array work
            return [(0, len(self.kept))] if len(self.kept) else []
        edges = np.flatnonzero(np.diff(np.concatenate(([0], self.kept.astype(np.int8), [0]))))
        return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


class DaqClock:
    """The sampling instants of one DAQ of nominal period ``h`` (s), drawn from
    generators seeded with ``seed`` (:func:`generator`): :meth:`take` the next ``n``
    samples, or :meth:`until` a time."""

    def __init__(self, params: DaqParams, h: float, seed: int) -> None:
        params.validate()
        self.params, self.h = params, h
        streams = (DaqStream.JITTER, DaqStream.DROP, DaqStream.PAUSE)
        self._rng = {s: generator(seed, s) for s in streams}
        self.seq = 0  # of the next sample handed out
        self._offset = 0.0  # D of the next sample generated (t = seq h + D)
        self._t = np.empty(0)  # generated ahead, from seq on
        self._kept = np.empty(0, dtype=bool)
        self.stalls = 0  # stalls generated so far

    def _generate(self) -> None:
        """:data:`BLOCK` more samples: their instants and whether each is kept."""
        p, h = self.params, self.h
        seq = self.seq + len(self._t) + np.arange(BLOCK)
        dev = np.zeros(BLOCK)  # dt_i - h of the step after each sample
        if p.jitter:
            dev += h * p.jitter * self._rng[DaqStream.JITTER].uniform(-1.0, 1.0, BLOCK)
        if p.pause_every:
            stalls = self._rng[DaqStream.PAUSE].poisson((h + dev) / p.pause_every)
            self.stalls += int(stalls.sum())
            dev += p.pause_length * stalls
        # D of these samples and the next one's, summed in order from the last D
        offsets = np.cumsum(np.concatenate(([self._offset], dev)))
        t = seq * h + offsets[:-1]
        self._offset = float(offsets[-1])
        kept = (
            self._rng[DaqStream.DROP].random(BLOCK) >= p.drop
            if p.drop
            else np.ones(BLOCK, dtype=bool)
        )
        self._t = np.concatenate((self._t, t))
        self._kept = np.concatenate((self._kept, kept))

    def take(self, n: int) -> Samples:
        """The next ``n`` samples."""
        while len(self._t) < n:
            self._generate()
        return self._hand_out(n)

    def until(self, t_end: float) -> Samples:
        """The samples taken before ``t_end`` (s), from the next one on (maybe none)."""
        while not len(self._t) or self._t[-1] < t_end:
            self._generate()
        return self._hand_out(int(np.searchsorted(self._t, t_end, side="left")))

    def _hand_out(self, n: int) -> Samples:
        out = Samples(self.seq, self._t[:n], self._kept[:n])
        self._t, self._kept = self._t[n:], self._kept[n:]
        self.seq += n
        return out
