"""A Rerun recording (.rrd) made by the service, rewritten as an MCAP file with the
channels `serve --mcap` writes (:mod:`.foxglove_writer`), and the reverse.

The recording's views are read back (:mod:`viewer.entities`: one 2-D scalar column per
view, its series named by the static ``SeriesLines``), each rig's samples joined on the
sample time into one :class:`~.handover.Segment` and handed to a
:class:`~.foxglove_writer.FoxgloveRecorder`, with the rolling figures and the log lines.
What the recording did not keep the file cannot have: a recording made with
``--record-rate`` has its decimated samples; a smoother's estimates are at the sample
time they are of (the recording placed them there), so its ``delay`` is not given.

The reverse reads the file's position, estimates and loop channels into one segment per
rig (a smoother's ``delay`` places its values, as the live recording does) and hands
them to a :class:`~.rerun_writer.RerunRecorder` with the figures and the log lines.
"""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson

from estimators import QUANTITIES
from viewer import entities as ent
from viewer import foxglove_topics as fx

from .foxglove_writer import SIGNAL_KEYS, FoxgloveRecorder, FoxgloveSinks
from .handover import (
    REFERENCES,
    SIGNAL_PARTS,
    Segment,
    column_names,
    error_column,
    estimate_column,
    loop_column,
    reference_column,
)
from .interface import LogLevel

_LOOP_PARTS = dict(zip(ent.LOOP_SIGNALS, ("u", "sigma", "e"), strict=True))


@dataclass
class _Entity:
    """One entity's scalar rows (sample time s, values) and its series' names."""

    names: list[str] | None = None
    parts: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    def table(self) -> tuple[np.ndarray, np.ndarray]:
        """(t, values (row, series)), sorted by time; a time logged twice kept once."""
        t = np.concatenate([p[0] for p in self.parts])
        width = max(p[1].shape[1] for p in self.parts)
        v = np.concatenate([_widen(p[1], width) for p in self.parts])
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
        keep = np.append(np.diff(t) > 0, True)  # (the last of equal times)
        return t[keep], v[keep]

    def series(self, name: str, t: np.ndarray) -> np.ndarray:
        """The series ``name`` at the times ``t`` (NaN where it has none)."""
        out = np.full(len(t), np.nan)
        if not self.parts or not self.names or name not in self.names:
            return out
        own_t, v = self.table()
        at = np.searchsorted(own_t, t)
        hit = at < len(own_t)
        hit[hit] = own_t[at[hit]] == t[hit]
        out[hit] = v[at[hit], self.names.index(name)]
        return out


def _widen(v: np.ndarray, width: int) -> np.ndarray:
    if v.shape[1] == width:
        return v
    return np.hstack([v, np.full((len(v), width - v.shape[1]), np.nan)])


@dataclass
class _Read:
    entities: dict[str, _Entity] = field(default_factory=lambda: defaultdict(_Entity))
    logs: list[tuple[str | None, float | None, str, str]] = field(default_factory=list)
    primary: dict[str, str] = field(default_factory=dict)


def _read(path: Path) -> _Read:
    import rerun.chunk as rc

    out = _Read()
    try:
        chunks = list(rc.RrdReader(str(path)).store().stream().to_chunks())
    except Exception as exc:  # the reader raises its own error types
        raise ValueError(f"{path}: not a readable Rerun recording ({exc})") from None
    for ch in chunks:
        entity = str(ch.entity_path).strip("/")
        rb = ch.to_record_batch()
        cols = rb.schema.names
        t = rb.column("time").cast("int64").to_numpy() / 1e9 if "time" in cols else None
        if ch.is_static and "SeriesLines:names" in cols:
            out.entities[entity].names = rb.column("SeriesLines:names").to_pylist()[-1]
        elif "Scalars:scalars" in cols and t is not None:
            rows = [x if x is not None else [] for x in rb.column("Scalars:scalars").to_pylist()]
            width = max(len(r) for r in rows)
            v = np.array([r + [np.nan] * (width - len(r)) for r in rows], dtype=float)
            out.entities[entity].parts.append((t, v))
        elif "TextLog:text" in cols:
            levels = rb.column("TextLog:level").to_pylist() if "TextLog:level" in cols else None
            rig = entity.split("/")[1] if entity.startswith("rig/") else None
            for i, text in enumerate(rb.column("TextLog:text").to_pylist()):
                level = (levels[i] or [LogLevel.WARN])[0] if levels else LogLevel.WARN
                when = float(t[i]) if t is not None else None
                out.logs.append((rig, when, (text or [""])[0], level))
        elif "TextDocument:text" in cols and entity.endswith("/summary"):
            for text in rb.column("TextDocument:text").to_pylist():
                found = re.search(r"Rolling error vs (\w+)", (text or [""])[0])
                if found:
                    out.primary[entity.split("/")[1]] = found.group(1)
    return out


def _rigs(read: _Read) -> list[str]:
    rigs: list[str] = []
    for entity in read.entities:
        parts = entity.split("/")
        if len(parts) == 3 and parts[0] == "rig" and parts[2] == "position":
            rigs.append(parts[1])
    return rigs


