"""The position message a rig publishes: Zenoh keys, schema, encoding and validation.

The rig publishes it and the service imports it, so they cannot drift apart. Decoding
is a typed ``msgspec`` parse (no per-element Python checks); anything it refuses is a
:class:`WireError` whose ``kind`` is the counter the service files it under.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Annotated, Any

import msgspec
import numpy as np
import orjson

ENCODING = "application/json"
POSITION_SCHEMA = "derivscope.position/4"
#: the versions whose ``t`` is on the grid ``(seq + i) h`` (/2 is /3 without ``loop``)
GRIDDED_SCHEMAS = ("derivscope.position/3", "derivscope.position/2")
#: schemas read: /4 carries each sample's own time; /3 and /2 are read as they were
ACCEPTED_SCHEMAS = (POSITION_SCHEMA, *GRIDDED_SCHEMAS)
LEGACY_SCHEMAS = {"derivscope.position/1": "field 'reference' is called 'analytic' in /2"}

PREFIX = "derivscope"
POSITION_KEYS = f"{PREFIX}/rig/*/position"
ALIVE_KEYS = f"{PREFIX}/rig/*/alive"
INFO_SCHEMA = "derivscope.rig_info/1"
INFO_MAX_BYTES = 64 << 10
RIG_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
TIME_TOLERANCE = 1e-6  # relative to h: a /3 message's t must equal (seq + i) h to this
SEQ_LIMIT = 2**63  # seq is a signed 64-bit sample counter
H_RANGE = (1e-6, 1.0)  # s

#: the kinds a decode error is filed under (the service adds its own stream kinds)
DECODE_KINDS = ("not_json", "schema", "fields", "length", "nonfinite", "time", "oversize")


SHOWN_CHARS = 80  # the most of a peer's text (a name, a cell) a message repeats


def clipped(value: object, limit: int = SHOWN_CHARS) -> str:
    """``repr(value)`` for a message, at most ``limit`` characters of it: a peer's
    60 kB name or a 5 MB number is said by its start and its length, not echoed."""
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(str(value))} characters)"


def position_key(rig: str) -> str:
    return f"{PREFIX}/rig/{rig}/position"


def alive_key(rig: str) -> str:
    return f"{PREFIX}/rig/{rig}/alive"


def info_key(rig: str) -> str:
    """Where a rig answers what it is (a queryable: plant, controller, sensor, periods)."""
    return f"{PREFIX}/rig/{rig}/info"


def encode_info(info: dict) -> bytes:
    """A rig's description as the ``derivscope.rig_info/1`` JSON object."""
    return orjson.dumps({"schema": INFO_SCHEMA, **info})


def decode_info(payload: bytes, rig: str, max_bytes: int = INFO_MAX_BYTES) -> dict:
    """Parse a rig's description; :class:`WireError` unless it is a JSON object of at
    most ``max_bytes`` with this schema and this rig's name."""
    if len(payload) > max_bytes:
        raise WireError("oversize", f"rig info of {len(payload)} bytes > cap {max_bytes}", rig)
    try:
        info = orjson.loads(payload)
    except (orjson.JSONDecodeError, RecursionError):
        raise WireError("not_json", "rig info is not JSON", rig) from None
    if not isinstance(info, dict) or info.get("schema") != INFO_SCHEMA:
        raise WireError("schema", f"rig info must be a {INFO_SCHEMA} object", rig)
    if info.get("rig") != rig:
        raise WireError(
            "fields", f"rig info names {clipped(info.get('rig'))}, not {clipped(rig)}", rig
        )
    try:  # what the service keeps it writes again (status, Rerun): it must encode
        orjson.dumps(info)
    except (TypeError, orjson.JSONEncodeError):
        raise WireError("not_json", "rig info nests too deep", rig) from None
    return info


def rig_from_key(key: str) -> str | None:
    """The ``<rig>`` of ``derivscope/rig/<rig>/...``, or None."""
    parts = str(key).split("/")
    return parts[2] if len(parts) >= 4 and parts[0] == PREFIX and parts[1] == "rig" else None


