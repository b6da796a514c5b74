"""The wire format: Zenoh keys, JSON schemas, encoding and validation of messages.

Publisher and service both use this module, so they cannot drift apart. Every
decode error is a :class:`WireError` whose ``kind`` is the counter it is filed under.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

ENCODING = "application/json"
POSITION_SCHEMA = "derivscope.position/1"
ESTIMATE_SCHEMA = "derivscope.estimate/1"
METRICS_SCHEMA = "derivscope.metrics/1"
STATUS_SCHEMA = "derivscope.status/1"

PREFIX = "derivscope"
POSITION_KEYS = f"{PREFIX}/rig/*/position"
ALIVE_KEYS = f"{PREFIX}/rig/*/alive"
RIG_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
TIME_TOLERANCE = 1e-6  # relative to h: t must equal (seq + i) h to this tolerance

# counters of rejected input, in the order the status lists them
REJECT_KINDS = (
    "not_json",
    "schema",
    "fields",
    "length",
    "nonfinite",
    "time",
    "oversize",
    "gap",
    "duplicate",
    "h_change",
    "too_many_rigs",
    "bad_params",
    "callback_error",
)


def position_key(rig: str) -> str:
    return f"{PREFIX}/rig/{rig}/position"


def estimate_key(rig: str, method: str) -> str:
    return f"{PREFIX}/rig/{rig}/estimate/{method}"


def metrics_key(rig: str) -> str:
    return f"{PREFIX}/rig/{rig}/metrics"


def alive_key(rig: str) -> str:
    return f"{PREFIX}/rig/{rig}/alive"


def status_key(name: str) -> str:
    return f"{PREFIX}/service/{name}/status"


def rig_from_key(key: str) -> str | None:
    """The ``<rig>`` of ``derivscope/rig/<rig>/...``, or None."""
    parts = str(key).split("/")
    return parts[2] if len(parts) >= 4 and parts[0] == PREFIX and parts[1] == "rig" else None


class WireError(ValueError):
    """A message that cannot be accepted; ``kind`` is one of :data:`REJECT_KINDS`."""

    def __init__(self, kind: str, message: str, rig: str | None = None) -> None:
        super().__init__(message)
        self.kind = kind
        self.rig = rig


@dataclass(frozen=True)
class Signals:
    """Position (m), velocity (m/s) and acceleration (m/s^2) per sample."""

    y: np.ndarray
    v: np.ndarray
    a: np.ndarray


@dataclass(frozen=True)
class PositionBatch:
    """One ``derivscope.position/1`` message: samples ``seq .. seq + n - 1`` of a rig."""

    rig: str
    seq: int
    h: float
    t: np.ndarray
    y: np.ndarray
    reference: Signals | None = None
    truth: Signals | None = None

    def __len__(self) -> int:
        return len(self.t)


def _signals_json(s: Signals | None) -> dict | None:
    return None if s is None else {"y": s.y.tolist(), "v": s.v.tolist(), "a": s.a.tolist()}


def encode_position(b: PositionBatch) -> bytes:
    """JSON bytes of a position batch (floats round-trip exactly)."""
    msg: dict[str, Any] = {
        "schema": POSITION_SCHEMA,
        "rig": b.rig,
        "seq": int(b.seq),
        "h": float(b.h),
        "t": b.t.tolist(),
        "y": b.y.tolist(),
    }
    if b.reference is not None:
        msg["reference"] = _signals_json(b.reference)
    if b.truth is not None:
        msg["truth"] = _signals_json(b.truth)
    return json.dumps(msg, separators=(",", ":")).encode()


def _numbers(name: str, value: Any, rig: str) -> np.ndarray:
    if not isinstance(value, list) or not value:
        raise WireError("fields", f"{name} must be a non-empty list of numbers", rig)
    if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in value):
        raise WireError("fields", f"{name} must hold numbers only", rig)
    arr = np.asarray(value, dtype=np.float64)
    if not np.isfinite(arr).all():
        i = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise WireError("nonfinite", f"{name}[{i}] is {value[i]!r}", rig)
    return arr


def _signals(name: str, value: Any, n: int, rig: str) -> Signals:
    if not isinstance(value, dict) or set(value) != {"y", "v", "a"}:
        raise WireError("fields", f"{name} must be an object with exactly y, v, a", rig)
    arrs = [_numbers(f"{name}.{k}", value[k], rig) for k in ("y", "v", "a")]
    for k, arr in zip(("y", "v", "a"), arrs, strict=True):
        if len(arr) != n:
            raise WireError("length", f"{name}.{k} has {len(arr)} values, t has {n}", rig)
    return Signals(*arrs)


_REQUIRED = {"schema", "rig", "seq", "h", "t", "y"}
_OPTIONAL = {"reference", "truth"}


def decode_position(
    payload: bytes, key_rig: str | None = None, max_bytes: int = 1 << 20
) -> PositionBatch:
    """Parse and validate one position message; raises :class:`WireError`."""
    rig = key_rig
    if len(payload) > max_bytes:
        raise WireError("oversize", f"payload of {len(payload)} bytes > cap {max_bytes}", rig)
    try:
        msg = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise WireError("not_json", f"payload is not JSON ({exc})", rig) from None
    if not isinstance(msg, dict):
        raise WireError("not_json", "payload is not a JSON object", rig)
    if msg.get("schema") != POSITION_SCHEMA:
        raise WireError("schema", f"schema is {msg.get('schema')!r}, want {POSITION_SCHEMA}", rig)
    missing = sorted(_REQUIRED - set(msg))
    extra = sorted(set(msg) - _REQUIRED - _OPTIONAL)
    if missing or extra:
        raise WireError("fields", f"missing fields {missing}, unexpected fields {extra}", rig)
    r = msg["rig"]
    if not isinstance(r, str) or not RIG_ID.match(r):
        raise WireError("fields", f"rig must match {RIG_ID.pattern}, got {r!r}", rig)
    if key_rig is not None and r != key_rig:
        raise WireError("fields", f"payload rig {r!r} differs from the key's {key_rig!r}", rig)
    rig = r
    seq, h = msg["seq"], msg["h"]
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        raise WireError("fields", f"seq must be an integer >= 0, got {seq!r}", rig)
    if not isinstance(h, int | float) or isinstance(h, bool) or not math.isfinite(h) or h <= 0:
        raise WireError("fields", f"h must be a finite number of seconds > 0, got {h!r}", rig)
    if not 1e-6 <= h <= 1.0:
        raise WireError("fields", f"h = {h!r} s is outside [1e-6, 1] s", rig)
    t = _numbers("t", msg["t"], rig)
    y = _numbers("y", msg["y"], rig)
    if len(t) != len(y):
        raise WireError("length", f"t has {len(t)} values, y has {len(y)}", rig)
    expected = (seq + np.arange(len(t))) * h
    bad = np.abs(t - expected) > TIME_TOLERANCE * h + 1e-12 * np.abs(expected)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise WireError(
            "time", f"t[{i}] = {t[i]!r} s but sample {seq + i} at h = {h} s is {expected[i]!r}", rig
        )
    ref = _signals("reference", msg["reference"], len(t), rig) if "reference" in msg else None
    tru = _signals("truth", msg["truth"], len(t), rig) if "truth" in msg else None
    return PositionBatch(rig, seq, float(h), t, y, ref, tru)


def encode_json(obj: dict) -> bytes:
    """Compact JSON bytes (NaN written as null, so any JSON parser reads them)."""
    return json.dumps(_nan_to_none(obj), separators=(",", ":"), allow_nan=False).encode()


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _float_list(a: np.ndarray) -> list:
    return [None if not math.isfinite(x) else x for x in a.tolist()]


def encode_estimate(
    rig: str, method: str, seq: int, t: np.ndarray, p: np.ndarray, v: np.ndarray, a: np.ndarray
) -> bytes:
    """A ``derivscope.estimate/1`` message; samples a method cannot estimate yet are null."""
    return json.dumps(
        {
            "schema": ESTIMATE_SCHEMA,
            "rig": rig,
            "method": method,
            "seq": int(seq),
            "t": t.tolist(),
            "position": _float_list(p),
            "velocity": _float_list(v),
            "acceleration": _float_list(a),
        },
        separators=(",", ":"),
    ).encode()
