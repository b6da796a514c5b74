"""Pauses between slices of a hand-over's work in the recording process, while it keeps
up with its hand-overs.

A burst of recording work delays the samples of the live path it overlaps by about its
own length, although the recording process runs at ``SCHED_IDLE`` (measured on the 2-core
host: at one rig a hand-over's Foxglove messages took 0.7 ms at once, and the samples
published during such a burst took 0.8 ms from rig to listener at the median instead of
0.35). So the Foxglove recorder logs its messages in slices and calls a :class:`Pacer`
between them: the work of a hand-over spreads over part of the interval until the next
one, and a sample it overlaps waits for a slice at most.
"""

from __future__ import annotations

import math
import time

PAUSE = 0.001  # s, the longest pause between two slices


class Pacer:
    """``pacer()`` waits up to ``pause`` s for the next hand-over on ``conn`` (a
    ``multiprocessing`` connection), while the hand-over begun at :meth:`start` is younger
    than ``budget`` s and no next one has come: a recording behind (a hand-over waiting)
    or past its budget goes on at once, so pacing never costs it more than ``budget`` s
    per hand-over."""

    def __init__(self, conn, budget: float, pause: float = PAUSE) -> None:
        self._conn = conn
        self.budget = budget
        self.pause = pause
        self.pauses = 0  # pauses taken so far
        self._until = -math.inf  # monotonic s: no pause from then on

    def start(self) -> None:
        """A hand-over's work begins: pauses allowed for ``budget`` s."""
        self._until = time.monotonic() + self.budget

    def __call__(self) -> None:
        if time.monotonic() >= self._until:
            return
        if self._conn.poll(self.pause):  # the next one (or the end) is here: full speed
            self._until = -math.inf
        else:
            self.pauses += 1
