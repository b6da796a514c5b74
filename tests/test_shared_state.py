"""The state Zenoh's callback threads, the catch-up and the member check write while the
worker reads it: the worker's reads never see it change under them (a set changed
during the worker's iteration once killed a group member's worker mid-handover)."""

from __future__ import annotations

import sys
import threading

import pytest

from service.core.config import load
from service.core.ownership import owner
from service.core.recording.interface import NoRecording
from service.live.group_tracker import GroupTracker, MemberChange
from service.live.recovery import Recovery
from service.live.rig import RigTable

ROUNDS = 20_000  # writes by the other thread at least, while the worker reads ...
READS = 20  # ... at least this many times


@pytest.fixture
def fast_switching():
    """The GIL handed over every microsecond: a read that is not atomic is cut often."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    yield
    sys.setswitchinterval(old)


def _while_writing(write, read) -> int:
    """Call ``read`` over and over while another thread calls ``write(i)`` for i = 0, 1,
    ... : ``ROUNDS`` times, and on until ``read`` ran ``READS`` times; how many writes
    (an exception in either thread fails the test)."""
    failed: list[BaseException] = []
    reads = [0]
    writes = [0]

    def writer() -> None:
        try:
            while writes[0] < ROUNDS or reads[0] < READS:
                write(writes[0])
                writes[0] += 1
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            failed.append(exc)

    t = threading.Thread(target=writer)
    t.start()
    while t.is_alive():
        read()
        reads[0] += 1
    t.join()
    assert not failed, failed
    return writes[0]


def test_the_rigs_caught_up_are_read_whole_while_other_threads_change_them(fast_switching):
    recovery = Recovery()

    def write(i: int) -> None:  # (a catch-up requested, one ended, one dropped)
        assert recovery.start_catching(f"rig{i % 50}") or f"rig{i % 50}" in recovery.catching
        if i % 3 == 0:
            recovery.stop_catching([f"rig{(i + 7) % 50}"])
        if i % 5 == 0:
            recovery.forget(f"rig{(i + 11) % 50}")

    seen: list[int] = []
    _while_writing(write, lambda: seen.append(sum(1 for _ in recovery.catching)))
    assert len(seen) >= READS and max(seen) <= 50
    recovery.stop_catching([f"rig{i}" for i in range(50)])
    assert recovery.catching == frozenset()
    assert recovery.start_catching("rig1") and not recovery.start_catching("rig1")


def test_a_take_over_reads_the_rigs_of_others_while_callbacks_note_them(fast_switching):
    config = load(methods=["backward"], group="g", name="me", max_rigs=ROUNDS)  # (all kept)
    group = GroupTracker(config, RigTable(config.max_rigs), lambda _: None, NoRecording())
    group.joined({"a"}, [])
    theirs = [f"rig{i}" for i in range(3 * ROUNDS) if owner({"a", "me"}, f"rig{i}") == "a"]
    change = MemberChange(frozenset({"a"}), frozenset({"a", "me"}), "me joined")
    taken: list[str] = []

    def write(i: int) -> None:  # a callback: a message of a rig "a" owns, new each time
        assert not group.is_ours(theirs[i % len(theirs)])

    writes = _while_writing(write, lambda: taken.extend(group.take_over(change, set())))
    assert taken == []  # (none of them is ours)
    assert set(group.others) == set(theirs[:writes]) and group.not_owned == writes
