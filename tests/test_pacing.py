"""The recording process's pacer on a real pipe: it pauses while a hand-over is young and
the next one has not come, and goes on at once when the recording is behind or past its
budget."""

from __future__ import annotations

import multiprocessing as mp
import time

from service.core.recording.pacing import Pacer

PAUSE = 0.02  # s: long beside a call's own cost, so that a pause taken shows


def _pipe():
    reader, writer = mp.get_context("spawn").Pipe(duplex=False)
    return reader, writer


def _timed(pacer: Pacer, calls: int) -> float:
    t0 = time.monotonic()
    for _ in range(calls):
        pacer()
    return time.monotonic() - t0


def test_a_young_hand_over_with_nothing_waiting_is_paced():
    reader, writer = _pipe()
    with reader, writer:
        pacer = Pacer(reader, budget=10.0, pause=PAUSE)
        assert _timed(pacer, 3) < PAUSE  # not started: no hand-over to pace
        pacer.start()
        assert _timed(pacer, 5) >= 5 * PAUSE * 0.9  # (a timer may fire a little early)
        assert pacer.pauses == 5


def test_a_waiting_hand_over_ends_the_pauses_until_the_next_start():
    reader, writer = _pipe()
    with reader, writer:
        pacer = Pacer(reader, budget=10.0, pause=0.1)
        pacer.start()
        writer.send("the next hand-over")
        assert _timed(pacer, 10) < 0.5  # 1 s if each call paused
        assert pacer.pauses == 0
        assert reader.recv() == "the next hand-over"  # (the pacer only looks)
        pacer.start()
        pacer()
        assert pacer.pauses == 1


def test_the_pauses_end_with_the_budget():
    reader, writer = _pipe()
    with reader, writer:
        budget = 4 * PAUSE
        pacer = Pacer(reader, budget=budget, pause=PAUSE)
        pacer.start()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3 * budget:
            pacer()
        assert 1 <= pacer.pauses <= 4
        assert _timed(pacer, 100) < 100 * PAUSE / 2  # past the budget: at once


def test_a_closed_pipe_ends_the_pauses():
    """The owner gone (its end closed): the recording reads the end at once."""
    reader, writer = _pipe()
    with reader:
        writer.close()
        pacer = Pacer(reader, budget=10.0, pause=1.0)
        pacer.start()
        assert _timed(pacer, 5) < 0.5
        assert pacer.pauses == 0
