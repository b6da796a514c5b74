"""Budgets no peer can blow, without Zenoh: a tiny ``h`` refused before anything is
built, a huge window kept off a rig, ``h`` flipping refused after a few changes, a
flooding rig held to its share of the queue."""

from __future__ import annotations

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
from service.live.intake import SHARE, Intake, Item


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
    assert intake.take_shed() == {"flood": 5000 - 800 // SHARE}
    taken = intake.take(0.0)
    assert len(taken) == 800 // SHARE + 50
    assert all(intake.put(item("flood")) for _ in range(800 // SHARE))  # its share again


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
