"""The Foxglove recording: a live WebSocket server the Foxglove app connects to, an MCAP
file, or both, fed the same hand-over as the Rerun recording.

:class:`FoxgloveSinks` holds the SDK's context and its sinks; :class:`FoxgloveRecorder`
turns segments, rolling figures and log lines into JSON messages on the channels of
:mod:`viewer.foxglove_topics` (created on a rig's first message, each with its schema),
one message per sample, stamped with the sample time. A channel no sink takes (a live
server with nobody subscribed, and no file) costs nothing: its messages are not encoded.
It runs where it is called: :mod:`.process` runs it in the recording process, beside the
Rerun recorder or alone, and gives it ``pace``, called between slices of :data:`SLICE`
samples (the recording process yields the CPU there: see :mod:`.yielding`).
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from itertools import repeat
from pathlib import Path

import numpy as np
import orjson

from estimators import QUANTITIES
from viewer import foxglove_topics as fx

from .handover import (
    REFERENCES,
    SIGNAL_PARTS,
    Segment,
    error_column,
    estimate_column,
    loop_column,
    recorded_rows,
    reference_column,
)
from .interface import LogLevel, RecordingContext, RecordingStats

#: a reference's fields in a position message, and its columns' parts
SIGNAL_KEYS = dict(zip(("position", "velocity", "acceleration"), SIGNAL_PARTS, strict=True))
SLICE = 10  # samples spelled and logged between two ``pace`` calls (about 0.06 ms of CPU)


def ns(t: float) -> int:
    """Sample time ``t`` (s) as a message's log time (ns, not before 0)."""
    return max(0, round(t * 1e9))


class FoxgloveSinks:
    """The SDK's context with a WebSocket server on ``host:port`` and/or an MCAP file at
    ``mcap`` (overwritten); :meth:`close` finishes the file and stops the server."""

    def __init__(
        self,
        server: tuple[str, int] | None = None,
        mcap: str | Path | None = None,
        say: Callable[[str], None] = lambda m: None,
    ) -> None:
        import foxglove
        from foxglove.mcap import MCAPWriteOptions

        self._fg = foxglove
        self.context = foxglove.Context()
        self.server = self.writer = None
        self.path = Path(mcap) if mcap else None
        try:
            if self.path is not None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                # one thread, its process's; zstd level 1: about half the time of the default
                # level on these messages, and files about as small
                opts = MCAPWriteOptions(compression_threads=0, compression_level=1)
                self.writer = foxglove.open_mcap(
                    self.path, allow_overwrite=True, context=self.context, writer_options=opts
                )
                say(f"writing MCAP to {self.path}")
            if server is not None:
                host, port = server
                self.server = foxglove.start_server(
                    name="derivscope", host=host, port=port, context=self.context
                )
                say(f"Foxglove WebSocket server on ws://{host}:{self.server.port}")
        except BaseException:
            self.close()
            raise

    def channel(self, topic: str, stream: str):
        """A JSON channel on ``topic`` with the schema of ``stream`` (registered once)."""
        name, _ = fx.SCHEMAS[stream]
        schema = self._fg.Schema(name=name, encoding="jsonschema", data=fx.schema_bytes(stream))
        return self._fg.Channel(topic, schema=schema, message_encoding="json", context=self.context)

    def __enter__(self) -> FoxgloveSinks:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.server is not None:
            self.server.stop()
            self.server = None


class _Rig:
    """A rig's channels, by stream, each opened on first use."""

    def __init__(self, sinks: FoxgloveSinks, rig: str) -> None:
        self._sinks = sinks
        self._rig = rig
        self._channels: dict[str, object] = {}

    def channel(self, stream: str):
        ch = self._channels.get(stream)
        if ch is None:
            topic = fx.rig_topic(self._rig, stream)
            ch = self._channels[stream] = self._sinks.channel(topic, stream)
        return ch


