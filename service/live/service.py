"""The estimator service: Zenoh in, every estimator on every rig, Zenoh and Rerun out.

Zenoh callbacks only hand messages to the bounded :class:`~.intake.Intake` (and count
their own failures: Zenoh swallows exceptions raised in callbacks). One worker thread
(:class:`~.worker.Worker`) takes everything queued at once, decodes it, groups it by rig
and serves each rig's batches (:class:`~.serving.RigServing`: gate, estimate, publish,
score, record), and only then hands the results to the recording (its own process in
`serve`). When the service cannot keep up, the intake sheds whole messages (rejection
kind ``overload``): the rig's stream sees a counted gap and its estimators restart
cleanly.

The collaborators, one job each: :class:`~.rig.RigTable` (what is known of each rig),
:class:`~.ledger.Ledger` (rejections and warnings), :class:`~.group_tracker.GroupTracker`
(membership, ownership, handovers), :class:`~.variants_controller.VariantsController`,
:class:`~.publisher.Publisher` and :mod:`.status` (the snapshot, a pure function).
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable

import zenoh
from zenoh import ext

from plant import wire

from ..core import messages, zenoh_session
from ..core.config import ServiceConfig
from ..core.kinds import ItemKind
from ..core.ownership import member_from_key, member_key, members_keys, owner
from ..core.pipeline import RigPipeline
from ..core.recording.interface import NoRecording, Recording
from . import status
from .group_tracker import JOIN_WAIT, GroupTracker
from .intake import Intake, Item
from .ledger import Ledger
from .member_check import MemberCheck
from .prometheus import LatencyHistogram
from .publisher import Publisher
from .recovery import CatchUp, Recovery
from .rig import RigTable
from .serving import RigServing
from .status import LatencyRing
from .variants_controller import VariantsController
from .worker import SWITCH_INTERVAL, Worker

INFO_TIMEOUT = 2.0  # s a new rig has to answer what it is
NO_RECORDING = NoRecording()


class Service:
    """Subscribe to every rig's positions, estimate, publish, record.

    ``start()`` declares the Zenoh entities and starts the worker; ``stop()`` drains
    what arrived (for at most ``drain_timeout`` s; the rest is shed and counted),
    closes the recording and undeclares everything (the session stays the caller's
    to close). ``recording`` is any :class:`~..core.recording.interface.Recording`
    (without one, the status's ``recording`` is null).
    """

    def __init__(
        self,
        config: ServiceConfig,
        session: zenoh.Session,
        recording: Recording = NO_RECORDING,
        log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
        status_interval: float = 0.0,
        connects: bool = False,
    ) -> None:
        self.session = session
        self.recording = recording
        self.log = log
        self.connects = connects  # the session connects out (to a router or peers)
        self.counts: Counter = Counter()
        self.intake = Intake(config.queue_messages, config.queue_bytes)
        self.latency = LatencyRing(20_000)  # s, arrival -> published
        self.latency_hist = LatencyHistogram()  # the same, all of them (serve --prometheus)
        self.rigs = RigTable(config.max_rigs)
        self.ledger = Ledger(self.rigs, self.counts, log, recording)
        self.group = GroupTracker(config, self.rigs, log, recording)
        self.publisher = Publisher(session, config.name, self.counts, config.group, config.history)
        self.recovery = Recovery()
        self._adv_rigs = self.recovery.historied  # rigs that keep a history (bounded)
        self._fetched: set[str] = set()  # rigs seen once (asked for their past if they had one)
        self.catch_up = CatchUp(
            session, config.group, self.recovery, self._on_caught, log, config.max_payload
        )
        self._publishers: dict[tuple[str, int], str] = {}  # a rig's advanced publisher -> rig
        self.variants = VariantsController(config, self.rigs, recording, log)
        self.serving = RigServing(
            config,
            self.rigs,
            self.group,
            self.ledger,
            self.counts,
            self.publisher,
            recording,
            (self.latency, self.latency_hist),
            log,
            self._ask_info,
            self.recovery,
            self._catch_up,
        )
        recorded = not isinstance(recording, NoRecording)
        self.worker = Worker(
            self.intake,
            self.serving,
            self.variants,
            self.ledger,
            self.counts,
            recording,
            recorded,
            self.latency,
            log,
            status_interval,
        )
        self._thread: threading.Thread | None = None
        self._entities: list = []
        self.member_check: MemberCheck | None = None  # (made when joining the group)
        self.max_payload = config.max_payload

    @property
    def config(self) -> ServiceConfig:
        """The configuration running (the variants added or removed since start in)."""
        return self.serving.config

    @property
    def method_names(self) -> list[str]:
        return [m.name for m in self.config.methods]

    @property
    def membership(self):
        return self.group.membership

    # -- Zenoh side (callbacks: hand on only) ----------------------------------
    def _on_sample(self, sample: zenoh.Sample, caught: bool = False) -> None:
        """A position message: of the shared subscription, or (``caught``) of a rig's
        catch-up; a rig fed by its catch-up is taken from it only."""
        try:
            key = str(sample.key_expr)
            rig = key.split("/", 3)[2]  # derivscope/rig/<rig>/position: the subscription
            if (rig in self.recovery.catching) != caught:
                return
            if not self.group.is_ours(rig):  # another member's: dropped by key alone
                return
            if not caught and rig not in self._fetched and self._fetch_past(rig, sample):
                return  # (this message comes again, from its history)
            recovered = self.recovery.take(rig, sample)
            if recovered is None:  # estimated before (by us or the member we take over from)
                return
            size = len(sample.payload)
            if size > self.max_payload:  # refused as oversize without copying it
                item = Item(ItemKind.SAMPLE, key, b"", time.monotonic(), rig=rig, oversize=size)
                self.intake.put(item)
                return
            payload = sample.payload.to_bytes()
            item = Item(ItemKind.SAMPLE, key, payload, time.monotonic(), rig=rig)
            item.recovered = recovered
            self.intake.put(item)
        except Exception:  # noqa: BLE001 - a callback must never raise into Zenoh
            self.ledger.callback_failed()

    def _on_caught(self, sample: zenoh.Sample) -> None:
        self._on_sample(sample, caught=True)

    def _on_publisher(self, sample: zenoh.Sample) -> None:
        """A rig's advanced publisher (one with a history) announced itself: its misses
        name the rig, and a member that leaves gives us its rigs with their history."""
        try:
            parts = str(sample.key_expr).split("/")
            at = parts.index("@adv")
            rig = parts[2]
            room = len(self._publishers) < 4 * self.rigs.max_rigs
            if sample.kind == zenoh.SampleKind.PUT and room and RigTable.valid(rig):
                self._publishers[(parts[at + 2], int(parts[at + 3]))] = rig
                self._adv_rigs.add(rig)
        except Exception:  # noqa: BLE001
            self.ledger.callback_failed()

    def _fetch_past(self, rig: str, sample: zenoh.Sample) -> bool:
        """Callback, a rig of ours seen for the first time: True if it has a past to
        fetch (its first message here is not its seq 0: it ran before we subscribed, or
        its messages went elsewhere), which its catch-up then brings first.
        A rig that starts after us is taken live from its first message, even if its
        process is gone before a catch-up could be declared. A member that joined a
        running group waits until the owner's estimates of the rig stop."""
        if len(self._fetched) >= 4 * self.rigs.max_rigs:
            return False
        self._fetched.add(rig)
        try:
            seq = wire.decode_position(sample.payload.to_bytes(), rig, self.max_payload).seq
        except wire.WireError:
            return False  # (refused by the worker, named)
        if seq == 0:
            return False
        self.catch_up.request(rig, settle=bool(self.group.joined_members))
        return True

    def _on_miss(self, miss) -> None:
        """Zenoh could not recover ``miss.nb`` messages of a publisher: the rig's next gap
        is a loss for good."""
        try:
            src = miss.source
            rig = self._publishers.get((str(src.zid), int(src.eid)))
            self.recovery.missed[rig or "?"] += miss.nb
        except Exception:  # noqa: BLE001
            self.ledger.callback_failed()

    def _catch_up(self, taken: list[str]) -> None:
        """Worker: the rigs ``taken`` over from a member that left, and those handed
        out: the ones with a history get (or lose) a catch-up."""
        for rig in [r for r in self.recovery.catching if not self.group.membership.owns(r)]:
            self.catch_up.drop(rig)
        for rig in taken:
            if rig in self._adv_rigs:
                self.catch_up.request(rig)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            alive = sample.kind == zenoh.SampleKind.PUT
            key = str(sample.key_expr)
            self.intake.put(Item(ItemKind.ALIVE, key, b"", time.monotonic(), alive))
        except Exception:  # noqa: BLE001
            self.ledger.callback_failed()

    def _ask_info(self, rig: str) -> None:
        """Ask a rig what it is; the answer comes back through the intake."""
        try:
            self.session.get(wire.info_key(rig), self._on_info, timeout=INFO_TIMEOUT)
        except Exception as exc:  # noqa: BLE001 - no info is not an error of the stream
            self.log(f"[{rig}] could not ask what the rig is: {exc}")

    def _on_info(self, reply: zenoh.Reply) -> None:
        try:
            if reply.ok is not None:
                key = str(reply.ok.key_expr)
                payload = reply.ok.payload.to_bytes()
                self.intake.put(Item(ItemKind.INFO, key, payload, time.monotonic()))
        except Exception:  # noqa: BLE001
            self.ledger.callback_failed()

    def _on_member(self, sample: zenoh.Sample) -> None:
        """A member's token came or went: ownership changes now (for the callbacks);
        the worker then hands over or takes over the rigs that moved, in order."""
        try:
            name = member_from_key(self.group.group, sample.key_expr)
            if name is None or name == self.group.name:
                return
            self.member_check.token(name, sample.kind == zenoh.SampleKind.PUT)
        except Exception:  # noqa: BLE001
            self.ledger.callback_failed()

    def _member_moved(self, name: str, present: bool) -> None:
        """A member answered as itself (``present``), or an admitted one's token went:
        ownership changes now; the worker hands over or takes over, in order."""
        try:
            if not present and name in self.group.membership.members:
                # the rigs with a history that its leaving gives us: fed by their catch-ups,
                # asked for before ownership moves (none of their live
                # messages is taken ahead of the history it continues)
                me, members = self.group.name, self.group.membership.members - {name}
                owns = self.group.membership.owns
                for rig in [r for r in list(self._adv_rigs) if not owns(r)]:
                    if owner(members, rig) == me:
                        self.catch_up.request(rig)
            if self.group.member_seen(name, present):
                key = member_key(self.group.group, name)
                self.intake.put(Item(ItemKind.MEMBERS, key, b"", time.monotonic()))
        except Exception:  # noqa: BLE001
            self.ledger.callback_failed()

    def _on_variants(self, query: zenoh.Query) -> None:
        """A variants request: the worker validates, applies and answers it (in order
        with the samples: a variant runs from the next batch on)."""
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b"{}"
            key = str(query.key_expr)
            item = Item(ItemKind.VARIANT, key, payload, time.monotonic(), request=query)
            if not self.intake.put(item):
                why = "the service is overloaded or stopping: try again"
                self.variants.answer(query, self.config, False, why)
        except Exception:  # noqa: BLE001
            self.ledger.callback_failed()

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(
                messages.status_key(self.group.name, self.group.group),
                messages.encode_json(self.status()),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
        except Exception as exc:  # noqa: BLE001
            self.ledger.callback_failed()
            self.log(f"status query failed: {exc}")

    # -- start and stop ---------------------------------------------------------
    def start(self) -> Service:
        self._warm_up()
        gc.collect()
        gc.freeze()  # what start-up loaded is never scanned again: no long gen-2 pauses
        if sys.getswitchinterval() > SWITCH_INTERVAL:
            sys.setswitchinterval(SWITCH_INTERVAL)  # Zenoh's threads get the GIL fast
        self.worker.take_snapshot()
        s = self.session
        self._join_group()
        self._thread = threading.Thread(target=self.worker.run, name="derivscope-worker")
        self._thread.daemon = True
        self._thread.start()
        me, group = self.group.name, self.group.group
        positions = ext.declare_advanced_subscriber(
            s,
            wire.POSITION_KEYS,
            self._on_sample,
            recovery=ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
        )
        self._entities += [
            positions.detect_publishers(self._on_publisher, history=True),
            positions.sample_miss_listener(self._on_miss),
            positions,
            s.liveliness().declare_subscriber(wire.ALIVE_KEYS, self._on_alive, history=True),
            s.declare_queryable(messages.status_key(me, group), self._on_query),
            s.declare_queryable(messages.variants_key(me, group), self._on_variants),
        ]
        return self

    def _join_group(self, timeout: float = 1.0) -> None:
        """Learn the group's members, refuse a name already taken, declare our token and
        watch the others' (before any sample is taken: ownership is known from the
        first one)."""
        group, name = self.group.group, self.group.name
        if self.connects:  # the group is reached through a peer or router: know it first
            zenoh_session.wait_connected(self.session, JOIN_WAIT)
        live = self.session.liveliness()
        present = zenoh_session.present_members(self.session, group, timeout)
        if name in present:
            raise ValueError(
                f"a member named {name!r} is already in group {group!r}: give this one "
                "another --name"
            )
        self.member_check = MemberCheck(
            self.session,
            group,
            lambda m: self._member_moved(m, True),
            lambda m: self._member_moved(m, False),
            self.log,
        )
        if present:  # a token counts once its member answers as itself (no ghosts)
            answered = zenoh_session.ask_members(
                self.session,
                group,
                messages.group_status_keys(group),
                lambda m: messages.status_key(m, group),
                "name",
                timeout,
            )
            present = present & {str(st.get("name")) for st in answered}
            self.member_check.admitted_now(present)
        rigs = []
        if present:  # joining a running group: the live rigs we own were someone's
            for reply in live.get(wire.ALIVE_KEYS, timeout=timeout):
                rig = wire.rig_from_key(reply.ok.key_expr) if reply.ok is not None else None
                if rig:
                    rigs.append(rig)
        self.group.joined(present, rigs)
        self._entities = [
            live.declare_token(member_key(group, name)),
            live.declare_subscriber(members_keys(group), self._on_member, history=True),
        ]

    def _warm_up(self) -> None:
        """Run the whole per-rig step (estimators, errors, metrics) on a short synthetic
        stream, in messages of 1 and of 10 samples, so compiled code is loaded (and on a
        fresh checkout compiled and cached) before the first sample arrives; else the
        first messages wait for it (0.1 s with numba's cache, ~0.4 s without). The
        steady state starts at once here: its merge is compiled code too."""
        from plant.sources import ReferenceSource

        cfg = dataclasses.replace(self.config, steady_start=0.0)  # steady metrics too
        for n in (1, 10):
            try:
                pipe = RigPipeline("warm-up", cfg)
                for batches in ReferenceSource(h=1e-3, duration=0.03).batches(n):
                    pipe.accept_many([dataclasses.replace(b, truth=b.analytic) for b in batches])
                pipe.report("analytic")  # the metrics message's and the recording's
            except Exception as exc:  # noqa: BLE001 - a warm-up never stops the service
                self.log(f"warm-up skipped: {exc!r}")
                return

    def stop(self, drain_timeout: float = 5.0) -> None:
        """Stop taking input, process what is queued (shedding what is left after
        ``drain_timeout`` s, counted), publish final metrics and close the recording."""
        if self.member_check is not None:
            self.member_check.close()
        for e in self._entities:
            with contextlib.suppress(Exception):
                e.undeclare()
        self._entities = []
        self.catch_up.close()
        if self._thread is not None:
            self.worker.drain_deadline = time.monotonic() + drain_timeout
            self.intake.close()
            self._thread.join()
            self._thread = None
        self.serving.finish()
        self.publisher.close()
        self.worker.take_snapshot()
        self.recording.close()

    def wait_for(self, messages_in: int, timeout: float) -> bool:
        """Block until ``messages_in`` position messages were handled (accepted or not)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.counts["messages_in"] >= messages_in and self.intake.size()[0] == 0:
                return True
            time.sleep(0.01)
        return False

    # -- status -----------------------------------------------------------------
    def status(self) -> dict:
        """The service's state as the status queryable answers it."""
        out = self.worker.status()
        out["variants_refused"] = self.variants.refused
        check = self.member_check
        if check is not None:  # tokens that never answered as a member: not members
            out["unverified_members"] = {"pending": check.pending, "seen": check.unverified}
        return out

    def status_line(self) -> str:
        return status.status_line(self.status())
