"""Property-based fuzz (hypothesis): the decoder never raises anything but a named
WireError, and the stream rules accept exactly what a reference model of them accepts."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plant import wire
from service.core.config import ServiceConfig, load
from service.core.gate import H_CHANGES
from service.core.kinds import ItemKind
from service.core.pipeline import RigPipeline
from service.core.zenoh_session import make_config
from service.live.intake import Item
from service.live.service import Service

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


@pytest.fixture(scope="module")
def session():
    s = zenoh.open(make_config())  # a real session on loopback: the service publishes
    yield s
    s.close()


_payloads = st.one_of(
    st.binary(max_size=64),
    st.tuples(st.integers(0, 3000), st.integers(1, 5), st.sampled_from([1e-3, 2e-3])),
)


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(st.tuples(st.sampled_from(["r1", "r2"]), _payloads), max_size=40))
def test_the_service_counts_every_message_once_and_accepts_what_the_model_does(session, messages):
    """Arbitrary mixes of garbage and valid batches for two rigs, all arriving at once:
    nothing raises out of the service, every message is accepted or counted under exactly
    one kind, and the accepted samples are those of the model (first, h change, seq
    ahead by at most 1 s of samples: else duplicate or seq_jump; at most H_CHANGES changes
    of h, then h_flip)."""
    cfg = ServiceConfig(methods=load(methods=["backward"]).methods)
    svc = Service(cfg, session, log=lambda m: None)
    # per rig: h, next seq, samples, h changes (all arrive at once: past H_CHANGES, a
    # further change is refused as h_flip)
    items, model = [], {"r1": [None, None, 0, 0], "r2": [None, None, 0, 0]}
    for rig, p in messages:
        if isinstance(p, bytes):
            payload = p
        else:
            seq, n, h = p
            t = (seq + np.arange(n)) * h
            payload = wire.encode_position(wire.PositionBatch(rig, seq, h, t, np.sin(t)))
            m = model[rig]
            if m[0] is not None and h != m[0] and m[3] >= H_CHANGES:
                pass  # h_flip
            elif m[0] is not None and h == m[0] and seq < m[1]:
                pass  # duplicate
            elif m[0] is not None and h == m[0] and (seq - m[1]) * h > 1.0 + 1e-12:
                pass  # seq_jump
            else:
                m[3] += m[0] is not None and h != m[0]
                m[0], m[1], m[2] = h, seq + n, m[2] + n
        items.append(Item(ItemKind.SAMPLE, wire.position_key(rig), payload, 0.0))
    svc.worker.handle_items(items)
    assert svc.counts["messages_in"] == len(items)
    accepted = sum(r.pipe.messages for r in svc.rigs.values())
    rejected = svc.ledger.rejected
    assert accepted + sum(rejected.values()) - rejected["gap"] - rejected["h_change"] == len(items)
    for rig, (_, _, samples, _) in model.items():
        assert (svc.rigs[rig].pipe.samples if rig in svc.rigs else 0) == samples
