"""Budgets no peer can blow, without Zenoh: a tiny ``h`` refused before anything is
built, a huge window kept off a rig, ``h`` flipping refused after a few changes, a
flooding rig held to its share of the queue."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from plant import wire
from plant.wire import PositionBatch
from service.core import budget
from service.core.config import MethodConfig, ServiceConfig
from service.core.gate import H_CHANGE_WINDOW, H_CHANGES
from service.core.kinds import ItemKind, RejectKind
from service.core.pipeline import RigPipeline
from service.live.intake import RATE_BURST, RATE_MARGIN, SHARE, Intake, Item, ShedReason


def _batch(seq: int, h: float, n: int = 10, rig: str = "r") -> PositionBatch:
    return PositionBatch(rig, seq, h, (seq + np.arange(n)) * h, np.zeros(n))


def _at(pipe: RigPipeline, b: PositionBatch, arrival: float):
    """One batch through the pipeline as arriving at ``arrival`` (wall s): its rejection."""
    _, _, rejections = pipe.accept_many([b], [arrival])
    return rejections[0] if rejections else None


def test_a_tiny_h_is_refused_before_anything_is_built():
    pipe = RigPipeline("r", ServiceConfig())
    for seq in range(0, 50, 10):
        res, _, rej = pipe.accept(_batch(seq, 1e-6))
        assert res is None and rej.kind == RejectKind.BUDGET
    assert "5000000 samples" in rej.message and "per-rig budget of 64 MiB" in rej.message
    assert pipe.rejected == {RejectKind.BUDGET: 5}
    assert pipe.bank.estimators == {} and pipe.scorer.rolling is None and pipe.h is None
    # the same rig at a sane h afterwards is served (nothing half-built in the way)
    res, _, rej = pipe.accept(_batch(0, 1e-3))
    assert rej is None and res is not None and set(res.estimates) == set(pipe.bank.names)


def test_the_budget_holds_the_figures_it_says():
    cfg = ServiceConfig()
    assert budget.rig_refusal(cfg, 1e-3, 4) is None
    assert budget.rig_refusal(cfg, 1e-4, 4) is None  # 10 kHz: 50000-sample windows
    need = budget.scoring_bytes(cfg, 1e-6, 4)
    assert need == 8 * (5_000_000 * 24 + 4 * 20_000) > budget.RIG_BYTES


def test_a_method_beyond_its_budget_is_refused_at_start_or_kept_off_a_rig():
    big = MethodConfig("big", "algebraic", {"T_samples": 1_000_000})
    with pytest.raises(ValueError, match="method 'big': its windows .* per-method budget"):
        ServiceConfig(methods=(big,))
    # half a second of window: 500 samples at 1 ms, 500000 at 1 us (32 MiB a rig)
    half = MethodConfig("big", "algebraic", {"T": 0.5})
    cfg = ServiceConfig(
        methods=(half, MethodConfig("backward", "backward", {})), metrics_window=0.01
    )
    pipe = RigPipeline("r", cfg)
    res, warnings, rej = pipe.accept(_batch(0, 1e-6, 300))
    assert rej is None and list(res.estimates) == ["backward"]
    assert [k for k, _ in warnings] == [RejectKind.BUDGET]
    assert "per-method budget of 16 MiB" in pipe.unavailable["big"]
    assert pipe.rejected[RejectKind.BUDGET] == 1


def test_h_flipping_is_refused_after_a_few_changes_and_never_rebuilt_per_message():
    pipe = RigPipeline("r", ServiceConfig())
    t0 = 1000.0
    seq, starts = 0, []
    for i in range(12):  # a change with every message, 0.1 s apart
        h = 1e-3 if i % 2 == 0 else 2e-3
        starts.append(_at(pipe, _batch(seq, h), t0 + 0.1 * i))
        seq += 10
    refused = [r for r in starts if r is not None]
    assert pipe.rejected[RejectKind.H_CHANGE] == H_CHANGES
    # after the third change the stream stays at 2 ms: every later 1 ms message is refused
    # (i = 4, 6, 8, 10), the 2 ms ones go on with it
    assert len(refused) == 4 and pipe.h == 2e-3
    assert all(r.kind == RejectKind.H_FLIP for r in refused)
    assert "refused until it settles" in refused[0].message
    # once the window has passed, a change is accepted again
    assert _at(pipe, _batch(seq, 5e-3), t0 + 1.2 + H_CHANGE_WINDOW) is None and pipe.h == 5e-3


def test_a_flooding_rig_is_held_to_its_share_and_the_others_keep_every_message():
    intake = Intake(max_messages=800, max_bytes=1 << 20)

    def item(rig: str) -> Item:
        return Item(ItemKind.SAMPLE, wire.position_key(rig), b"x" * 100, time.monotonic(), rig=rig)

    flood = [intake.put(item("flood")) for _ in range(5000)]
    good = [intake.put(item("good")) for _ in range(50)]
    assert sum(flood) == 800 // SHARE and all(good)
    assert intake.take_shed() == {("flood", ShedReason.RIG_SHARE): 5000 - 800 // SHARE}
    taken = intake.take(0.0)
    assert len(taken) == 800 // SHARE + 50
    assert all(intake.put(item("flood")) for _ in range(800 // SHARE))  # its share again


def _sample(rig: str, at: float) -> Item:
    return Item(ItemKind.SAMPLE, wire.position_key(rig), b"x" * 100, at, rig=rig)


def test_a_busy_queue_holds_each_rig_to_its_declared_rate_and_an_idle_one_to_nothing():
    h = 1e-3  # declared: 1000 samples/s, so at most 1000 messages/s
    intake = Intake(max_messages=80_000, max_bytes=1 << 30)
    intake.declare_rate("flood", h)
    intake.declare_rate("good", h)
    burst = int(RATE_MARGIN / h * RATE_BURST)  # what the bucket holds
    # an idle queue (the worker takes every message at once): flat out, nothing is shed
    t0 = time.monotonic()
    for i in range(3 * burst):
        assert intake.put(_sample("flood", t0)), i
        intake.take(0.0)
    assert intake.take_shed() == {}
    # a busy queue: one rig at 100x its rate for 2 s, the other at its own rate
    busy = [_sample("busy", t0) for _ in range(intake.busy_messages)]
    assert all(intake.put(b) for b in busy)
    t0, flood_in, good_in = t0 + 10.0, 0, 0
    for k in range(200_000):  # 100 000 messages/s for 2 s
        flood_in += intake.put(_sample("flood", t0 + k * 1e-5))
        if k % 100 == 0:
            good_in += intake.put(_sample("good", t0 + k * 1e-5))
    assert good_in == 2000  # every one of its messages
    # the flooder: its bucket's burst, then RATE_MARGIN times its rate (to one message)
    assert abs(flood_in - (burst + RATE_MARGIN / h * 2.0)) <= 2
    assert intake.take_shed() == {("flood", ShedReason.OVER_RATE): 200_000 - flood_in}


def test_a_peers_long_text_is_said_by_its_start_and_its_length(tmp_path):
    import json

    from plant.log_reader import BadLine, LogReader
    from service.live.ledger import shown

    name = "r" * 60_000
    payload = json.dumps(
        {"schema": wire.POSITION_SCHEMA, "rig": name, "seq": 0, "h": 1e-3, "t": [0.0], "y": [0.0]}
    ).encode()
    try:
        wire.decode_position(payload, "x" * 60_000, max_bytes=1 << 20)
    except wire.WireError as exc:
        text = str(exc)
    assert len(text) < 400 and "(60000 characters)" in text
    assert len(shown("\x00" * 60_000)) < 200
    reader = LogReader()
    reader.line("t,y")
    try:
        reader.line("0," + "9" * 5_000_000)
    except BadLine as exc:
        assert len(str(exc)) < 300 and "(5000000 characters)" in str(exc)
    else:
        raise AssertionError("a 5 MB number was taken")


def test_a_rig_file_that_is_not_text_or_nests_too_deep_is_named(tmp_path):
    from plant import rig_file

    deep, garbage = tmp_path / "deep.toml", tmp_path / "garbage.toml"
    deep.write_text("a = " + "[" * 100_000 + "]" * 100_000)
    garbage.write_bytes(bytes(range(128, 256)) * 4)
    with pytest.raises(ValueError, match=r"deep.toml: not valid TOML: nested too deep"):
        rig_file.load(deep)
    with pytest.raises(ValueError, match=r"garbage.toml: not a text \(UTF-8\) file"):
        rig_file.load(garbage)


def test_view_refuses_random_bytes_without_writing_a_repaired_file(tmp_path):
    from viewer.view import readable

    junk = tmp_path / "junk.rrd"
    junk.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ValueError, match="not a Rerun recording"):
        readable(junk)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.rrd"]


def test_a_variants_cost_is_its_cost_times_the_rigs_it_would_run_on():
    # 200000-sample windows: 12 MiB a rig (under the per-method budget), 768 MiB on 64
    assert budget.method_refusal("algebraic", 1e-3, {"T_samples": 200_000}) is None
    assert budget.variant_refusal("algebraic", {"T_samples": 200_000}, [1e-3] * 16) is None
    why = budget.variant_refusal("algebraic", {"T_samples": 200_000}, [1e-3] * 64)
    assert why is not None and "on the 64 rigs served" in why and "256 MiB" in why


def test_security_add_signs_new_identities_with_the_deployments_ca(tmp_path):
    from cryptography.x509 import load_pem_x509_certificate

    from service.core import security

    d = tmp_path / "lab"
    security.init(d, security.Identities(("rig0",), ("svc",)), port=17000)
    ca_before = (d / "ca.pem").read_bytes()
    rig0_key = (d / "rig0.key").read_bytes()
    new = security.Identities(("rig1",), ("svc2",), ("v1",), needs_member=False)
    written = security.add(d, new)
    assert [p.name for p in written] == ["rig1.json5", "svc2.json5", "v1.json5", "svc.json5"]
    ca = load_pem_x509_certificate((d / "ca.pem").read_bytes())
    assert (d / "ca.pem").read_bytes() == ca_before and (d / "rig0.key").read_bytes() == rig0_key
    for who in ("rig1", "svc2", "v1"):
        cert = load_pem_x509_certificate((d / f"{who}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)  # raises unless the deployment's CA signed it
    acl = json.loads((d / "svc.json5").read_text())["access_control"]
    assert {"id": "rig rig1", "cert_common_names": ["rig1"]} in acl["subjects"]
    members = next(s for s in acl["subjects"] if s["id"] == "members")
    assert members["cert_common_names"] == ["svc", "svc2"]
    svc2 = json.loads((d / "svc2.json5").read_text())  # the next port, dialling the first
    assert svc2["listen"]["endpoints"] == ["tls/127.0.0.1:17001"]
    assert svc2["connect"]["endpoints"] == ["tls/localhost:17000"]
    with pytest.raises(ValueError, match="distinct: rig1 twice"):
        security.add(d, security.Identities(("rig1",), (), needs_member=False))
    with pytest.raises(ValueError, match="not a deployment written by security init"):
        security.add(tmp_path, new)
