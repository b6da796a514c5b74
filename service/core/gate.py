"""The stream rules of one rig: what a batch is, given the stream so far.

Continuity is judged by ``seq`` (a jump is lost samples, counted) and by time order (a
batch's first sample must come after the stream's last), never by a grid: the samples
carry their own times, and the estimators step on them.

:func:`classify` answers only: the batch continues the stream, starts one, brings a
new sampling period, follows a gap, begins a new run of the rig, or is dropped; with
the warnings to say and, for a drop, the rejection. It changes nothing. Whoever holds
the rig's state applies the answer: advances the :class:`Stream`, restarts what the
decision asks for, counts it.

With arrival times (wall s, live only) two more rules hold, so a single bad message
cannot subvert a stream: a seq further ahead than the time since the last message
allows is refused (``seq_jump``), and a refused stream that keeps arriving, contiguous,
while the current one has stopped replaces it (a new run: see :class:`Rival`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import StrEnum

from plant.wire import PositionBatch

from .kinds import RejectKind, RigState, StreamWarning

SEQ_JUMP_SPEED = 100.0  # a stream may run ahead of the wall clock by this factor ...
SEQ_JUMP_SLACK = 1.0  # ... plus this many s of sample time; further is a "seq_jump"
RIVAL_WINDOW = 1.0  # wall s a rival stream must keep arriving, contiguous, to take over ...
MAIN_SILENT = 0.5  # ... while the current stream has been silent this long (wall s)
H_CHANGES = 3  # a stream may change its h this many times ...
H_CHANGE_WINDOW = 10.0  # ... within this many wall s; a further change is refused (h_flip)


class StreamAction(StrEnum):
    """What a batch is to its rig's stream (and what its holder does before it)."""

    NEXT = "next"  # contiguous with the stream: estimated with it
    START = "start"  # the first batch of a stream: the estimators start at its h
    H_CHANGE = "h_change"  # a new sampling period: estimators and metrics start afresh
    GAP = "gap"  # samples were lost (counted): the estimators step over the time they took
    NEW_RUN = "new_run"  # another run of the rig: the old one is forgotten, then a start
    DROP = "drop"  # refused (the decision's rejection says why)


@dataclass(frozen=True, slots=True)
class Rejection:
    kind: RejectKind
    message: str
    index: int = 0  # which of the batches given to one call


@dataclass(frozen=True, slots=True)
class Rival:
    """A stream the rules refused (it went back, or jumped implausibly far) that keeps
    arriving contiguously: if the current one has stopped, it is the rig's new run."""

    next_seq: int
    h: float
    since: float  # wall s of its first message


@dataclass(frozen=True, slots=True)
class Decision:
    """The answer of :func:`classify` for one batch."""

    action: StreamAction
    warnings: tuple[StreamWarning, ...] = ()
    rejection: Rejection | None = None
    rival: Rival | None = None  # DROP and NEW_RUN: the refused stream followed from now on
    state: RigState | None = None  # the rig's state after it (None: as it was)
    lost: int = 0  # GAP: the samples the seq jumped over

    @property
    def counted(self) -> RejectKind | None:
        """What the rig's own counters count for it (an accepted gap or h change, or
        the rejection)."""
        if self.rejection is not None:
            return self.rejection.kind
        if self.action is StreamAction.GAP:
            return RejectKind.GAP
        if self.action is StreamAction.H_CHANGE:
            return RejectKind.H_CHANGE
        return None


NEXT = Decision(StreamAction.NEXT)
START = Decision(StreamAction.START)


@dataclass(slots=True)
class Stream:
    """What the rules remember of one rig's stream."""

    h: float | None = None  # s, its sampling period (None: no stream yet)
    next_seq: int | None = None  # the seq that would continue it
    first_seq: int | None = None  # of this run: a joiner mid-stream shows
    last_arrival: float | None = None  # wall s of the last accepted message
    last_t: float | None = None  # s, the time of the last accepted sample
    rival: Rival | None = None
    shed_until: float = float("-inf")  # wall s: the service shed messages of it, gaps expected
    h_changes: list[float] = dataclasses.field(default_factory=list)  # wall s of recent ones

    def advance(self, b: PositionBatch, arrival: float | None) -> None:
        """``b`` was accepted: the stream goes on after it."""
        self.h = b.h
        if self.first_seq is None:
            self.first_seq = b.seq
        self.next_seq = b.seq + len(b)
        self.last_t = float(b.t[-1])
        if arrival is not None:
            self.last_arrival = arrival

    def forget(self) -> None:
        """A new run: nothing of the old stream is expected any more."""
        self.h = self.next_seq = self.first_seq = self.last_t = None