class WireError(ValueError):
    """A message that cannot be accepted; ``kind`` is one of :data:`DECODE_KINDS`."""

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
class LoopSignals:
    """What the rig's position loop did at each sample: the valve command ``u`` (V), the
    controller's sliding variable ``sigma`` (m/s) and tracking error ``e`` (m, measured
    position minus reference); NaN while the loop's differentiator had no estimate.
    ``feedback`` names what the controller ran on (``truth``: the true state, the
    idealised case; else a method and its parameters); ``unstable`` says why the loop
    failed (None while it holds)."""

    u: np.ndarray
    sigma: np.ndarray
    e: np.ndarray
    feedback: str
    unstable: str | None = None


@dataclass(frozen=True)
class PositionBatch:
    """One position message: samples ``seq .. seq + n - 1`` of a rig taken at the times
    ``t`` (s, strictly increasing: the sampling clock's own, ``(seq + i) h`` on a perfect
    one); ``h`` is the nominal sampling period (s).

    ``analytic`` is the reference trajectory with its analytic derivatives (when the
    source knows it); ``truth`` the plant's true state (simulation only); ``loop``
    what the rig's controller did (rigs that publish it).
    """

    rig: str
    seq: int
    h: float
    t: np.ndarray
    y: np.ndarray
    analytic: Signals | None = None
    truth: Signals | None = None
    loop: LoopSignals | None = None

    def __len__(self) -> int:
        return len(self.t)


_OPTS = orjson.OPT_SERIALIZE_NUMPY


def json_default(obj: Any) -> Any:
    """orjson writes C-contiguous float arrays itself; other numpy values go via a copy."""
    if isinstance(obj, np.ndarray):
        return np.ascontiguousarray(obj).tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _signals_json(s: Signals) -> dict:
    return {"y": s.y, "v": s.v, "a": s.a}


def encode_position(b: PositionBatch) -> bytes:
    """JSON bytes of a position batch (floats round-trip exactly)."""
    msg: dict[str, Any] = {
        "schema": POSITION_SCHEMA,
        "rig": b.rig,
        "seq": int(b.seq),
        "h": float(b.h),
        "t": np.ascontiguousarray(b.t, dtype=np.float64),
        "y": np.ascontiguousarray(b.y, dtype=np.float64),
    }
    if b.analytic is not None:
        msg["analytic"] = _signals_json(b.analytic)
    if b.truth is not None:
        msg["truth"] = _signals_json(b.truth)
    if b.loop is not None:
        lp = b.loop
        msg["loop"] = {"u": lp.u, "sigma": lp.sigma, "e": lp.e, "feedback": lp.feedback}
        if lp.unstable is not None:
            msg["loop"]["unstable"] = lp.unstable
    return orjson.dumps(msg, default=json_default, option=_OPTS)


# -- decoding -----------------------------------------------------------------------
_Numbers = Annotated[list[float], msgspec.Meta(min_length=1)]


class _SignalsMsg(msgspec.Struct, forbid_unknown_fields=True):
    y: _Numbers
    v: _Numbers
    a: _Numbers


_Text = Annotated[str, msgspec.Meta(max_length=500)]
_Gappy = Annotated[list[float | None], msgspec.Meta(min_length=1)]  # null: no value yet


class _LoopMsg(msgspec.Struct, forbid_unknown_fields=True):
    u: _Numbers
    sigma: _Gappy
    e: _Gappy
    feedback: _Text
    unstable: _Text | None = None


class _PositionMsg(msgspec.Struct, forbid_unknown_fields=True):
    schema: str
    rig: str
    seq: Annotated[int, msgspec.Meta(ge=0, le=SEQ_LIMIT - 1)]
    h: float
    t: _Numbers
    y: _Numbers
    analytic: _SignalsMsg | None = None
    truth: _SignalsMsg | None = None
    loop: _LoopMsg | None = None


class _Head(msgspec.Struct):
    schema: Any = None


_DECODER = msgspec.json.Decoder(_PositionMsg)
_HEAD = msgspec.json.Decoder(_Head)


