"""The service's numbers for a fixed input, compared bit for bit with a stored golden file.

A fixed input goes through the real command line (``derivscope serve`` in one process,
two ``derivscope rig`` in others, Zenoh on loopback): ``bench``, a replayed recording
with its analytic reference and its truth, in real time; ``daq``, a rig piped in with
no reference and :data:`GAP_ROWS` missing (a long step of its own clock: the estimators
restart), its lines written as a DAQ delivers them (:func:`feed_daq`). The service
runs its default methods, a delayed one and one more, each of these two with a
parameter. The test collects every estimates and metrics message, reads the recording
back and compares with ``tests/data/golden_service.npz``:

* estimates, per rig and sample (``seq``): ``t`` and every field of every method
  (position, velocity, acceleration, a delayed method's ``delay``), exactly, NaN (a
  ``null`` on the wire) equal to NaN; what every message holds (fields, schema, member,
  methods in order);
* the recording: its entities and their series names; every per-sample entity
  (position, velocity and acceleration with their references, errors), time and values,
  exactly;
* but a FIR-filtered method (:data:`BLOCK_ROUNDED`) to :data:`BLOCK_ATOL` where either
  run filtered a sample in a block long enough for the FFT (timing decides the blocks;
  every shorter block sums in one order);
* the metrics messages and the recording's rolling-metrics entities at every ``seq``
  both runs took a metric at: exactly, but for the MSE and STD figures, which depend on
  timing in their last bits (:data:`FIGURES_RTOL`).

Left out, as timing decides them: how samples are grouped into messages (the worker
merges what is queued into one segment; hence the comparison per sample) and at which
samples the metrics are taken; the text logs, the markdown summary and the bar charts
(liveliness events, metric ticks); the blueprint.

The golden file holds the input and what the code before a change made of it. Write it
again only when a change of the numbers is intended (and say so in the commit)::

    PYTHONPATH=<checkout> python tests/test_golden.py --write [PATH]

It builds the input (:func:`make_inputs`), serves it as the test does and stores input
and output; identical series (a method's velocity on the wire and in the recording) are
stored once.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import itertools
import json
import math
import signal
import subprocess
import tempfile
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tests.procs import derivscope_cmd, running, wait_until

GOLDEN = Path(__file__).with_name("data") / "golden_service.npz"
FORMAT = 1  # of the golden file's layout (not of the service's messages)

H = 1e-3  # s, both rigs' sampling period
ROWS = 1000  # rows of each rig's input file
GAP_ROWS = (600, 630)  # the daq rig's rows [a, b) never sent: a step of 31 ms (31 h)
RIGS = ("bench", "daq")
# the service's default methods, a delayed method and one more
METHODS = ["study", "kalman_smoother", "tracking_differentiator"]
PARAMS = ["kalman_smoother.lag=0.015", "tracking_differentiator.r=80"]
STEADY_START = 0.5  # s: steady-state metrics inside the 1 s stream
BATCH = 20  # samples per message of the bench rig (one every 20 ms)
# metrics per s of sample time: above 1 / (BATCH H), a metric after every worker pass, so
# that two runs share most of their ticks whatever the worker merged
METRICS_RATE = 1000.0
ESTIMATES_KEY = "derivscope/rig/*/estimates"
METRICS_KEY = "derivscope/rig/*/metrics"
STATUS_KEY = "derivscope/service/derivscope/member/derivscope/status"
METRICS_ENTITY = "/metrics/"  # in an entity path: rolling figures, one row per tick
# The rolling and steady figures are sums over segments (running sums re-based at each
# exact recompute; Chan's merge of per-segment moments), and the worker merges what is
# queued into one segment: how many messages a segment holds is timing. The same samples
# split otherwise give figures a few ulp apart (measured: relative 1e-15 to 1e-13), so
# figures are compared to this; counts, times and everything else exactly.
FIGURES_RTOL = 1e-9
# Methods whose outputs depend in their last bits on how the samples were split into
# blocks: FIR filtering (estimators/fir.py) sums in compiled loops, in one order whatever
# the block, for blocks of up to _DIRECT_MAX_WORK samples times taps (655 samples of the
# algebraic's 200 taps), and by FFT overlap-save for longer ones (tests/test_estimators.py:
# bit for bit within the loops' range, to 1e-12 of the output's scale across it). The
# worker merges what is queued into one segment, split where the estimators restart
# (this input: the daq rig's long step); a sample of theirs that either run filtered in
# a piece longer than that is compared to BLOCK_ATOL of the series' largest value, any
# other exactly.
BLOCK_ROUNDED = ("algebraic",)
BLOCK_ATOL = 1e-12
TIMEOUT = 60.0  # s, for each wait of a run
# The piped rig's lines are written DAQ_ROWS at a time, each group when its last row
# exists (the rows' own times, from the first estimates on), as a DAQ delivers them. A
# pipe written flat out arrives in one burst that the worker merges into one segment:
# one estimates message of the whole stream (about 320 kB), which Zenoh fragments
# through a transmit queue of two 64 kB batches and, under its drop policy, drops whole
# when the service's transmit thread does not run within 50 ms (a loaded host): the
# test would see none of the rig's samples.
DAQ_ROWS = 10


# -- the input ----------------------------------------------------------------------------
def make_inputs() -> dict[str, str]:
    """The two rigs' CSV files (SI units). ``bench``: ``y = truth_y + noise``, the analytic
    reference ``A sin(w t)`` and a truth that lags it by 4 ms and carries a third
    harmonic; ``daq``: ``y`` only, on a clock that starts at 3 s, rows :data:`GAP_ROWS`
    left out. Written with 10 significant digits: the text is the input."""
    rng = np.random.default_rng(20260)
    t = np.arange(ROWS) * H
    A, w, lag, b = 0.04, 2 * math.pi * 1.5, 0.004, 0.002
    s, c = np.sin(w * (t - lag)), np.cos(w * (t - lag))
    s3, c3 = np.sin(3 * w * t), np.cos(3 * w * t)
    truth = {
        "truth_y": A * s + b * s3,
        "truth_v": A * w * c + 3 * w * b * c3,
        "truth_a": -A * w * w * s - 9 * w * w * b * s3,
    }
    analytic = {
        "analytic_y": A * np.sin(w * t),
        "analytic_v": A * w * np.cos(w * t),
        "analytic_a": -A * w * w * np.sin(w * t),
    }
    y = truth["truth_y"] + rng.normal(0.0, 5e-6, ROWS)
    keep = np.r_[0 : GAP_ROWS[0], GAP_ROWS[1] : ROWS]
    y_daq = 0.02 * np.sin(2 * math.pi * 0.8 * t) ** 3 + rng.normal(0.0, 2e-5, ROWS)
    return {
        "bench": _csv({"t": t, "y": y, **analytic, **truth}),
        "daq": _csv({"t": t[keep] + 3.0, "y": y_daq[keep]}),
    }


def _csv(cols: dict[str, np.ndarray]) -> str:
    rows = zip(*cols.values(), strict=True)
    return "\n".join([",".join(cols), *(",".join(f"{v:.10g}" for v in r) for r in rows)]) + "\n"


def expected_samples() -> dict[str, int]:
    return {"bench": ROWS, "daq": ROWS - (GAP_ROWS[1] - GAP_ROWS[0])}


# -- one run of the service ---------------------------------------------------------------
def _session(port: int):
    """The test's own Zenoh peer: connects to the service on loopback, multicast off."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return zenoh.open(conf)