def classify(
    stream: Stream, state: RigState, b: PositionBatch, arrival: float | None = None
) -> Decision:
    """What ``b`` is to ``stream`` (the rig being in ``state``), arriving at ``arrival``
    (wall s; None offline: the seq-jump and rival rules then do not apply)."""
    if state != RigState.ONLINE and stream.next_seq is not None and b.seq < stream.next_seq:
        # it was offline (token gone) or stale (silent) and its seq went back: a new run
        # of the rig (whose data may have overtaken its new liveliness token), not a
        # duplicate
        why = f"a new run (seq {b.seq}): the stream starts afresh"
        return Decision(
            StreamAction.NEW_RUN,
            ((RejectKind.NEW_RUN, why),),
            rival=stream.rival,
            state=RigState.ONLINE,
        )
    if stream.h is None:
        return START
    if b.h != stream.h:
        recent = [
            a for a in stream.h_changes if arrival is not None and arrival - a < H_CHANGE_WINDOW
        ]
        if len(recent) >= H_CHANGES:
            why = (
                f"h changed {len(recent)} times in {H_CHANGE_WINDOW:g} s (now {b.h:g} s at seq "
                f"{b.seq}, the stream's {stream.h:g} s): refused until it settles"
            )
            return Decision(StreamAction.DROP, rejection=Rejection(RejectKind.H_FLIP, why))
        why = f"h changed from {stream.h:g} s to {b.h:g} s at seq {b.seq}: reset"
        return Decision(StreamAction.H_CHANGE, ((RejectKind.H_CHANGE, why),))
    expected = stream.next_seq
    if b.seq < expected:
        why = f"seq {b.seq} already seen (expected {expected}): dropped"
        return _refused(stream, b, arrival, Rejection(RejectKind.DUPLICATE, why))
    if b.seq > expected and _implausible(stream, b, arrival):
        why = (
            f"seq {b.seq} is {(b.seq - expected) * b.h:.3g} s of samples ahead of "
            f"{expected}, more than the time since the last message allows: dropped"
        )
        return _refused(stream, b, arrival, Rejection(RejectKind.SEQ_JUMP, why))
    if stream.last_t is not None and not b.t[0] > stream.last_t:
        why = (
            f"seq {b.seq} is at t = {float(b.t[0])!r} s, not after the stream's last sample "
            f"at {stream.last_t!r} s (time must increase): dropped"
        )
        return Decision(StreamAction.DROP, rejection=Rejection(RejectKind.TIME, why))
    if b.seq > expected:
        lost = b.seq - expected
        why = (
            f"expected seq {expected}, got {b.seq} ({lost} samples lost over "
            f"{float(b.t[0]) - stream.last_t:.4g} s): the estimators step over it"
        )
        return Decision(StreamAction.GAP, ((RejectKind.GAP, why),), lost=lost)
    return NEXT


def _implausible(stream: Stream, b: PositionBatch, arrival: float | None) -> bool:
    """A jump further ahead than :data:`SEQ_JUMP_SLACK` s plus :data:`SEQ_JUMP_SPEED`
    times the wall time since the last message (a gap the service shed is plausible)."""
    if arrival is None or stream.last_arrival is None or arrival <= stream.shed_until:
        return False
    ahead = (b.seq - stream.next_seq) * b.h  # s of sample time
    return ahead > SEQ_JUMP_SLACK + SEQ_JUMP_SPEED * max(0.0, arrival - stream.last_arrival)


def _refused(
    stream: Stream, b: PositionBatch, arrival: float | None, rejection: Rejection
) -> Decision:
    """Drop ``b`` and follow the stream it belongs to; or, when that stream has kept
    arriving for :data:`RIVAL_WINDOW` s while the current one was silent
    :data:`MAIN_SILENT` s, take it as the rig's new run."""
    if arrival is None:
        return Decision(StreamAction.DROP, rejection=rejection, rival=stream.rival)
    r = stream.rival
    following = Rival(b.seq + len(b), b.h, arrival)
    if r is None or r.h != b.h or r.next_seq != b.seq:
        return Decision(StreamAction.DROP, rejection=rejection, rival=following)
    last = stream.last_arrival if stream.last_arrival is not None else arrival
    if arrival - r.since >= RIVAL_WINDOW and arrival - last >= MAIN_SILENT:
        why = (
            f"the stream that kept arriving (seq {b.seq}) replaces the one that stopped at "
            f"seq {stream.next_seq}: a new run"
        )
        return Decision(StreamAction.NEW_RUN, ((RejectKind.NEW_RUN, why),), rival=None)
    rival = Rival(following.next_seq, r.h, r.since)
    return Decision(StreamAction.DROP, rejection=rejection, rival=rival)