def _methods(read: _Read, rig: str) -> list[str]:
    names = read.entities[ent.derivative(rig, QUANTITIES[0])].names or []
    return [n for n in names if n not in ent.SIGNALS]


def rig_segment(read: _Read, rig: str) -> Segment:
    """Every recorded sample of ``rig`` as one segment (its own sample times)."""
    e = read.entities
    t, _ = e[ent.position(rig)].table()
    methods = tuple(_methods(read, rig))
    h = float(np.median(np.diff(t))) if len(t) > 1 else 1e-3
    cols: dict[str, np.ndarray] = {"t": t, "y": e[ent.position(rig)].series("measured", t)}
    for r in REFERENCES:
        cols[reference_column(r, "y")] = e[ent.position(rig)].series(r, t)
        for q, part in zip(QUANTITIES, SIGNAL_PARTS[1:], strict=True):
            cols[reference_column(r, part)] = e[ent.derivative(rig, q)].series(r, t)
    for q in QUANTITIES:
        for m in methods:
            cols[estimate_column(q, m)] = e[ent.derivative(rig, q)].series(m, t)
            cols[error_column(q, m)] = e[ent.error(rig, q)].series(m, t)
    has_loop = False
    for name, part in _LOOP_PARTS.items():
        loop = e.get(ent.loop(rig, name))
        has_loop = has_loop or bool(loop and loop.parts)
        values = loop.table() if loop and loop.parts else None
        cols[loop_column(part)] = _at(values, t)
    names = column_names(methods)
    block = np.ascontiguousarray(
        np.column_stack([cols.get(n, np.full(len(t), np.nan)) for n in names])
    )
    seq = round(t[0] / h) if len(t) else 0
    return Segment(rig, seq, h, read.primary.get(rig), methods, (), has_loop, block)


def _at(values: tuple[np.ndarray, np.ndarray] | None, t: np.ndarray) -> np.ndarray:
    """A one-series entity's values at the times ``t`` (NaN where it has none)."""
    out = np.full(len(t), np.nan)
    if values is None:
        return out
    own_t, v = values
    at = np.clip(np.searchsorted(own_t, t), 0, len(own_t) - 1)
    hit = own_t[at] == t
    out[hit] = v[at[hit], 0]
    return out


def _metrics(read: _Read, rig: str, methods: list[str]):
    """``(t, table[method, quantity, stat])`` of every recorded point of the figures."""
    tables = {}
    for qi, q in enumerate(QUANTITIES):
        for si, s in enumerate(ent.STATS):
            entity = read.entities.get(ent.metric(rig, s, q))
            if entity is None or not entity.parts:
                continue
            t, _ = entity.table()
            for m_i, m in enumerate(methods):
                for ti, v in zip(t.tolist(), entity.series(m, t).tolist(), strict=True):
                    tables.setdefault(ti, np.full((len(methods), 2, 2), np.nan))
                    tables[ti][m_i, qi, si] = v
    return sorted(tables.items())


def rrd_to_mcap(rrd: str | Path, mcap: str | Path, say: Callable[[str], None]) -> dict:
    """Write ``mcap`` from the recording ``rrd``; what was written, per rig (samples)."""
    rrd = Path(rrd)
    if not rrd.is_file():
        raise ValueError(f"{rrd}: no such recording")
    read = _read(rrd)
    rigs = _rigs(read)
    if not rigs:
        raise ValueError(f"{rrd}: no rig in this recording (not one the service made?)")
    written = {}
    with FoxgloveSinks(mcap=mcap) as sinks:
        methods = _methods(read, rigs[0])
        rec = FoxgloveRecorder(sinks, methods, announce=False)  # (the recording's own line)
        for rig in rigs:
            seg = rig_segment(read, rig)
            rec.set_methods(list(seg.methods))
            rec.add_segment(seg)
            primary = read.primary.get(rig)
            for t, table in _metrics(read, rig, list(seg.methods)):
                rec.add_metrics(rig, t, table, primary or "analytic", list(seg.methods))
            written[rig] = len(seg)
        for rig, t, text, level in sorted(read.logs, key=lambda x: x[1] or 0.0):
            rec.warn(rig, t, text, LogLevel(level) if level in ("INFO", "WARN") else "WARN")
    say(f"{rrd} -> {mcap}: " + ", ".join(f"{r} {n} samples" for r, n in written.items()))
    return written