class _Collector:
    """Every estimates and metrics message, decoded, in arrival order; samples per rig."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.estimates: list[dict] = []
        self.metrics: list[dict] = []
        self.counts = dict.fromkeys(RIGS, 0)
        self.subs = [
            session.declare_subscriber(ESTIMATES_KEY, self._on_estimates),
            session.declare_subscriber(METRICS_KEY, self._on_metrics),
        ]

    def _on_estimates(self, sample) -> None:
        m = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.estimates.append(m)
            self.counts[m["rig"]] = self.counts.get(m["rig"], 0) + len(m["t"])

    def _on_metrics(self, sample) -> None:
        m = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.metrics.append(m)

    def samples(self) -> dict[str, int]:
        with self.lock:
            return dict(self.counts)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _status_ok(session) -> bool:
    return any(r.ok is not None for r in session.get(STATUS_KEY, timeout=1.0))


@dataclass
class Run:
    """What one run of the service gave: decoded messages in arrival order, the recording."""

    estimates: list[dict]
    metrics: list[dict]
    rrd: Path
    seconds: float


def run_service(workdir: Path, port: int, inputs: dict[str, str]) -> Run:
    """Serve ``inputs`` once (files and logs under ``workdir``) and collect what came out."""
    began = time.monotonic()
    for rig, text in inputs.items():
        (workdir / f"{rig}.csv").write_text(text)
    endpoint = f"tcp/127.0.0.1:{port}"
    rrd = workdir / "golden.rrd"
    serve = derivscope_cmd(
        *("serve", "--listen", endpoint, "--rrd", str(rrd), "--methods", *METHODS),
        *(a for p in PARAMS for a in ("--param", p)),
        *("--steady-start", str(STEADY_START), "--metrics-rate", str(METRICS_RATE)),
        *("--status-interval", "0"),
    )
    bench = derivscope_cmd(
        *("rig", "--source", "replay", "--file", str(workdir / "bench.csv")),
        *("--batch", str(BATCH), "--connect", endpoint),
    )
    daq = derivscope_cmd(
        "rig", "--source", "stdin", "--h", str(H), "--rig-id", "daq", "--connect", endpoint
    )
    logs = {name: open(workdir / f"{name}.log", "w+") for name in ("serve", "bench", "daq")}
    session = _session(port)
    collector = _Collector(session)
    stop = threading.Event()  # (ends the feeder of the piped rig)
    feeder = None
    try:
        with running(serve, stdout=logs["serve"], stderr=subprocess.STDOUT) as svc:
            # a publisher's samples before its first match are lost: the rigs start once
            # the service answers its status (its subscriber is declared by then)
            up = wait_until(lambda: svc.poll() is not None or _status_ok(session), TIMEOUT)
            assert up and svc.poll() is None, _tail(logs["serve"])
            with (
                running(bench, stdout=logs["bench"], stderr=subprocess.STDOUT) as p_bench,
                running(
                    daq, stdin=subprocess.PIPE, stdout=logs["daq"], stderr=subprocess.STDOUT
                ) as p_daq,
            ):
                started = lambda: collector.samples()["daq"] > 0  # noqa: E731
                feeder = threading.Thread(
                    target=feed_daq, args=(p_daq.stdin, inputs["daq"], started, stop)
                )
                feeder.start()
                want = expected_samples()
                done = wait_until(lambda: collector.samples() == want, TIMEOUT)
                assert done, f"samples {collector.samples()}, want {want}: {_tail(logs['serve'])}"
                for p, name in ((p_bench, "bench"), (p_daq, "daq")):
                    assert p.wait(timeout=TIMEOUT) == 0, _tail(logs[name])
            svc.send_signal(signal.SIGTERM)
            assert svc.wait(timeout=TIMEOUT) == 0, _tail(logs["serve"])
        time.sleep(0.2)  # (the last metrics, sent as the service stops, come in)
    finally:
        stop.set()
        if feeder is not None:
            feeder.join(timeout=TIMEOUT)
        collector.close()
        session.close()
        for f in logs.values():
            f.close()
    with collector.lock:
        return Run(collector.estimates, collector.metrics, rrd, time.monotonic() - began)


def feed_daq(pipe, text: str, started, stop: threading.Event) -> None:
    """Write the piped rig's CSV ``text`` to ``pipe`` as a DAQ delivers it: the header
    and the first :data:`DAQ_ROWS` rows, then, once ``started()`` (its first estimates
    came back: the rig publishes) or :data:`TIMEOUT` s, :data:`DAQ_ROWS` rows at a time
    when the last of them exists; then the end of input. The samples carry the rows'
    own times: the pace decides how they arrive, not their numbers."""
    header, *rows = text.splitlines(keepends=True)
    times = [float(r.split(",", 1)[0]) for r in rows]
    try:
        pipe.write(header + "".join(rows[:DAQ_ROWS]))
        pipe.flush()
        wait_until(lambda: started() or stop.is_set(), TIMEOUT)
        origin = time.monotonic() - times[DAQ_ROWS - 1]
        for lo in range(DAQ_ROWS, len(rows), DAQ_ROWS):
            hi = min(lo + DAQ_ROWS, len(rows))
            if stop.wait(max(0.0, origin + times[hi - 1] - time.monotonic())):
                return
            pipe.write("".join(rows[lo:hi]))
            pipe.flush()
    except (BrokenPipeError, ValueError):  # (the rig is gone: its log says why)
        return
    finally:
        with contextlib.suppress(BrokenPipeError, ValueError):
            pipe.close()


def _tail(f, n: int = 3000) -> str:
    f.flush()
    f.seek(0)
    return f.read()[-n:]


# -- what a run gave, as named series -----------------------------------------------------
def _floats(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


def estimates_series(estimates: list[dict]) -> dict[str, np.ndarray]:
    """Per rig, one row per sample sorted by ``seq``: ``est/<rig>/seq``, ``.../t`` and
    ``.../<method>/<field>`` (a scalar field such as the delay repeated per sample)."""
    by_rig: dict[str, list[dict]] = {}
    for m in estimates:
        by_rig.setdefault(m["rig"], []).append(m)
    out: dict[str, np.ndarray] = {}
    for rig, msgs in sorted(by_rig.items()):
        cols: dict[str, list] = {"t": []}
        seq: list[int] = []
        for m in msgs:
            n = len(m["t"])
            seq += range(m["seq"], m["seq"] + n)
            cols["t"] += m["t"]
            for name, est in m["methods"].items():
                for key, v in est.items():
                    values = v if isinstance(v, list) else [v] * n
                    cols.setdefault(f"{name}/{key}", []).extend(values)
        seqs = np.array(seq, dtype=np.int64)
        assert len(np.unique(seqs)) == len(seqs), f"{rig}: a sample came twice"
        order = np.argsort(seqs, kind="stable")
        out[f"est/{rig}/seq"] = seqs[order]
        for key, values in cols.items():
            assert len(values) == len(seqs), f"{rig}: {key} is not in every message"
            out[f"est/{rig}/{key}"] = _floats(values)[order]
    return out


def segments(estimates: list[dict]) -> dict[str, np.ndarray]:
    """Per rig, ``(seq, samples)`` of every estimates message (one segment each)."""
    out: dict[str, list[tuple[int, int]]] = {}
    for m in estimates:
        out.setdefault(m["rig"], []).append((m["seq"], len(m["t"])))
    return {rig: np.array(sorted(s), dtype=np.int64).reshape(-1, 2) for rig, s in out.items()}


def message_shapes(estimates: list[dict]) -> list[str]:
    """What the estimates messages hold besides numbers: fields, schema, member, the
    methods in order and each method's fields (each distinct shape once)."""
    shapes = {
        json.dumps(
            {
                "fields": sorted(m),
                "schema": m["schema"],
                "service": m["service"],
                "methods": [[name, sorted(est)] for name, est in m["methods"].items()],
            }
        )
        for m in estimates
    }
    return sorted(shapes)


