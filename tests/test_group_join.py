"""A member that joins a running group counts the rigs it takes, once each: those its
join saw alive, and those it picks up afterwards mid-stream (a catch-up from where the
group's estimates ended, whose history may start at the rig's seq 0)."""

from __future__ import annotations

import time
from collections import Counter

from plant.sources import ReferenceSource
from service.core.config import load
from service.core.ownership import owner
from service.core.progress import Progress
from service.core.recording.interface import NoRecording
from service.live.group_tracker import GroupTracker
from service.live.ledger import Ledger
from service.live.prometheus import LatencyHistogram
from service.live.recovery import Recovery
from service.live.rig import RigTable
from service.live.serving import RigServing
from service.live.status import LatencyRing


def _joined(logs: list[str]) -> tuple[RigServing, GroupTracker, list[str]]:
    """``me`` joins group ``g`` where ``a`` runs, no rig seen alive at the join: the
    serving of its rigs (nothing published here), its tracker, and the rigs it owns."""
    config = load(methods=["backward"], group="g", name="me")
    rigs, recording, counts = RigTable(config.max_rigs), NoRecording(), Counter()
    group = GroupTracker(config, rigs, logs.append, recording)
    group.joined({"a"}, [])
    serving = RigServing(
        config,
        rigs,
        group,
        Ledger(rigs, counts, logs.append, recording),
        counts,
        None,  # (the publisher: the gate and the claim publish nothing)
        recording,
        (LatencyRing(100), LatencyHistogram()),
        logs.append,
        lambda rig: None,
        Recovery(),
    )
    ours = [f"rig{i}" for i in range(40) if owner({"a", "me"}, f"rig{i}") == "me"]
    return serving, group, ours


def _entries(rig: str, first_seq: int, n: int = 3) -> list:
    """``n`` messages of 10 samples of ``rig`` from ``first_seq`` (as the worker holds
    them: batch, arrival, recovered)."""
    source = ReferenceSource(duration=2.0, first_rig=int(rig.removeprefix("rig")))
    batches = [bs[0] for bs in source.batches(10)]
    start = first_seq // 10
    return [(b, time.monotonic(), True) for b in batches[start : start + n]]


def test_a_rig_caught_up_from_its_seq_0_where_the_group_left_it_is_a_handover():
    logs: list[str] = []
    serving, group, ours = _joined(logs)
    rig = ours[0]
    serving.recovery.set_resume({rig: Progress(rig, "g", 770, time.time())})
    serving._admit(rig, _entries(rig, 0))  # its history, from seq 0
    assert group.handovers["in"] == 1 and serving.rigs[rig].taken_from == "a"
    assert f"[{rig}] taken over from a (seen mid-stream just after joining)" in logs
    serving._admit(rig, _entries(rig, 30))  # (served now: counted once)
    assert group.handovers["in"] == 1 and group.by_rig[rig] == 1


def test_a_rig_seen_mid_stream_is_a_handover_and_a_fresh_one_is_not():
    logs: list[str] = []
    serving, group, ours = _joined(logs)
    serving._admit(ours[0], _entries(ours[0], 500))  # live, mid-stream, no catch-up
    serving._admit(ours[1], _entries(ours[1], 0))  # a run that starts now
    assert group.handovers["in"] == 1 and serving.rigs[ours[0]].taken_from == "a"
    assert serving.rigs[ours[1]].taken_from is None and f"[{ours[1]}] new rig" in logs
