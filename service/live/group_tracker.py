"""This member's place in its service group: who the members are, which rigs are ours,
and the rigs that moved (handed over to another member, taken over from one).

Ownership changes at once for Zenoh's callbacks (:class:`~..core.ownership.Membership`);
the worker acts on a change in order with the samples: it hands over the rigs we no
longer own and notes the ones we take over (their stream starts afresh when their
next sample comes). A member that started before it saw the group (its tokens were
still on their way) counts what it owns now as taken over, once.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from plant import wire

from ..core.config import ServiceConfig
from ..core.ownership import Membership, owner
from ..core.recording.interface import Recording
from .history_fetch import FETCH_S
from .recovery import SETTLE_MAX
from .rig import Rig, RigTable

JOIN_WAIT = 5.0  # s a member that connects out waits for its first peer before joining
JOIN_GRACE = 5.0  # s after start in which the first members seen were there before us
CATCH_UP_S = SETTLE_MAX + FETCH_S  # s a joining member's catch-up of a rig takes at most


@dataclass(frozen=True)
class MemberChange:
    """The member set the worker last acted on (``old``), the current one, and why."""

    old: frozenset[str]
    new: frozenset[str]
    why: str


class GroupTracker:
    """Membership, ownership and handovers of one member."""

    def __init__(
        self,
        config: ServiceConfig,
        rigs: RigTable,
        log: Callable[[str], None],
        recording: Recording,
    ) -> None:
        self.group, self.name = config.group, config.name
        self.max_rigs = config.max_rigs
        self.stale_after = config.stale_after
        self.rigs = rigs
        self.log = log
        self.recording = recording
        self.membership = Membership(config.group, config.name)
        self.acted: frozenset[str] = self.membership.members  # the set last acted on
        self.started_alone = True  # no other member was known at start
        self.joined_members: frozenset[str] = frozenset()  # the others, when we joined
        self.joined_at = time.monotonic()
        self.not_owned = 0  # messages of rigs another member owns (dropped by key)
        self.others: dict[str, float] = {}  # rig another member owns -> last seen (bounded)
        self._others_lock = threading.Lock()  # (the callbacks write it, the worker reads)
        self.pending: dict[str, str] = {}  # rig taken over, not served yet -> from whom
        self.handovers: Counter = Counter()  # "in" / "out"
        self.by_rig: Counter = Counter()  # handovers per rig name, served now or not

    # -- Zenoh's callback threads -------------------------------------------------
    def is_ours(self, rig: str) -> bool:
        """True when we own ``rig``; else its message is another member's: counted, and
        the rig remembered as someone else's (bounded)."""
        if self.membership.owns(rig):
            return True
        self.not_owned += 1
        if rig in self.others or len(self.others) < 4 * self.max_rigs:
            with self._others_lock:
                self.others[rig] = time.monotonic()
        return False

    def member_seen(self, member: str, present: bool) -> bool:
        """A member's token came or went: ownership changes now; True if the set moved."""
        old, new = self.membership.change(member, present)
        return old != new

    # -- the worker --------------------------------------------------------------
    def joined(self, present: set[str], live_rigs: list[str]) -> None:
        """We join the group with the members ``present`` (before any sample is taken);
        the live rigs we own were theirs."""
        self.membership.set_members(present)
        self.acted = self.membership.members
        self.started_alone = not present
        self.joined_members = frozenset(present)
        self.joined_at = time.monotonic()
        if present:
            for rig in live_rigs:
                if wire.RIG_ID.match(rig) and self.membership.owns(rig):
                    self.note_taken(rig, owner(present, rig), f"joined group {self.group}")

    def moved(self) -> bool:
        """The member set changed since the worker last acted on it."""
        return self.membership.members != self.acted

    def change(self) -> MemberChange | None:
        """The change to act on (None: none), said in the log. A change that shows we
        came up before we saw the group counts the rigs we own now, including those we
        started on our own meanwhile (briefly estimated twice), as taken over."""
        old, new = self.acted, self.membership.members
        if old == new:
            return None
        self.acted = new
        me = self.name
        late_join = (
            self.started_alone and old == {me} and time.monotonic() - self.joined_at < JOIN_GRACE
        )
        if late_join:
            old = new - {me}
            self.joined_members = frozenset(old)
            for name, rig in self.rigs.items():
                before = owner(old, name)
                if owner(new, name) == me and before is not None and rig.taken_from is None:
                    self.note_taken(name, before, "we saw the group after starting")
        self.started_alone = False
        changes = []
        if came := sorted(new - old):
            changes.append(f"{', '.join(came)} joined")
        if went := sorted(old - new):
            changes.append(f"{', '.join(went)} left")
        why = "; ".join(changes)
        self.log(f"group {self.group}: {why}; {len(new)} member(s)")
        return MemberChange(frozenset(old), new, why)

    def leaving(self, change: MemberChange) -> list[tuple[str, str]]:
        """The served rigs another member owns after ``change``, with their new owner."""
        moved = [(name, owner(change.new, name)) for name in self.rigs]
        return [(name, to) for name, to in moved if to != self.name]

    def hand_out(self, rig: Rig, to: str, why: str) -> None:
        """``rig`` (no longer served) went to ``to``: counted and said."""
        self.handovers["out"] += 1
        self.by_rig[rig.name] += 1
        self.log(f"[{rig.name}] handed over to {to} ({why})")
        self.recording.warn(rig.name, rig.pipe.last_t, f"handed over to {to} ({why})")
        with self._others_lock:
            self.others[rig.name] = time.monotonic()

    def take_over(self, change: MemberChange, live: set[str]) -> list[str]:
        """Note the live rigs (``live``: by their tokens, or another member's recent
        messages) that ``change`` gave us, not served yet; returns them."""
        taken = []
        now = time.monotonic()
        with self._others_lock:
            seen = list(self.others.items())
        live = live | {r for r, t in seen if now - t < self.stale_after}
        for rig in sorted(live):
            if (
                rig in self.rigs
                or owner(change.new, rig) != self.name
                or not wire.RIG_ID.match(rig)
            ):
                continue
            before = owner(change.old, rig)
            if before is not None and before != self.name:
                with self._others_lock:
                    self.others.pop(rig, None)
                self.note_taken(rig, before, change.why)
                taken.append(rig)
        return taken

    def note_taken(self, rig: str, before: str, why: str) -> None:
        """Count a handover in: ``rig`` was ``before``'s and is ours now (its pipeline,
        when its next sample comes, starts afresh and says from whom)."""
        served = self.rigs.get(rig)
        if served is not None:
            served.taken_from = before
        else:
            self.pending[rig] = before
        self.handovers["in"] += 1
        self.by_rig[rig] += 1
        self.log(f"[{rig}] taken over from {before} ({why})")

    def claim(self, rig: Rig, seq: int, resumed: bool = False) -> str | None:
        """A rig served from now on, its stream picked up at ``seq`` (``resumed``: where
        the group's estimates of it ended, after a catch-up): the member it was taken
        over from, if any. A rig first seen mid-stream just after we joined a running
        group was someone's, though no handover said so (the rigs the join saw alive
        were counted then; a joining member's catch-up of the others may take
        :data:`CATCH_UP_S` s more)."""
        before = self.pending.pop(rig.name, None)
        joined = self.joined_members
        grace = JOIN_GRACE + (CATCH_UP_S if resumed else 0.0)
        if (
            before is None
            and joined
            and seq > 0
            and time.monotonic() - self.joined_at < grace
            and rig.name not in self.by_rig
        ):
            before = owner(joined, rig.name)
            self.note_taken(rig.name, before, "seen mid-stream just after joining")
        rig.taken_from = before
        return before
