"""The gate classifies a batch against the stream and changes nothing: every action, with
what its holder counts, from the same stream before and after."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from plant.wire import PositionBatch
from service.core.gate import Stream, StreamAction, classify
from service.core.kinds import RejectKind, RigState


def _batch(seq: int, n: int = 10, h: float = 1e-3) -> PositionBatch:
    t = (seq + np.arange(n)) * h
    return PositionBatch("r", seq, h, t, np.sin(t))


def _stream() -> Stream:
    s = Stream()
    s.advance(_batch(0), arrival=0.0)
    s.advance(_batch(10), arrival=0.01)
    return s


@pytest.mark.parametrize(
    ("batch", "arrival", "state", "action", "counted"),
    [
        (_batch(20), 0.02, RigState.ONLINE, StreamAction.NEXT, None),
        (_batch(30), 0.02, RigState.ONLINE, StreamAction.GAP, RejectKind.GAP),
        (_batch(20, h=2e-3), 0.02, RigState.ONLINE, StreamAction.H_CHANGE, RejectKind.H_CHANGE),
        (_batch(0), 0.02, RigState.ONLINE, StreamAction.DROP, RejectKind.DUPLICATE),
        (_batch(10**6), 0.02, RigState.ONLINE, StreamAction.DROP, RejectKind.SEQ_JUMP),
        (_batch(10**6), None, RigState.ONLINE, StreamAction.GAP, RejectKind.GAP),
        (_batch(0), 0.02, RigState.OFFLINE, StreamAction.NEW_RUN, None),
    ],
)
def test_each_batch_is_classified_and_the_stream_is_left_as_it_was(
    batch, arrival, state, action, counted
):
    stream = _stream()
    before = copy.deepcopy(stream)
    d = classify(stream, state, batch, arrival)
    assert stream == before  # no side effect: the holder applies the decision
    assert d.action is action and d.counted == counted
    assert (d.rejection is not None) == (action is StreamAction.DROP)
    if action is StreamAction.NEW_RUN:
        assert d.state is RigState.ONLINE and [k for k, _ in d.warnings] == [RejectKind.NEW_RUN]


def test_a_first_batch_starts_the_stream_and_a_refused_one_is_followed():
    assert classify(Stream(), RigState.ONLINE, _batch(5)).action is StreamAction.START
    stream = _stream()
    d = classify(stream, RigState.ONLINE, _batch(0), arrival=5.0)
    assert d.action is StreamAction.DROP and d.rival is not None and d.rival.next_seq == 10
    assert stream.rival is None  # followed only once the holder keeps it