def recording_series(path: Path) -> tuple[dict[str, np.ndarray], dict[str, list[str]]]:
    """Every ``Scalars`` entity of a recording, rows sorted by time: ``rrd<entity>:time``
    (ns of the ``time`` timeline) and ``rrd<entity>:<series>`` for each of its series
    (NaN kept); and each entity's series names (its static ``SeriesLines:names``)."""
    import rerun.chunk as rc

    names: dict[str, list[str]] = {}
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for ch in rc.RrdReader(str(path)).store().stream().to_chunks():
        rb = ch.to_record_batch()
        if ch.is_static:
            if "SeriesLines:names" in rb.schema.names:
                names[ch.entity_path] = rb.column("SeriesLines:names").to_pylist()[-1]
            continue
        if "Scalars:scalars" not in rb.schema.names:
            continue
        col = rb.column("Scalars:scalars")
        widths = set(col.value_lengths().to_pylist())
        assert col.null_count == 0 and len(widths) == 1, f"{ch.entity_path}: ragged rows"
        flat = col.flatten()
        assert flat.null_count == 0, f"{ch.entity_path}: a null scalar"
        values = flat.to_numpy(zero_copy_only=False).astype(np.float64).reshape(len(col), -1)
        parts.setdefault(ch.entity_path, []).append(
            (rb.column("time").cast("int64").to_numpy(), values)
        )
    out: dict[str, np.ndarray] = {}
    for entity, ps in sorted(parts.items()):
        t = np.concatenate([p[0] for p in ps])
        v = np.concatenate([p[1] for p in ps])
        order = np.argsort(t, kind="stable")
        out[f"rrd{entity}:time"] = t[order]
        series = names.get(entity) or [str(j) for j in range(v.shape[1])]
        assert len(series) == v.shape[1], f"{entity}: {len(series)} names, {v.shape[1]} columns"
        for j, name in enumerate(series):
            out[f"rrd{entity}:{name}"] = v[order, j]
    return out, {e: names.get(e) for e in sorted(parts)}


