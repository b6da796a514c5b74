"""What the service publishes: keys and schemas of estimates, metrics and status, and
the rejection kinds its counters use. Encoding is ``orjson`` (numpy arrays written
directly; NaN, a sample a method cannot estimate yet, becomes ``null``)."""

from __future__ import annotations

import numpy as np
import orjson

from plant.wire import DECODE_KINDS, PREFIX, json_default

from .kinds import RejectKind
from .ownership import DEFAULT_GROUP, member_key

ESTIMATES_SCHEMA = "derivscope.estimates/1"
METRICS_SCHEMA = "derivscope.metrics/2"
STATUS_SCHEMA = "derivscope.status/3"
RIG_SUMMARY_SCHEMA = "derivscope.rig_summary/1"  # the one line `rig --json` prints at exit

#: counters of rejected input, in the order the status lists them (the decoder's kinds
#: first: ``RejectKind(kind)`` fails at import if the decoder names one the enum lacks)
REJECT_KINDS: tuple[RejectKind, ...] = (
    *(RejectKind(kind) for kind in DECODE_KINDS),
    RejectKind.GAP,
    RejectKind.DUPLICATE,
    RejectKind.SEQ_JUMP,
    RejectKind.H_CHANGE,
    RejectKind.H_FLIP,
    RejectKind.BUDGET,
    RejectKind.TOO_MANY_RIGS,
    RejectKind.BAD_PARAMS,
    RejectKind.OVERLOAD,
    RejectKind.CALLBACK_ERROR,
)

_OPTS = orjson.OPT_SERIALIZE_NUMPY


def estimates_key(rig: str) -> str:
    """Every method's estimates of one rig, one message per processed segment."""
    return f"{PREFIX}/rig/{rig}/estimates"


def metrics_key(rig: str) -> str:
    return f"{PREFIX}/rig/{rig}/metrics"


def status_key(name: str, group: str = DEFAULT_GROUP) -> str:
    """The status queryable of member ``name`` of ``group``."""
    return f"{member_key(group, name)}/status"


def variants_key(name: str, group: str = DEFAULT_GROUP) -> str:
    """The queryable that adds, removes and lists method variants of member ``name``."""
    return f"{member_key(group, name)}/variants"


def group_variants_keys(group: str) -> str:
    """Every member's variants queryable in ``group`` (one query reaches them all)."""
    return f"{PREFIX}/service/{group}/member/*/variants"


def group_status_keys(group: str) -> str:
    """Every member's status queryable in ``group`` (one query; not their variants)."""
    return f"{PREFIX}/service/{group}/member/*/status"


def encode_json(obj: dict) -> bytes:
    """Compact JSON bytes; NaN and infinities are written as null (any parser reads them)."""
    return orjson.dumps(obj, default=json_default, option=_OPTS)


def encode_estimates(
    rig: str,
    seq: int,
    t: np.ndarray,
    estimates: dict,
    service: str = "",
    delays: dict[str, float] | None = None,
) -> bytes:
    """A ``derivscope.estimates/1`` message for samples ``seq ..`` at times ``t`` (s):
    for each method that runs, its position (m), velocity (m/s) and acceleration
    (m/s^2); samples a method cannot estimate yet are null. ``estimates`` maps a method's
    name to anything with those three arrays; ``service`` names the group member that
    computed it. A delayed method (a smoother) also has ``delay`` (s, from ``delays``):
    its values at ``t`` are of the time ``t - delay``. One message for all methods: one
    encode and one put per segment (or per part of a long one)."""
    delays = delays or {}
    out = {}
    for name, e in estimates.items():
        out[name] = {"position": e.position, "velocity": e.velocity, "acceleration": e.acceleration}
        if delays.get(name):
            out[name]["delay"] = delays[name]
    return orjson.dumps(
        {
            "schema": ESTIMATES_SCHEMA,
            "rig": rig,
            "service": service,
            "seq": int(seq),
            "t": t,
            "methods": out,
        },
        default=json_default,
        option=_OPTS,
    )
