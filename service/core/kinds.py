"""The service's states and kinds, as ``StrEnum``: each member is its wire string, so the
status, the logs and the counters carry the text the wire format documents."""

from __future__ import annotations

from enum import StrEnum


class RigState(StrEnum):
    """What the service knows of a rig's liveliness."""

    ONLINE = "online"  # its data comes (or its token is there and it has not gone quiet)
    STALE = "stale"  # silent for ``stale_after`` s (its token may outlive a hung process)
    OFFLINE = "offline"  # its token went, or it was silent for ``offline_after`` s
    REJECTED = "rejected"  # (status only) a name never served, whose messages were refused


class RejectKind(StrEnum):
    """Why a message was refused or what a warning is about: the counters' names."""

    # the decoder's (``plant.wire.DECODE_KINDS``: a ``WireError``'s ``kind``)
    NOT_JSON = "not_json"
    SCHEMA = "schema"
    FIELDS = "fields"
    LENGTH = "length"
    NONFINITE = "nonfinite"
    TIME = "time"  # (also the stream rules': a batch whose time is not after the last one)
    OVERSIZE = "oversize"
    # the stream rules'
    GAP = "gap"  # samples lost: counted, accepted (the estimators step over their time)
    DUPLICATE = "duplicate"  # seq already seen: dropped
    SEQ_JUMP = "seq_jump"  # seq further ahead than the time since the last message allows
    H_CHANGE = "h_change"  # a new sampling period: the estimators restart (accepted)
    H_FLIP = "h_flip"  # h changing again and again: refused until it settles (no rebuilds)
    BUDGET = "budget"  # a rig or method whose windows at its h exceed the per-rig budget
    NEW_RUN = "new_run"  # another run of the rig: a warning, never counted as a rejection
    # the service's
    TOO_MANY_RIGS = "too_many_rigs"
    BAD_PARAMS = "bad_params"  # a method that cannot run at the rig's h
    OVERLOAD = "overload"  # shed by the bounded intake
    CALLBACK_ERROR = "callback_error"  # an error inside the service, counted and served on


class ItemKind(StrEnum):
    """What an item handed from a Zenoh callback to the worker carries."""

    SAMPLE = "sample"  # a position message
    ALIVE = "alive"  # a rig's liveliness token came or went
    MEMBERS = "members"  # the service group's member set changed
    INFO = "info"  # a rig's answer to what it is (derivscope/rig/<rig>/info)
    VARIANT = "variant"  # a request to add or remove a method variant (a query to answer)


StreamWarning = tuple[RejectKind, str]  # a warning's kind and text, as said and counted