# -- the golden file ------------------------------------------------------------------------
def _text(s: str) -> np.ndarray:
    return np.frombuffer(s.encode(), dtype=np.uint8)


def _untext(a: np.ndarray) -> str:
    return a.tobytes().decode()


def _blob_key(a: np.ndarray) -> str:
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode() + _bits(a).tobytes())
    return "blob/" + h.hexdigest()[:20]


@dataclass
class Golden:
    """A run as the golden file keeps it: named series (``est/...``, ``rrd...``), the
    estimates messages' segments and shapes, the recording's series names, the metrics
    messages, and the input it was made of."""

    series: dict[str, np.ndarray]
    segments: dict[str, np.ndarray]
    shapes: list[str]
    names: dict[str, list[str]]
    metrics: list[dict]
    inputs: dict[str, str]

    @classmethod
    def of(cls, run: Run, inputs: dict[str, str]) -> Golden:
        rec, names = recording_series(run.rrd)
        return cls(
            estimates_series(run.estimates) | rec,
            segments(run.estimates),
            message_shapes(run.estimates),
            names,
            run.metrics,
            inputs,
        )

    def save(self, path: Path) -> None:
        """A compressed .npz; a series equal bit for bit to another is stored once."""
        arrays: dict[str, np.ndarray] = {}
        manifest = {}
        for name, a in self.series.items():
            manifest[name] = key = _blob_key(a)
            arrays[key] = a
        meta = {
            "format": FORMAT,
            "methods": METHODS,
            "params": PARAMS,
            "steady_start": STEADY_START,
            "metrics_rate": METRICS_RATE,
            "batch": BATCH,
            "samples": expected_samples(),
            "shapes": self.shapes,
            "rrd_names": self.names,
            "series": manifest,
        }
        arrays["meta"] = _text(json.dumps(meta, indent=1))
        arrays["metrics"] = _text("\n".join(json.dumps(m) for m in self.metrics))
        for rig in RIGS:
            arrays[f"input/{rig}"] = _text(self.inputs[rig])
            arrays[f"segments/{rig}"] = self.segments[rig]
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **arrays)

    @classmethod
    def load(cls, path: Path) -> tuple[Golden, dict]:
        with np.load(path) as z:
            meta = json.loads(_untext(z["meta"]))
            return cls(
                {name: z[key] for name, key in meta["series"].items()},
                {rig: z[f"segments/{rig}"] for rig in RIGS},
                meta["shapes"],
                meta["rrd_names"],
                [json.loads(line) for line in _untext(z["metrics"]).splitlines()],
                {rig: _untext(z[f"input/{rig}"]) for rig in RIGS},
            ), meta


