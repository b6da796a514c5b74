"""What the service knows about each rig it serves, and (bounded) about rigs it does not
serve yet.

A :class:`Rig` holds its pipeline (stream, estimators, scores, state) and everything the
service knows besides; the :class:`RigTable` holds the served rigs by name, and two
small bounded tables of rigs not served yet: their liveliness (it travels apart from
the data and may overtake it) and the messages of theirs the intake shed.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

from plant import wire

from ..core.bank import ChannelPool
from ..core.config import ServiceConfig
from ..core.kinds import RigState
from ..core.pipeline import RigPipeline
from .ledger import MAX_NAMES


@dataclass
class Rig:
    """One served rig.

    Its state (``pipe.state``) moves with its liveliness token (:meth:`token`), its
    silence (:meth:`quiet_for`, :meth:`back`) and its data (the stream rules: a new run
    of an offline rig is online again)."""

    name: str
    pipe: RigPipeline
    alive: bool = True  # its liveliness token is present
    silent: bool = False  # offline because it went silent (not because its token went)
    last_seen: float | None = None  # monotonic s of its last message
    taken_from: str | None = None  # the group member it was taken over from
    last_metrics: float = -math.inf  # sample time (s) of its last metrics message
    samples_live: int = 0  # estimated and published as they came
    samples_recovered: int = 0  # estimated and published from the rig's history
    samples_rewarmed: int = 0  # estimated before, run again unpublished to warm up
    samples_unrecovered: int = 0  # lost for good: neither seen nor in the history

    def silence(self, now: float) -> float:
        """Seconds since its last message (0 before the first)."""
        return now - (self.last_seen if self.last_seen is not None else now)

    @property
    def quiet(self) -> bool:
        """Stale, or offline because it went silent: its next message ends that."""
        return self.silent or self.pipe.state == RigState.STALE

    def back(self) -> None:
        """It speaks again after a silence."""
        self.pipe.state = RigState.ONLINE
        self.silent = False

    def quiet_for(self, quiet: float, stale_after: float, offline_after: float) -> RigState | None:
        """Silent ``quiet`` s: ``stale`` past ``stale_after`` (a hung process may keep its
        token for Zenoh's whole lease), then ``offline`` past ``offline_after``. Returns
        the state it moved to (None: unchanged)."""
        pipe = self.pipe
        if pipe.state == RigState.ONLINE and quiet > stale_after:
            pipe.state = RigState.STALE
            return RigState.STALE
        if pipe.state == RigState.STALE and quiet > offline_after:
            pipe.state = RigState.OFFLINE
            self.silent = True
            return RigState.OFFLINE
        return None

    def token(self, alive: bool) -> bool:
        """Its liveliness token came or went; True when it came back to a rig that was
        offline (a new run: its stream starts afresh)."""
        self.alive = alive
        self.silent = False
        new_run = alive and self.pipe.state == RigState.OFFLINE
        if new_run:
            self.pipe.restart()
        self.pipe.state = RigState.ONLINE if alive else RigState.OFFLINE
        return new_run


class RigTable(Mapping[str, Rig]):
    """The served rigs by name (a read-only mapping), and what is known of the others."""

    def __init__(self, max_rigs: int) -> None:
        self.max_rigs = max_rigs
        self._served: dict[str, Rig] = {}
        self.pool = ChannelPool()  # the served rigs' estimators, one bank per method and h
        self.alive: dict[str, bool] = {}  # rigs not served: token present (<= 2 max_rigs)
        self.shed_until: dict[str, float] = {}  # rigs not served: their gaps are ours until
        # rigs that went offline and gave their slot to a new one: their last status
        # (the newest MAX_NAMES), so the status still shows what became of them
        self.retired: OrderedDict[str, dict] = OrderedDict()

    def __getitem__(self, name: str) -> Rig:
        return self._served[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._served)

    def __len__(self) -> int:
        return len(self._served)

    def get(self, name, default=None):
        return self._served.get(name, default)

    def full(self) -> bool:
        return len(self._served) >= self.max_rigs

    def add(self, name: str, config: ServiceConfig) -> Rig:
        """Serve ``name`` from now on, with what was known of it before."""
        self.retired.pop(name, None)  # (served again: its live status replaces it)
        pipe = RigPipeline(name, config, pool=self.pool)
        pipe.stream.shed_until = self.shed_until.pop(name, -math.inf)
        alive = self.alive.pop(name, True)
        pipe.state = RigState.ONLINE if alive else RigState.OFFLINE
        rig = self._served[name] = Rig(name, pipe, alive)
        return rig

    def offline_longest(self) -> Rig | None:
        """The served rig offline the longest (its slot can go to a new rig), or None."""
        gone = [r for r in self._served.values() if r.pipe.state == RigState.OFFLINE]
        return min(gone, key=lambda r: r.last_seen or -math.inf, default=None)

    def retire(self, name: str, summary: dict) -> Rig:
        """Serve the offline ``name`` no more, keeping ``summary`` (its last status)."""
        rig = self.remove(name)
        self.retired.pop(name, None)
        self.retired[name] = summary
        while len(self.retired) > MAX_NAMES:
            self.retired.popitem(last=False)
        return rig

    def remove(self, name: str) -> Rig:
        """Serve ``name`` no more (its liveliness stays known)."""
        rig = self._served.pop(name)
        rig.pipe.bank.forget()  # (its channels leave the shared banks)
        self.note_alive(name, rig.alive)
        return rig

    def note_alive(self, name: str, alive: bool) -> None:
        """The token of a rig not served came or went (valid names; bounded)."""
        if name in self.alive or len(self.alive) < 2 * self.max_rigs:
            self.alive[name] = alive

    def note_shed(self, name: str, now: float, until: float) -> None:
        """Gaps in ``name``'s messages arriving before ``until`` (monotonic s) are the
        service's own (overload), not an implausible jump: also for a rig whose first
        messages are still queued (its pipeline is made when they are handled)."""
        rig = self._served.get(name)
        if rig is not None:
            rig.pipe.stream.shed_until = until
            return
        for old in [n for n, t in self.shed_until.items() if t < now]:
            del self.shed_until[old]  # (expired: the table stays small)
        if name in self.shed_until or len(self.shed_until) < MAX_NAMES:
            self.shed_until[name] = until

    def live(self) -> set[str]:
        """Every rig whose liveliness token is present, served or not."""
        served = {name for name, rig in self._served.items() if rig.alive}
        return served | {name for name, alive in self.alive.items() if alive}

    @staticmethod
    def valid(name: str | None) -> bool:
        return name is not None and wire.RIG_ID.match(name) is not None