def _read_mcap(path: Path) -> dict[str, dict[str, list[dict]]]:
    """``{rig or None: {stream: [message, ...]}}`` of an MCAP file `serve --mcap` wrote
    (the service's log under None), each stream in file order."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    out: dict = defaultdict(lambda: defaultdict(list))
    prefix = fx.rig_topic("", "")[:-2]  # "/derivscope/rig"
    try:
        with path.open("rb") as f:
            for _, ch, msg in make_reader(f).iter_messages(log_time_order=False):
                if ch.topic == fx.SERVICE_LOG:
                    out[None]["log"].append(orjson.loads(msg.data))
                elif ch.topic.startswith(prefix + "/"):
                    rig, _, stream = ch.topic[len(prefix) + 1 :].rpartition("/")
                    out[rig][stream].append(orjson.loads(msg.data))
    except (McapError, orjson.JSONDecodeError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable MCAP file of the service ({exc})") from None
    return out


def _mcap_segment(rig: str, streams: dict[str, list[dict]]) -> Segment:
    """Every sample of ``rig``'s position and estimates channels as one segment."""
    est = {m["t"]: m for m in streams.get("estimates", [])}
    pos = {m["t"]: m for m in streams.get("position", [])}
    loop = {m["t"]: m for m in streams.get("loop", [])}
    t = np.array(sorted(set(est) | set(pos)))
    methods: list[str] = []
    for m in est.values():
        methods += [name for name in m["methods"] if name not in methods]
    h = float(np.median(np.diff(t))) if len(t) > 1 else 1e-3
    names = column_names(tuple(methods))
    block = np.full((len(t), len(names)), np.nan)
    col = {name: i for i, name in enumerate(names)}
    delays = [0] * len(methods)
    primary = None
    for row, ti in enumerate(t.tolist()):
        block[row, col["t"]] = ti
        p = pos.get(ti)
        if p is not None:
            block[row, col["y"]] = _f(p.get("measured"))
            for r in REFERENCES:
                for key, part in SIGNAL_KEYS.items():
                    block[row, col[reference_column(r, part)]] = _f((p.get(r) or {}).get(key))
        e = est.get(ti)
        if e is not None:
            primary = e.get("reference") or primary
            for i, name in enumerate(methods):
                values = e["methods"].get(name) or {}
                for q in QUANTITIES:
                    block[row, col[estimate_column(q, name)]] = _f(values.get(q))
                    block[row, col[error_column(q, name)]] = _f(values.get(f"{q}_error"))
                if values.get("delay"):
                    delays[i] = round(values["delay"] / h)
        lp = loop.get(ti)
        if lp is not None:
            for part in ("u", "sigma", "e"):
                block[row, col[loop_column(part)]] = _f(lp.get(part))
    seq = round(t[0] / h) if len(t) else 0
    late = tuple(delays) if any(delays) else ()
    return Segment(rig, seq, h, primary, tuple(methods), late, bool(loop), block)


def _f(v) -> float:
    return np.nan if v is None else float(v)


def mcap_to_rrd(mcap: str | Path, rrd: str | Path, say: Callable[[str], None]) -> dict:
    """Write the Rerun recording ``rrd`` (with the dashboard) from an MCAP file the
    service wrote; what was written, per rig (samples)."""
    from viewer.blueprint import attach_blueprint

    from .rerun_writer import RerunRecorder, open_recording

    mcap = Path(mcap)
    if not mcap.is_file():
        raise ValueError(f"{mcap}: no such MCAP file")
    read = _read_mcap(mcap)
    segments = {rig: _mcap_segment(rig, s) for rig, s in read.items() if rig is not None}
    segments = {rig: seg for rig, seg in segments.items() if len(seg)}
    if not segments:
        raise ValueError(f"{mcap}: no rig's samples in this file (not one the service wrote?)")
    methods: list[str] = []
    for seg in segments.values():
        methods += [m for m in seg.methods if m not in methods]
    rec, _ = open_recording(rrd=rrd, say=say)
    with RerunRecorder(rec, methods, log_interval=1.0, say=say) as recorder:
        attach_blueprint(recorder)
        for rig, seg in segments.items():
            for start in range(0, len(seg), 1000):  # (in pieces, as the service sends them)
                piece = seg.block[start : start + 1000]
                seq = seg.seq + start
                recorder.add_segment(
                    Segment(
                        rig, seq, seg.h, seg.primary, seg.methods, seg.delays, seg.has_loop, piece
                    )
                )
            for m in read[rig].get("metrics", []):
                names = list(m["methods"])
                table = np.array(
                    [
                        [[_f(m["methods"][n][q][s]) for s in ent.STATS] for q in QUANTITIES]
                        for n in names
                    ]
                ).reshape(len(names), len(QUANTITIES), len(ent.STATS))
                recorder.add_metrics(rig, m["t"], table, m.get("reference"), names)
            for m in read[rig].get("loop_figures", []):
                recorder.add_loop_figures(rig, m.pop("t"), m)
        for rig, streams in read.items():
            for line in streams.get("log", []):
                stamp = line["timestamp"]["sec"] + line["timestamp"]["nsec"] * 1e-9
                level = (
                    LogLevel.INFO if line.get("level") == fx.LOG_LEVEL["INFO"] else LogLevel.WARN
                )
                recorder.warn(rig, stamp, line["message"], level)
    written = {rig: len(seg) for rig, seg in segments.items()}
    say(f"{mcap} -> {rrd}: " + ", ".join(f"{r} {n} samples" for r, n in written.items()))
    return written