# -- comparing ----------------------------------------------------------------------------
def _bits(a: np.ndarray) -> np.ndarray:
    """Floats as the integers of their bits, every NaN one value: NaN equals NaN, -0
    differs from 0."""
    a = np.asarray(a)
    if a.dtype.kind != "f":
        return a
    return np.where(np.isnan(a), np.nan, a).astype(np.float64).view(np.int64)


def difference(got: np.ndarray, want: np.ndarray, loose: np.ndarray | None = None) -> str | None:
    """None when equal bit for bit, where ``loose`` (a mask) to :data:`BLOCK_ATOL` of the
    largest golden value; else how many values differ and the first one."""
    if got.shape != want.shape:
        return f"shape {got.shape}, golden {want.shape}"
    bad = _bits(got) != _bits(want)
    if loose is not None and bad.any():
        finite = np.isfinite(want)
        scale = np.max(np.abs(want[finite])) if finite.any() else 0.0
        bad &= ~(loose & (np.abs(got - want) <= BLOCK_ATOL * scale))
    where = np.argwhere(bad)
    if not len(where):
        return None
    i = tuple(int(k) for k in where[0])
    return f"{len(where)} of {got.size} differ, first at {i}: {got[i]!r}, golden {want[i]!r}"


def restarts(rig: str) -> list[int]:
    """The seqs at which ``rig``'s estimators restart (the daq rig's long step)."""
    return [GAP_ROWS[0]] if rig == "daq" else []


