"""The wire format: round trip and a named rejection for every kind of bad message."""

from __future__ import annotations

import json

import numpy as np
import pytest

import estimators
from plant import wire
from plant.sources import SimulatedRig
from service.core import messages


def _good(**changes) -> dict:
    msg = {
        "schema": wire.POSITION_SCHEMA,
        "rig": "r1",
        "seq": 20,
        "h": 1e-3,
        "t": [0.020, 0.021, 0.022],
        "y": [0.1, 0.2, 0.3],
    }
    msg.update(changes)
    return msg


def _bytes(msg) -> bytes:
    return json.dumps(msg).encode()


def test_round_trip_is_exact():
    b = SimulatedRig(duration=0.05, seed=3).read(50)[0]
    back = wire.decode_position(wire.encode_position(b), "rig0")
    np.testing.assert_array_equal(back.y, b.y)
    np.testing.assert_array_equal(back.t, b.t)
    np.testing.assert_array_equal(back.truth.a, b.truth.a)
    np.testing.assert_array_equal(back.analytic.v, b.analytic.v)
    assert (back.rig, back.seq, back.h) == ("rig0", 0, 1e-3)


@pytest.mark.parametrize(
    ("payload", "kind", "text"),
    [
        (b"{not json", "not_json", "not JSON"),
        (b"[1, 2]", "not_json", "not a JSON object"),
        (_bytes(_good(schema="derivscope.position/0")), "schema", "schema is"),
        (_bytes({k: v for k, v in _good().items() if k != "schema"}), "schema", "schema is"),
        (_bytes({k: v for k, v in _good().items() if k != "h"}), "fields", "missing fields ['h']"),
        (_bytes(_good(extra=1)), "fields", "unexpected fields ['extra']"),
        (_bytes(_good(rig="other")), "fields", "differs from the key"),
        (_bytes(_good(seq=-1)), "fields", "seq must"),
        (_bytes(_good(h=0)), "fields", "h must"),
        (_bytes(_good(h=0.5)).replace(b"0.5", b"1e400"), "fields", "out of range"),
        (_bytes(_good(seq=2**63)), "fields", "seq must"),
        (b"[" * 400 + b"]" * 400, "not_json", "not"),
        (_bytes(_good(t=[[[[[1.0]]]]])), "fields", "numbers only"),
        (_bytes(_good(schema="derivscope.position/1")), "schema", "analytic"),
        (_bytes(_good(y=[0.1, 0.2])), "length", "t has 3 values, y has 2"),
        (_bytes(_good(y=[0.1, float("nan"), 0.3])), "nonfinite", "y[1] is nan"),
        (_bytes(_good(t=[0.020, float("inf"), 0.022])), "nonfinite", "t[1] is inf"),
        (_bytes(_good(y=[0.1, "x", 0.3])), "fields", "numbers only"),
        (_bytes(_good(t=[0.020, 0.021, 0.021])), "time", "t[2] = 0.021 s repeats"),
        (_bytes(_good(t=[0.020, 0.019, 0.022])), "time", "t[1] = 0.019 s goes back"),
        (
            _bytes(_good(t=[0.020, 0.021, 0.020, 0.03, 0.04, 0.05, 0.06, 0.07], y=[0.1] * 8)),
            "time",
            "t[2] = 0.02 s goes back",
        ),
        (
            _bytes(_good(t=[0.1, 0.2, 0.3, 0.4, 0.5, 0.5, 0.6, 0.7, 0.8, 0.9], y=[0.1] * 10)),
            "time",
            "t[5] = 0.5 s repeats t[4]",
        ),
        (_bytes(_good(schema="derivscope.position/3", t=[0.020, 0.021, 0.0235])), "time", "t[2]"),
        (_bytes(_good(schema="derivscope.position/3", t=[0.0, 0.001, 0.002])), "time", "t[0]"),
        (_bytes(_good(truth={"y": [1, 2, 3], "v": [1, 2]})), "fields", "exactly y, v, a"),
        (_bytes(_good(truth={"y": [1, 2, 3], "v": [1, 2], "a": [1, 2, 3]})), "length", "truth.v"),
        (b"x" * 2000, "oversize", "cap 1000"),
    ],
)
def test_each_bad_message_is_named(payload, kind, text):
    with pytest.raises(wire.WireError, match=None) as info:
        wire.decode_position(payload, "r1", max_bytes=1000)
    assert info.value.kind == kind
    assert text in str(info.value)
    assert kind in wire.DECODE_KINDS and kind in messages.REJECT_KINDS


def test_rig_is_read_from_the_key():
    assert wire.rig_from_key("derivscope/rig/abc/position") == "abc"
    assert wire.rig_from_key("other/rig/abc/position") is None


def test_estimates_hold_every_method_and_nan_is_null():
    est = estimators.Estimate(np.zeros(2), np.array([np.nan, 1.0]), np.ones(2))
    raw = messages.encode_estimates("r", 7, np.array([0.007, 0.008]), {"a": est, "b": est}, "s")
    msg = json.loads(raw)
    assert msg["schema"] == messages.ESTIMATES_SCHEMA
    assert (msg["rig"], msg["service"], msg["seq"], msg["t"]) == ("r", "s", 7, [0.007, 0.008])
    assert set(msg["methods"]) == {"a", "b"}
    assert msg["methods"]["b"] == {
        "position": [0.0, 0.0],
        "velocity": [None, 1.0],
        "acceleration": [1.0, 1.0],
    }


@pytest.mark.parametrize("n", [1, 3, wire.SHORT, wire.SHORT + 1, 50])
def test_the_time_check_is_the_same_for_short_and_long_messages(n):
    """Short messages are checked on Python floats, long ones with arrays: the same
    sample is named either way, and the tolerance is the same."""
    h, seq = 1e-3, 123_456
    good = [(seq + i) * h for i in range(n)]
    assert wire._first_off_time(good, np.array(good), seq, h) is None
    for i in {0, n // 2, n - 1}:
        off = list(good)
        off[i] += 2e-6 * h  # twice the tolerance
        assert wire._first_off_time(off, np.array(off), seq, h) == i
        off[i] = good[i] + 0.5e-6 * h  # within it
        assert wire._first_off_time(off, np.array(off), seq, h) is None
