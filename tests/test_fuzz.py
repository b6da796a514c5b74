"""Property-based fuzz (hypothesis): the decoder never raises anything but a named
WireError, and the stream rules accept exactly what a reference model of them accepts."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plant import wire
from service.config import ServiceConfig, load
from service.live.pipeline import RigPipeline

FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner),
    max_leaves=20,
)


def _check(payload: bytes) -> None:
    try:
        b = wire.decode_position(payload, "r1", max_bytes=4096)
    except wire.WireError as exc:
        assert exc.kind in wire.DECODE_KINDS and str(exc)
    else:
        assert isinstance(b, wire.PositionBatch) and len(b.t) == len(b.y) > 0
        assert np.isfinite(b.y).all() and b.rig == "r1"


@FAST
@given(st.binary(max_size=512))
def test_arbitrary_bytes_are_accepted_or_named(payload):
    _check(payload)


@FAST
@given(_json)
def test_arbitrary_json_is_accepted_or_named(obj):
    _check(json.dumps(obj).encode())


@FAST
@given(
    st.dictionaries(
        st.sampled_from(["schema", "rig", "seq", "h", "t", "y", "analytic", "truth", "x"]),
        _json,
    )
)
def test_position_shaped_objects_are_accepted_or_named(fields):
    msg = {"schema": wire.POSITION_SCHEMA, "rig": "r1", "seq": 0, "h": 1e-3, "t": [0.0]}
    msg.update(fields)
    _check(json.dumps(msg).encode())


def _batch(seq: int, n: int, h: float) -> wire.PositionBatch:
    t = (seq + np.arange(n)) * h
    return wire.PositionBatch("r1", seq, h, t, 0.01 * np.sin(t))


@FAST
@given(
    st.lists(
        st.tuples(st.integers(0, 60), st.integers(1, 8), st.sampled_from([1e-3, 2e-3])),
        min_size=1,
        max_size=25,
    ),
    st.integers(1, 6),
)
def test_stream_rules_match_a_reference_model(steps, group):
    """Batches fed in groups of any size (as the worker merges them) are accepted exactly
    when the model says: the first, an h change, or seq >= the next expected seq; a
    larger seq is a gap, a smaller one a duplicate (dropped)."""
    cfg = ServiceConfig(methods=load(methods=["backward"]).methods)
    pipe = RigPipeline("r1", cfg)
    batches = [_batch(seq, n, h) for seq, n, h in steps]
    accepted, kinds = 0, {"gap": 0, "duplicate": 0, "h_change": 0}
    h_model, next_model = None, None
    for b in batches:
        if h_model is None:
            h_model = b.h
        elif b.h != h_model:
            kinds["h_change"] += 1
            h_model = b.h
        elif b.seq < next_model:
            kinds["duplicate"] += 1
            continue
        elif b.seq > next_model:
            kinds["gap"] += 1
        next_model = b.seq + len(b)
        accepted += len(b)
    samples = 0
    for i in range(0, len(batches), group):
        results, _, _ = pipe.accept_many(batches[i : i + group])
        samples += sum(len(r.batch) for r in results)
    assert samples == accepted == pipe.samples
    assert {k: pipe.rejected[k] for k in kinds} == kinds
    assert pipe.next_seq == next_model