def fft_filtered(segs: np.ndarray, seq: np.ndarray, rig: str) -> np.ndarray:
    """For each ``seq``: did the FIR filter it in a block longer than its compiled loops
    take (a segment (``seq``, samples) between two restarts: one block)?"""
    import estimators
    from estimators.fir import _DIRECT_MAX_WORK

    longest = _DIRECT_MAX_WORK // estimators.create("algebraic", H).kernels.shape[1]
    out = np.zeros(len(seq), dtype=bool)
    for start, n in segs.tolist():
        edges = [start, *(r for r in restarts(rig) if start < r < start + n), start + n]
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            if hi - lo > longest:
                out[(seq >= lo) & (seq < hi)] = True
    return out


def _method_and_rig(key: str) -> tuple[str, str]:
    """``est/<rig>/<method>/<field>`` or ``rrd/rig/<rig>/...:<series>`` -> (the method or
    series, the rig)."""
    if key.startswith("est/"):
        parts = key.split("/")
        return (parts[2] if len(parts) > 3 else ""), parts[1]
    return key.rsplit(":", 1)[1], key.split("/")[2]


def per_sample_differences(got: Golden, want: Golden, keys: list[str]) -> dict[str, str]:
    """The series ``keys`` (one row per sample each) missing or different; a series of
    a :data:`BLOCK_ROUNDED` method loosely where either run filtered by FFT."""
    out = {k: "missing" for k in keys if k not in got.series}
    for k in [k for k in keys if k in got.series]:
        method, rig = _method_and_rig(k)
        loose = None
        if method in BLOCK_ROUNDED:
            if k.startswith("est/"):
                seq = want.series[f"est/{rig}/seq"]
            else:
                seq = _seq_of(want.series[k.rsplit(":", 1)[0] + ":time"], want.series, rig)
            loose = fft_filtered(got.segments[rig], seq, rig) | fft_filtered(
                want.segments[rig], seq, rig
            )
        if (d := difference(got.series[k], want.series[k], loose)) is not None:
            out[k] = d
    return out