def _first_nonfinite(obj: Any, path: str = "") -> str | None:
    """Path of the first non-finite number in a parsed JSON value (NaN, Infinity)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return f"{path} is {obj!r}"
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, list):
        items = enumerate(obj)
    else:
        return None
    for k, v in items:
        sub = f"{path}.{k}" if isinstance(k, str) else f"{path}[{k}]"
        found = _first_nonfinite(v, sub.lstrip("."))
        if found:
            return found
    return None


def _malformed(payload: bytes, exc: Exception, rig: str | None) -> WireError:
    """Not JSON for msgspec: JSON with NaN/Infinity (which Python writes) is nonfinite."""
    try:
        found = _first_nonfinite(json.loads(payload))
    except (ValueError, RecursionError, UnicodeDecodeError):
        found = None
    if found:
        return WireError("nonfinite", found, rig)
    return WireError("not_json", f"payload is not JSON ({exc})", rig)


def _describe(msg: Any, rig: str | None) -> WireError | None:
    """The first problem of a parsed message, named as a user would look for it."""
    if not isinstance(msg, dict):
        return WireError("not_json", "payload is not a JSON object", rig)
    schema = msg.get("schema")
    if isinstance(schema, str) and schema in LEGACY_SCHEMAS:
        why = LEGACY_SCHEMAS[schema]
        return WireError("schema", f"schema is {schema!r}, want {POSITION_SCHEMA} ({why})", rig)
    if schema not in ACCEPTED_SCHEMAS:
        return WireError("schema", f"schema is {schema!r}, want {POSITION_SCHEMA}", rig)
    missing = sorted(_REQUIRED - set(msg))
    extra = sorted(set(msg) - _REQUIRED - _OPTIONAL)
    if missing or extra:
        return WireError("fields", f"missing fields {missing}, unexpected fields {extra}", rig)
    seq, h = msg["seq"], msg["h"]
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq < SEQ_LIMIT:
        return WireError("fields", f"seq must be an integer in [0, 2**63), got {seq!r}", rig)
    if not isinstance(h, int | float) or isinstance(h, bool):
        return WireError("fields", f"h must be a number of seconds, got {h!r}", rig)
    for name in ("t", "y"):
        if not isinstance(msg[name], list) or not msg[name]:
            return WireError("fields", f"{name} must be a non-empty list of numbers", rig)
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in msg[name]):
            return WireError("fields", f"{name} must hold numbers only", rig)
    for name in ("analytic", "truth"):
        sig = msg.get(name)
        if sig is not None and (not isinstance(sig, dict) or set(sig) != {"y", "v", "a"}):
            return WireError("fields", f"{name} must be an object with exactly y, v, a", rig)
    return None


_REQUIRED = {"schema", "rig", "seq", "h", "t", "y"}
_OPTIONAL = {"analytic", "truth", "loop"}


def _invalid(payload: bytes, exc: msgspec.ValidationError, rig: str | None) -> WireError:
    """Name a typed-parse refusal (the slow path: refused messages only)."""
    try:
        parsed = msgspec.json.decode(payload)
    except RecursionError:
        return WireError("not_json", "payload nests too deep", rig)
    except msgspec.ValidationError:  # a number out of range: msgspec's message says where
        return WireError("fields", str(exc), rig)
    except msgspec.DecodeError as err:  # (ValidationError is a DecodeError: test it first)
        return WireError("not_json", f"payload is not JSON ({err})", rig)
    return _describe(parsed, rig) or WireError("fields", str(exc), rig)


def decode_position(
    payload: bytes, key_rig: str | None = None, max_bytes: int = 1 << 20
) -> PositionBatch:
    """Parse and validate one position message; raises :class:`WireError`.

    Checks, in order: size, JSON, schema, field names and types (numbers only, no
    overflow, ``0 <= seq < 2**63``), rig id (and that it matches the key's), ``h`` in
    [1 us, 1 s], equal lengths, and the times: strictly increasing and finite (/4), or
    ``t_i = (seq + i) h`` within ``1e-6 h`` (/3 and /2, read as they were).
    """
    rig = key_rig
    if len(payload) > max_bytes:
        raise WireError("oversize", f"payload of {len(payload)} bytes > cap {max_bytes}", rig)
    try:
        msg = _DECODER.decode(payload)
    except msgspec.ValidationError as exc:
        raise _invalid(payload, exc, rig) from None
    except msgspec.DecodeError as exc:
        raise _malformed(payload, exc, rig) from None
    except RecursionError:
        raise WireError("not_json", "payload nests too deep", rig) from None
    if msg.schema not in ACCEPTED_SCHEMAS:
        raise _invalid(payload, msgspec.ValidationError("schema"), rig)
    r = msg.rig
    if not RIG_ID.match(r):
        raise WireError("fields", f"rig must match {RIG_ID.pattern}, got {clipped(r)}", rig)
    if key_rig is not None and r != key_rig:
        raise WireError(
            "fields", f"payload rig {clipped(r)} differs from the key's {clipped(key_rig)}", rig
        )
    rig = r
    h = msg.h
    if not H_RANGE[0] <= h <= H_RANGE[1]:
        raise WireError("fields", f"h must be in [1e-6, 1] s, got {h!r}", rig)
    n = len(msg.t)
    if len(msg.y) != n:
        raise WireError("length", f"t has {n} values, y has {len(msg.y)}", rig)
    t = np.array(msg.t)
    if msg.schema == POSITION_SCHEMA:
        _check_own_times(msg.t, t, rig)
    elif (i := _first_off_time(msg.t, t, msg.seq, h)) is not None:
        expected = float(msg.seq + i) * h
        raise WireError(
            "time",
            f"t[{i}] = {t[i]!r} s but sample {msg.seq + i} at h = {h} s is {expected!r}",
            rig,
        )
    rows = [msg.y]  # the numbers as one (rows, n) array: one conversion, not one a row
    for name, s in (("analytic", msg.analytic), ("truth", msg.truth)):
        if s is not None:
            _check_lengths(name, s, n, rig)
            rows += (s.y, s.v, s.a)
    block = np.array(rows)
    analytic = truth = None
    if msg.analytic is not None:
        analytic = Signals(block[1], block[2], block[3])
    if msg.truth is not None:
        first = 4 if analytic is not None else 1
        truth = Signals(block[first], block[first + 1], block[first + 2])
    loop = None if msg.loop is None else _loop(msg.loop, n, rig)
    return PositionBatch(rig, msg.seq, float(h), t, block[0], analytic, truth, loop)


def _loop(lp: _LoopMsg, n: int, rig: str) -> LoopSignals:
    for k in ("u", "sigma", "e"):
        m = len(getattr(lp, k))
        if m != n:
            raise WireError("length", f"loop.{k} has {m} values, t has {n}", rig)
    return LoopSignals(
        np.array(lp.u),
        np.array(lp.sigma, dtype=float),  # null -> NaN
        np.array(lp.e, dtype=float),
        lp.feedback,
        lp.unstable,
    )


_time_check = None  # plant.time_check, once imported


def _check_own_times(ts: list, t: np.ndarray, rig: str) -> None:
    """A /4 message's times: finite and strictly increasing (the clock may be any): one
    compiled pass (a message's check costs less than building its arrays)."""
    global _time_check
    if _time_check is None:  # (numba: compiled at first use, not at import)
        from . import time_check

        _time_check = time_check
    i, kind = _time_check.first_bad_time(t)
    if kind == _time_check.NONFINITE:
        raise WireError("nonfinite", f"t[{i}] is {ts[i]!r}", rig)
    if kind == _time_check.OUT_OF_ORDER:
        raise _time_order(ts, i, rig)


def _time_order(ts: list, i: int, rig: str) -> WireError:
    what = "repeats" if ts[i] == ts[i - 1] else "goes back from"
    return WireError("time", f"t[{i}] = {ts[i]!r} s {what} t[{i - 1}] = {ts[i - 1]!r} s", rig)


SHORT = 8  # samples up to which the time check runs on Python floats (no array set-up)


def _first_off_time(ts: list, t: np.ndarray, seq: int, h: float) -> int | None:
    """Index of the first ``t_i`` off ``(seq + i) h`` by more than ``TIME_TOLERANCE h``
    (plus 1e-12 relative), or None. The same IEEE operations either way: a message of
    a few samples is checked without building arrays."""
    if len(ts) <= SHORT:
        tol = TIME_TOLERANCE * h
        for i, ti in enumerate(ts):
            expected = float(seq + i) * h
            if abs(ti - expected) > tol + 1e-12 * abs(expected):
                return i
        return None
    expected = (seq + np.arange(len(ts))) * h
    bad = np.abs(t - expected) > TIME_TOLERANCE * h + 1e-12 * np.abs(expected)
    return int(np.flatnonzero(bad)[0]) if bad.any() else None


def _check_lengths(name: str, s: _SignalsMsg, n: int, rig: str) -> None:
    for k in ("y", "v", "a"):
        m = len(getattr(s, k))
        if m != n:
            raise WireError("length", f"{name}.{k} has {m} values, t has {n}", rig)