class FoxgloveRecorder(RecordingContext):
    """Segments, figures and log lines to Foxglove channels (see the module's docstring).
    ``record_rate`` decimates the per-sample channels as it does the Rerun recording's;
    ``announce``: a rig's first sample is said in its log, as in the Rerun recording;
    ``pace`` is called after each slice of :data:`SLICE` samples but the last."""

    def __init__(
        self,
        sinks: FoxgloveSinks,
        method_names: list[str],
        record_rate: float | None = None,
        say: Callable[[str], None] = lambda m: None,
        announce: bool = True,
        pace: Callable[[], None] = lambda: None,
    ) -> None:
        self.sinks = sinks
        self.pace = pace
        self.announce = announce
        self.methods = list(method_names)
        self.record_rate = record_rate
        self.say = say
        self._rigs: dict[str, _Rig] = {}
        self._service_log = None
        self._announced: set[str] = set()  # rigs whose first sample was said
        self._last_t = 0.0  # s: the latest sample time seen (a line without a time gets it)

    @property
    def rigs(self) -> list[str]:
        return list(self._rigs)

    def stats(self) -> RecordingStats:
        return RecordingStats(rigs=len(self._rigs))

    def _rig(self, rig: str) -> _Rig:
        r = self._rigs.get(rig)
        if r is None:
            r = self._rigs[rig] = _Rig(self.sinks, rig)
        return r

    def set_methods(self, names: list[str]) -> None:
        self.methods = self.methods + [n for n in names if n not in self.methods]

    # -- per sample --------------------------------------------------------------
    def _rows(self, seg: Segment) -> np.ndarray:
        """The rows of ``seg`` recorded: all, or one sample in ``1 / (h record_rate)``."""
        cols = seg.columns
        return cols[recorded_rows(cols["t"], seg.h, self.record_rate)]

    def add_segment(self, seg: Segment) -> None:
        """One message per sample on the rig's position, estimates and loop channels,
        spelled and logged :data:`SLICE` samples at a time with ``pace`` between."""
        r = self._rig(seg.rig)
        cols = self._rows(seg)
        if not len(cols):
            return
        t = cols["t"]
        if self.announce and seg.rig not in self._announced:
            self._announced.add(seg.rig)
            text = f"rig {seg.rig}: first sample seq {seg.seq}, h = {seg.h:g} s"
            self.warn(seg.rig, float(t[0]), text, LogLevel.INFO)
        self._last_t = max(self._last_t, float(t[-1]))
        streams = []  # (channel, template) of the channels a sink takes
        ch = r.channel("position")
        if ch.has_sinks():
            refs = tuple(x for x in REFERENCES if not np.isnan(cols[f"{x}/y"]).all())
            streams.append((ch, position_template(refs)))
        ch = r.channel("estimates")
        if ch.has_sinks():
            delays = tuple(d * seg.h for d in seg.delays)
            streams.append((ch, estimates_template(seg.methods, delays, seg.primary)))
        if seg.has_loop:
            ch = r.channel("loop")
            if ch.has_sinks():
                streams.append((ch, LOOP_TEMPLATE))
        if not streams:
            return
        stamps = stamps_ns(t)
        for i in range(0, len(cols), SLICE):
            if i:
                self.pace()
            part = cols[i : i + SLICE]
            for ch, template in streams:
                _log_all(ch, stamps[i : i + SLICE], template.messages(part))

    def add(self, res) -> None:
        from .handover import pack

        self.add_segment(pack(res, self.methods))

    # -- per scoring -------------------------------------------------------------
    def add_metrics(
        self,
        rig: str,
        t: float,
        table: np.ndarray,
        primary: str | None,
        methods: list[str] | None = None,
    ) -> None:
        """The rolling ``[MSE, STD]`` figures per method (``table[method, quantity, stat]``)
        as one message at sample time ``t``."""
        if primary is None:
            return
        ch = self._rig(rig).channel("metrics")
        if not ch.has_sinks():
            return
        names = list(methods) if methods is not None else self.methods
        ch.log(orjson.dumps(metrics_message(t, primary, names, table)), log_time=ns(t))

    def add_loop_figures(self, rig: str, t: float, loop: dict) -> None:
        ch = self._rig(rig).channel("loop_figures")
        if ch.has_sinks():
            ch.log(orjson.dumps({"t": t, **loop}), log_time=ns(t))

    def warn(
        self, rig: str | None, t: float | None, text: str, level: LogLevel = LogLevel.WARN
    ) -> None:
        """A ``foxglove.Log`` line on the rig's log (the service's when ``rig`` is None),
        at sample time ``t`` (the latest sample time seen when None)."""
        if rig is None:
            if self._service_log is None:
                self._service_log = self.sinks.channel(fx.SERVICE_LOG, "log")
            ch = self._service_log
        else:
            ch = self._rig(rig).channel("log")
        if t is None or not np.isfinite(t):
            t = self._last_t
        stamp = ns(t)
        msg = {
            "timestamp": {"sec": stamp // 10**9, "nsec": stamp % 10**9},
            "level": fx.LOG_LEVEL.get(str(level), 3),
            "message": text,
            "name": rig or "service",
            "file": "",
            "line": 0,
        }
        ch.log(orjson.dumps(msg), log_time=stamp)

    def flush(self) -> None:
        """Nothing is held: each message goes out as it is made."""

    def close(self) -> None:
        self.sinks.close()


def _log_all(ch, stamps: Sequence[int], payloads: Sequence[bytes]) -> None:
    """Each payload on ``ch`` at its stamp (ns): the SDK's own call, looped in C (the
    channel's Python wrapper only checks the payload's type, bytes here)."""
    deque(map(ch.base.log, payloads, stamps, repeat(None, len(stamps))), maxlen=0)


def stamps_ns(t: np.ndarray) -> list[int]:
    """Sample times ``t`` (s) as log times (ns, not before 0), as :func:`ns` spells each."""
    return np.maximum(np.rint(t * 1e9), 0).astype(np.int64).tolist()


_SLOT = "\x00"  # where a column's value goes in a template (json.dumps spells it \u0000)
_ROW_END = b"\n"  # between the messages of a block (JSON text escapes every newline)


class RowTemplate:
    """Per-sample JSON messages of one shape, filled from a segment's columns.

    ``shape`` is the message as a nested dict whose leaves are either constants or
    :class:`Column` (a segment column's name): it is spelled as JSON once, as a format
    bytes string. A block's values are spelled by one ``orjson`` call (a float's shortest
    round-trip text, NaN and infinities as ``null``) and put into their places by one
    format of the template repeated for every row: the work is a few C calls per block,
    none per row (about 2 us per 4-method estimates message). A dict per sample and its
    encoding cost about four times as much.
    """

    def __init__(self, shape: dict) -> None:
        self.columns: list[str] = []
        text = json.dumps(self._slots(shape), separators=(",", ":"))
        self.text = text.replace("%", "%%").replace('"\\u0000"', "%b").encode()

    def _slots(self, node):
        if isinstance(node, dict):
            return {k: self._slots(v) for k, v in node.items()}
        if isinstance(node, Column):
            self.columns.append(node.name)
            return _SLOT
        return node

    def messages(self, cols: np.ndarray) -> list[bytes]:
        """One message per row of the structured array ``cols``."""
        n = len(cols)
        if not n:
            return []
        block = np.empty((n, len(self.columns)))
        for j, name in enumerate(self.columns):
            block[:, j] = cols[name]
        spelled = orjson.dumps(block, option=orjson.OPT_SERIALIZE_NUMPY)  # [[v,...],...]
        values = spelled[2:-2].replace(b"],[", b",").split(b",")
        return (_ROW_END.join([self.text] * n) % tuple(values)).split(_ROW_END)


@dataclass(frozen=True)
class Column:
    """A leaf of a :class:`RowTemplate`'s shape: the segment column ``name``."""

    name: str


@lru_cache(maxsize=64)
def position_template(refs: tuple[str, ...]) -> RowTemplate:
    """``{"t", "measured", "analytic", "truth"}``; a reference not in ``refs``: null."""
    shape = {"t": Column("t"), "measured": Column("y")}
    for r in REFERENCES:
        shape[r] = (
            {k: Column(reference_column(r, p)) for k, p in SIGNAL_KEYS.items()}
            if r in refs
            else None
        )
    return RowTemplate(shape)


@lru_cache(maxsize=64)
def estimates_template(
    methods: tuple[str, ...], delays: tuple[float, ...], primary: str | None
) -> RowTemplate:
    """``{"t", "reference", "methods": {name: estimates, errors[, delay (s)]}}``."""
    out = {}
    for i, m in enumerate(methods):
        est = {q: Column(estimate_column(q, m)) for q in QUANTITIES}
        est |= {f"{q}_error": Column(error_column(q, m)) for q in QUANTITIES}
        if delays and delays[i]:
            est["delay"] = delays[i]
        out[m] = est
    return RowTemplate({"t": Column("t"), "reference": primary, "methods": out})


LOOP_TEMPLATE = RowTemplate(
    {"t": Column("t"), **{p: Column(loop_column(p)) for p in ("u", "sigma", "e")}}
)


def metrics_message(t: float, primary: str, names: list[str], table: np.ndarray) -> dict:
    """The metrics channel's message: per method, then as the rows of a table."""
    methods, rows = {}, []
    for i, m in enumerate(names):
        figs = {
            q: {"mse": _num(table[i, qi, 0]), "std": _num(table[i, qi, 1])}
            for qi, q in enumerate(QUANTITIES)
        }
        methods[m] = figs
        rows.append(
            {"method": m, "t": t}
            | {f"{q}_{s}": figs[q][s] for q in QUANTITIES for s in ("mse", "std")}
        )
    return {"t": t, "reference": primary, "methods": methods, "table": rows}


def _num(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None