def _leaves(obj, path: str = ""):
    """``(path, value)`` of every leaf of a decoded JSON message."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, f"{path}/{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, f"{path}[{i}]")
    else:
        yield path, obj


def _figures_close(got: np.ndarray, want: np.ndarray) -> bool:
    """Equal where NaN or exact, else within :data:`FIGURES_RTOL`."""
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    return got.shape == want.shape and bool(
        np.all((_bits(got) == _bits(want)) | np.isclose(got, want, rtol=FIGURES_RTOL, atol=0))
    )


def metrics_difference(got: dict, want: dict) -> str | None:
    """None when two metrics messages agree: the same leaves, each equal exactly (a float
    bit for bit), an MSE or STD figure to :data:`FIGURES_RTOL`; else the first that is not."""
    g, w = dict(_leaves(got)), dict(_leaves(want))
    if g.keys() != w.keys():
        return f"fields differ: {sorted(g.keys() ^ w.keys())[:5]}"
    for path, wv in w.items():
        gv = g[path]
        figure = path.rsplit("/", 1)[-1] in ("mse", "std")
        if isinstance(wv, float) and isinstance(gv, float):
            ok = _figures_close(gv, wv) if figure else _bits(gv) == _bits(wv)
        else:
            ok = type(gv) is type(wv) and gv == wv
        if not ok:
            return f"{path}: {gv!r}, golden {wv!r}"
    return None


def _by_seq(metrics: list[dict], rig: str) -> dict[int, set[str]]:
    """A rig's metrics messages by the last ``seq`` they include (the message a service
    sends as it stops repeats its last tick's)."""
    out: dict[int, set[str]] = {}
    for m in metrics:
        if m["rig"] == rig:
            out.setdefault(m["seq"], set()).add(json.dumps(m, sort_keys=True))
    return out


def _seq_of(t_ns: np.ndarray, series: dict[str, np.ndarray], rig: str) -> np.ndarray:
    """The sample number of each recorded time (the estimates give ``t`` of each ``seq``;
    -1 for a time no sample has). Rerun truncates seconds to whole ns: a recorded time
    may be 1 ns short of the sample's own time rounded."""
    ns = np.rint(series[f"est/{rig}/t"] * 1e9).astype(np.int64)
    order = np.argsort(ns)
    ns, seq = ns[order], series[f"est/{rig}/seq"][order]
    at = np.clip(np.searchsorted(ns, t_ns), 1, len(ns) - 1)
    at = np.where(np.abs(ns[at - 1] - t_ns) < np.abs(ns[at] - t_ns), at - 1, at)
    return np.where(np.abs(ns[at] - t_ns) <= 1, seq[at], -1)


# -- the tests -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def golden() -> tuple[Golden, dict]:
    return Golden.load(GOLDEN)


@pytest.fixture(scope="module")
def served(tmp_path_factory, golden) -> Golden:
    """The golden file's input served by the code under test, as the golden file keeps it."""
    from viewer.ports import free_port

    inputs = golden[0].inputs
    run = run_service(tmp_path_factory.mktemp("golden"), free_port(), inputs)
    return Golden.of(run, inputs)


def test_the_golden_file_is_small_and_of_this_layout(golden):
    _, meta = golden
    assert GOLDEN.stat().st_size < 600 << 10
    assert meta["format"] == FORMAT and meta["samples"] == expected_samples()
    ran = {k: meta[k] for k in ("methods", "params", "steady_start", "metrics_rate", "batch")}
    assert ran == {
        "methods": METHODS,
        "params": PARAMS,
        "steady_start": STEADY_START,
        "metrics_rate": METRICS_RATE,
        "batch": BATCH,
    }


def test_every_sample_arrives_and_the_messages_keep_their_shape(served, golden):
    want = golden[0]
    for rig, n in expected_samples().items():
        assert len(served.series[f"est/{rig}/seq"]) == n, rig
    assert served.shapes == want.shapes


def test_estimates_sample_by_sample(served, golden):
    want = golden[0]
    keys = [k for k in want.series if k.startswith("est/")]
    extra = [k for k in served.series if k.startswith("est/") and k not in want.series]
    assert keys and not extra, extra
    bad = per_sample_differences(served, want, keys)
    assert not bad, bad


def test_the_recordings_per_sample_columns(served, golden):
    want = golden[0]
    assert served.names == want.names  # the same entities, each with the same series
    keys = [k for k in want.series if k.startswith("rrd") and METRICS_ENTITY not in k]
    assert keys  # (entities and series are the same: the names are)
    bad = per_sample_differences(served, want, keys)
    assert not bad, bad


def test_metrics_messages_at_the_ticks_both_runs_took(served, golden):
    """Every metrics message at a ``seq`` both runs took a metric at (the last sample's,
    sent as the service stops, at least): everything exactly but the MSE and STD
    figures, which agree to :data:`FIGURES_RTOL` (see there)."""
    bad: dict[str, str] = {}
    for rig in RIGS:
        got, want = _by_seq(served.metrics, rig), _by_seq(golden[0].metrics, rig)
        common = sorted(got.keys() & want.keys())
        last = expected_samples()[rig] - 1  # (seq counts the samples sent)
        assert common and common[-1] == last, (rig, sorted(got), sorted(want))
        for s in common:
            for g, w in itertools.product(got[s], want[s]):
                if (d := metrics_difference(json.loads(g), json.loads(w))) is not None:
                    bad[f"{rig} seq {s}"] = d
    assert not bad, bad


def test_the_recordings_rolling_figures_at_the_ticks_both_runs_took(served, golden):
    """The recording's rolling MSE and STD at every ``seq`` both runs recorded a metric
    at, to :data:`FIGURES_RTOL`. The recording has no tick of the stop: a run whose every
    pass ended elsewhere than the golden run's compares nothing (a warning)."""
    want = golden[0]
    bad: dict[str, str] = {}
    compared = 0
    for rig in RIGS:
        prefix = f"rrd/rig/{rig}{METRICS_ENTITY}"
        for key in [k for k in want.series if k.startswith(prefix) and not k.endswith(":time")]:
            entity = key.rsplit(":", 1)[0]
            rows = []
            for g in (served, want):
                seq = _seq_of(g.series[f"{entity}:time"], g.series, rig)
                assert (seq >= 0).all(), f"{entity}: a metric at a time no sample has"
                rows.append(dict(zip(seq.tolist(), g.series[key], strict=True)))
            at = sorted(rows[0].keys() & rows[1].keys())
            compared += len(at)
            got_v, want_v = (np.array([r[s] for s in at]) for r in rows)
            if not _figures_close(got_v, want_v):
                bad[key] = f"at seq {at}: {got_v}, golden {want_v}"
    assert not bad, bad
    if not compared:
        warnings.warn("no recorded metric tick in common with the golden run", stacklevel=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", nargs="?", const=str(GOLDEN), required=True, metavar="PATH")
    path = Path(ap.parse_args().write)
    from viewer.ports import free_port

    inputs = make_inputs()
    with tempfile.TemporaryDirectory(prefix="derivscope-golden-") as tmp:
        run = run_service(Path(tmp), free_port(), inputs)
        Golden.of(run, inputs).save(path)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB; the run took {run.seconds:.1f} s)")


if __name__ == "__main__":
    main()
