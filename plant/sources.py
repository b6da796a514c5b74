"""Sample sources behind one interface: the simulated rig, the analytic reference
through the sensor, and the replay of a recording or a DAQ's log (each sample at its
own time; :mod:`plant.log_reader` reads it). Each yields ``PositionBatch``es."""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .daq import DaqClock, DaqStream, Samples, seed_sequence
from .log_reader import (
    OPTIONAL_GROUPS,
    BadLine,
    LayoutError,
    LogFormat,
    LogLayout,
    LogReader,
    Refusals,
    check_period,
    duration_text,
    median_period,
    off_period,
)
from .params import ControllerParams, DaqParams, RigParams, SensorParams
from .sensor import Sensor, SensorArray
from .simulation import CONTROL_H, PlantSimulation
from .wire import RIG_ID, LoopSignals, PositionBatch, Signals, encode_position


class Source:
    """``read(n)`` returns the next ``n`` samples of every rig (fewer at the end, then [])."""

    h: float
    rig_ids: list[str]
    total: int | None  # samples per rig, None for endless
    kind = "source"  # what a rig of it is, in its description

    def read(self, n: int) -> list[PositionBatch]:
        raise NotImplementedError

    def info(self, rig: str) -> dict | None:
        """What rig ``rig`` is (``derivscope/rig/<rig>/info``); a source that knows its
        benches says more (None: nothing, and no query is answered)."""
        return {"rig": rig, "kind": self.kind, "h": self.h}

    def read_periods(self, n: int) -> list[PositionBatch] | None:
        """What :meth:`read` returns, None at the end (a source on a sampling clock says
        [] for a stretch with no sample)."""
        return self.read(n) or None

    def batches(self, n: int) -> Iterator[list[PositionBatch]]:
        while True:
            out = self.read(n)
            if not out:
                return
            yield out

    def messages(self, n: int) -> Iterator[list[tuple[PositionBatch, bytes]]]:
        """:meth:`batches`, each batch beside its wire message (:func:`encode_position`)."""
        for block in self.batches(n):
            yield [(b, encode_position(b)) for b in block]


def rig_names(count: int, first: int = 0) -> list[str]:
    return [f"rig{i}" for i in range(first, first + count)]


def _remaining(total: int | None, index: int, n: int) -> int:
    return n if total is None else max(0, min(n, total - index))


def _first_published(read_periods, n: int) -> list[PositionBatch]:
    """``read_periods(n)`` until a block publishes something ([] at the end): a block
    whose samples were all lost or stalled is not the end of the stream."""
    while (out := read_periods(n)) is not None:
        if out:
            return out
    return []


@dataclass(frozen=True)
class _Columns:
    """One rig's signals at the samples its DAQ took in a block (aligned with them)."""

    y: np.ndarray
    analytic: Signals
    truth: Signals
    loop: LoopSignals | None = None


def _cut(s, lo: int, hi: int):
    """``s`` (Signals or LoopSignals) restricted to samples ``lo .. hi - 1``."""
    if isinstance(s, LoopSignals):
        return LoopSignals(s.u[lo:hi], s.sigma[lo:hi], s.e[lo:hi], s.feedback, s.unstable)
    return Signals(s.y[lo:hi], s.v[lo:hi], s.a[lo:hi])


@dataclass
class _SineRigs(Source):
    """``rigs`` rigs tracking ``A sin(2 pi f t)``, sampled by a DAQ of nominal period ``h``
    through the sensor; rig ``i`` (named ``rig{first_rig + i}``) uses seed ``seed +
    first_rig + i`` for its sensor and its DAQ (:mod:`plant.daq`, ``daq``: the perfect
    clock by default). ``read(n)`` covers the next ``n`` sampling periods of time: a
    rig's samples in them, in one message per run of consecutive ``seq`` (a lost sample
    splits it), about ``n`` of them when the DAQ runs free, exactly ``n`` on the grid."""

    h: float = 1e-3
    f: float = 0.5
    A: float = 0.04
    duration: float | None = 20.0
    seed: int = 0
    rigs: int = 1
    sensor: SensorParams = field(default_factory=SensorParams)
    first_rig: int = 0
    daq: DaqParams = field(default_factory=DaqParams)

    def __post_init__(self) -> None:
        if not (isinstance(self.first_rig, int) and 0 <= self.first_rig <= 1_000_000):
            raise ValueError(f"first rig number must be in [0, 1000000], got {self.first_rig!r}")
        for name in ("h", "f", "A"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        self.daq.validate()
        first = self.first_rig
        self.sensors = [Sensor(self.sensor, self.seed + first + i) for i in range(self.rigs)]
        self.clocks = [DaqClock(self.daq, self.h, self.seed + first + i) for i in range(self.rigs)]
        self.rig_ids = rig_names(self.rigs, first)
        self.total = None if self.duration is None else round(self.duration / self.h)
        self.index = 0  # sampling periods read so far

    def read(self, n: int) -> list[PositionBatch]:
        """The samples of the next ``n`` sampling periods (a block without any sample
        published, every one lost or stalled, is skipped: [] only at the end)."""
        return _first_published(self.read_periods, n)

    def read_periods(self, n: int) -> list[PositionBatch] | None:
        """The samples of exactly the next ``n`` sampling periods ([] if none was
        published); None at the end."""
        periods = _remaining(self.total, self.index, n)
        if periods == 0:
            return None
        if self.daq.on_grid:  # the samples are the periods' own instants
            taken = [c.take(periods) for c in self.clocks]
        else:
            end = self._window_end(periods)
            taken = [c.until(end) for c in self.clocks]
        columns = self._sample(periods, taken)
        self.index += periods
        return [
            PositionBatch(
                rig,
                tk.seq + lo,
                self.h,
                tk.t[lo:hi],
                col.y[lo:hi],
                _cut(col.analytic, lo, hi),
                _cut(col.truth, lo, hi),
                None if col.loop is None else _cut(col.loop, lo, hi),
            )
            for rig, tk, col in zip(self.rig_ids, taken, columns, strict=True)
            for lo, hi in tk.runs()
        ]

    def _window_end(self, periods: int) -> float:
        """The end (s) of the next ``periods`` sampling periods."""
        return (self.index + periods) * self.h

    def _sample(self, periods: int, taken: list[Samples]) -> list[_Columns]:
        """Each rig's signals at its samples ``taken`` over the next ``periods``."""
        raise NotImplementedError


@dataclass
class SimulatedRig(_SineRigs):
    """The simulated bench (``plant.simulation``) through the sensor, with its reference
    and truth."""

    rig: RigParams = field(default_factory=RigParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    control_h: float | None = CONTROL_H  # s; None: the controller runs at h (coupled)
    description: str | None = None  # the rig description file it came from, if any
    # the loop: None, the true-state controller and no loop published (the idealised
    # case); "truth", the same with its loop published; else the differentiator the
    # controller runs on (its spec, e.g. "sliding_mode L=20"), ``feedback`` the
    # estimator itself at ``control_h``, one channel per rig (made by the caller:
    # plant/ knows no estimators, only their ``update``)
    feedback_name: str | None = None
    feedback: Any = None

    def __post_init__(self) -> None:
        super().__post_init__()
        self.sim = PlantSimulation(
            self.h, self.f, self.A, self.rigs, self.rig, self.controller, self.control_h
        )
        if (self.feedback is None) != (self.feedback_name in (None, "truth")):
            raise ValueError("a feedback method needs its estimator (and only it does)")
        self._sensor_array: SensorArray | None = None  # the loop's (made at its first step)
        # a closed loop reads the sensors at the control instants: a free-running DAQ
        # reads them at its own, with noise of its own
        seeds = (self.seed + self.first_rig + i for i in range(self.rigs))
        self._daq_sensors = [Sensor(self.sensor, seed_sequence(s, DaqStream.NOISE)) for s in seeds]

    def _measure(self, y: np.ndarray) -> np.ndarray:
        """One sample of every rig's sensor (the loop's, at the control period)."""
        if self._sensor_array is None:
            self._sensor_array = SensorArray(self.sensors)
        return self._sensor_array.measure(y)

    def info(self, rig: str) -> dict:
        """What the bench is (``derivscope/rig/<rig>/info``, the rig's Rerun log): the
        plant, controller, sensor and DAQ parameters (SI units), the periods (s)."""
        return {
            "rig": rig,
            "kind": "simulated",
            "h": self.h,
            "control_h": self.sim.control_h,
            "f_eq": self.f,
            "amplitude": self.A,
            "plant": dataclasses.asdict(self.rig),
            "controller": dataclasses.asdict(self.controller),
            "sensor": dataclasses.asdict(self.sensor),
            "daq": dataclasses.asdict(self.daq),
            "description": self.description,
            "feedback": self.feedback_name or "truth (not published)",
        }

    def _window_end(self, periods: int) -> float:
        return self.sim.window(periods)[1]

    def _sample(self, periods: int, taken: list[Samples]) -> list[_Columns]:
        """The plant at the DAQ's instants (on the grid: the sampling instants, the
        sensor's noise drawn at the control rate, every k-th used; free: the instants
        ``taken``, the physics integrated to each), through the sensor."""
        at = None if self.daq.on_grid else [tk.t for tk in taken]
        counts = [len(tk) for tk in taken]
        loop = None
        if self.feedback is not None:
            truth, ref, y, loop = self.sim.advance_closed(
                periods, self._measure, self.feedback, at=at
            )
            if y is None:  # the DAQ's own readings
                ys = [
                    s.measure(truth.y[:m, i])
                    for i, (s, m) in enumerate(zip(self._daq_sensors, counts, strict=True))
                ]
            else:
                ys = list(y.T)
        else:
            truth, ref, u = self.sim.advance(periods, at)
            k = self.sim.k
            ys = [
                s.measure(truth.y[:m, i], k)
                for i, (s, m) in enumerate(zip(self.sensors, counts, strict=True))
            ]
            if self.feedback_name is not None:
                loop = self.sim.loop_of(truth, ref, u)
        return [
            _Columns(
                ys[i],
                Signals(ref.y[:m, i], ref.v[:m, i], ref.a[:m, i]),
                Signals(truth.y[:m, i], truth.v[:m, i], truth.a[:m, i]),
                None
                if loop is None
                else LoopSignals(
                    loop.u[:m, i],
                    loop.sigma[:m, i],
                    loop.e[:m, i],
                    self.feedback_name,
                    self.sim.unstable[i],
                ),
            )
            for i, m in enumerate(counts)
        ]


def simulated_rig(bench, **kw) -> SimulatedRig:
    """The simulated rig(s) a :class:`~plant.rig_file.RigDescription` describes (``kw``:
    the stream: ``h``, ``f``, ``A``, ``duration``, ``seed``, ``rigs``, ``first_rig``;
    the loop: ``feedback_name``, ``feedback``)."""
    return SimulatedRig(
        **kw,
        sensor=bench.sensor,
        rig=bench.rig,
        controller=bench.controller,
        control_h=bench.control_h,
        daq=bench.daq,
        description=bench.source,
    )


class Precomputed(Source):
    """A finite ``source`` read to its end before the stream starts, in blocks of
    ``block`` sampling periods, and encoded; :meth:`read` and :meth:`messages` then
    hand out the same blocks and wire messages from memory. A load test's publisher
    spends its CPU on sending, not on simulating (the simulated bench costs about 60 us
    of CPU per rig and message of 10 samples, :mod:`plant.bench`) nor on encoding
    (about 14 us a message); the samples are those the source would have streamed."""

    def __init__(self, source: Source, block: int) -> None:
        if source.total is None:
            raise ValueError("a precomputed stream needs a duration (an endless one has no end)")
        if not (isinstance(block, int) and block >= 1):
            raise ValueError(f"block must be an integer >= 1 sampling period, got {block!r}")
        self.source, self.block = source, block
        self.h, self.rig_ids, self.total = source.h, source.rig_ids, source.total
        self.kind = source.kind
        self._blocks = list(source.messages(block))
        self._next = 0

    def info(self, rig: str) -> dict | None:
        return self.source.info(rig)

    def read(self, n: int) -> list[PositionBatch]:
        """The next block (``n`` must be the ``block`` it was read in); [] at the end."""
        return [b for b, _ in self._take(n)]

    def messages(self, n: int) -> Iterator[list[tuple[PositionBatch, bytes]]]:
        while out := self._take(n):
            yield out

    def _take(self, n: int) -> list[tuple[PositionBatch, bytes]]:
        if n != self.block:
            raise ValueError(f"this stream was precomputed in blocks of {self.block}, not {n}")
        if self._next >= len(self._blocks):
            return []
        out, self._blocks[self._next] = self._blocks[self._next], []  # (sent: let it go)
        self._next += 1
        return out


class Lab(Source):
    """Several sources side by side as one (a heterogeneous lab: a rig per description
    file); they share the sampling period and the duration."""

    def __init__(self, parts: list[Source]) -> None:
        if not parts:
            raise ValueError("a lab needs at least one rig")
        hs = {p.h for p in parts}
        if len(hs) > 1:
            raise ValueError(f"every rig of a lab streams at one h, got {sorted(hs)}")
        self.parts = parts
        self.h = parts[0].h
        self.rig_ids = [r for p in parts for r in p.rig_ids]
        if len(set(self.rig_ids)) != len(self.rig_ids):
            raise ValueError(f"rig names must differ, got {self.rig_ids}")
        self.total = parts[0].total

    def read(self, n: int) -> list[PositionBatch]:
        """The next ``n`` sampling periods of every rig, side by side in time (a rig
        whose DAQ stalls publishes nothing in them, the others go on)."""
        return _first_published(self.read_periods, n)

    def read_periods(self, n: int) -> list[PositionBatch] | None:
        parts = [p.read_periods(n) for p in self.parts]
        if all(p is None for p in parts):
            return None
        return [b for p in parts if p for b in p]

    def info(self, rig: str) -> dict:
        part = next((p for p in self.parts if rig in p.rig_ids), None)
        return part.info(rig) if part is not None else super().info(rig)


@dataclass
class ReferenceSource(_SineRigs):
    """The analytic reference ``A sin(2 pi f t)`` through the sensor, no dynamics
    (its truth is the reference itself)."""

    def _sample(self, periods: int, taken: list[Samples]) -> list[_Columns]:
        """The reference at each rig's instants, through its sensor."""
        w = 2 * math.pi * self.f
        out = []
        for s, tk in zip(self.sensors, taken, strict=True):
            t = tk.t
            ref = Signals(
                self.A * np.sin(w * t), self.A * w * np.cos(w * t), -self.A * w * w * np.sin(w * t)
            )
            out.append(_Columns(s.measure(ref.y), ref, ref))
        return out


REPLAY_SUFFIXES = {".parquet": LogFormat.PARQUET, ".pq": LogFormat.PARQUET}  # else text


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Recording:
    """A log read whole: its columns (``t`` s, re-based: the first sample at 0; ``y`` m;
    the optional groups' columns, SI), and how it was read."""

    columns: dict[str, np.ndarray]
    reader: LogReader
    refused: Refusals


def load_recording(
    path: str | Path, layout: LogLayout | None = None, log: Callable[[str], None] = _say
) -> Recording:
    """Read a log: a text table (.csv, .tsv, .txt, any other name; lines numbered from 1)
    or a .parquet table (rows numbered from 0), laid out as ``layout`` says
    (:mod:`plant.log_reader`). A refused line is said through ``log`` (the first
    :data:`~plant.log_reader.SAID_CAP`) and skipped; ValueError for a log that cannot
    be read (no file, a layout that does not fit, fewer than 2 samples)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    if path.suffix.lower() in (".jsonl", ".ndjson"):
        raise ValueError(
            f"{path}: a replay reads tables (text or .parquet); pipe a jsonl log in: "
            f"derivscope rig --source stdin --format jsonl < {path.name}"
        )
    fmt = REPLAY_SUFFIXES.get(path.suffix.lower(), LogFormat.CSV)
    try:
        reader = LogReader(layout, fmt)
        entries = _entries(path, reader)
    except LayoutError as exc:  # (options that do not fit the format, a table's header)
        raise ValueError(f"{path}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - pandas and pyarrow raise many kinds for a bad file
        raise ValueError(f"{path}: cannot read ({exc})") from None
    refused = Refusals(log, f"{path.name}: ")
    samples = []
    for where, parse, item in entries:
        try:
            sample = parse(item)
        except BadLine as exc:
            refused.add(where, exc)
            continue
        except LayoutError as exc:
            raise ValueError(f"{path}: {where}: {exc}") from None
        if sample is not None:
            samples.append(sample)
    if refused.total:
        log(f"{path.name}: refused {refused.total} line(s): {refused}")
    if len(samples) < 2:
        raise ValueError(f"{path}: {len(samples)} sample(s) read, a replay needs at least 2")
    columns = {"t": np.array([s.t for s in samples]), "y": np.array([s.y for s in samples])}
    for group, cols in OPTIONAL_GROUPS.items():  # (a table has a group in every row or none)
        if getattr(samples[0], group) is not None:
            values = np.array([getattr(s, group) for s in samples]).T
            columns.update(zip(cols, values, strict=True))
    return Recording(columns, reader, refused)


def _entries(path: Path, reader: LogReader) -> Iterator[tuple[str, Callable, Any]]:
    """``(where, how to read it, what)`` for each line of a text log or row of a table;
    the file is read (and a table's header taken) at once."""
    if reader.fmt is LogFormat.PARQUET:
        import pandas as pd  # (only a Parquet table needs it: most of 0.4 s at every rig start)

        df = pd.read_parquet(path)
        reader.header([str(c) for c in df.columns])
        rows = zip(*(df[c].tolist() for c in df.columns), strict=True)  # (Python scalars)
        return ((f"row {i}", reader.row, row) for i, row in enumerate(rows))
    lines = path.read_text(encoding="utf-8-sig", errors="replace").split("\n")
    return ((f"line {n}", reader.line, text) for n, text in enumerate(lines, 1))


@dataclass
class ReplaySource(Source):
    """A recorded rig (:func:`load_recording`): each sample at its own time, re-based
    so that the first is at t = 0, ``seq`` counting the samples; ``h`` is the nominal
    period (s): given, or the median step. What it read is said through ``log``."""

    path: str | Path = ""
    rig_id: str | None = None
    h: float | None = None
    layout: LogLayout | None = None
    log: Callable[[str], None] = _say
    kind = "replay"

    def __post_init__(self) -> None:
        name = self.rig_id or Path(self.path).stem
        if not RIG_ID.match(name):
            raise ValueError(f"rig id {name!r} must match {RIG_ID.pattern} (use --rig-id)")
        if self.h is not None:
            self.h, given = check_period(self.h), "--h"
        rec = load_recording(self.path, self.layout, self.log)
        t = rec.columns["t"]
        file = Path(self.path).name
        units = rec.reader.layout.units
        if self.h is None:
            self.h, given = median_period(t, units, f"{file}: the median step"), "the median step"
        elif warning := off_period(self.h, float(np.median(np.diff(t))), units):
            self.log(f"{file}: {warning}")
        self.log(
            f"{file}: {len(t)} samples over {duration_text(t[-1])}, "
            f"{rec.reader.steps_text()}; nominal period h = {duration_text(self.h)} ({given}); "
            f"{rec.reader.origin()}"
        )
        self.rig_ids = [name]
        self.total = len(t)
        self.index = 0
        self._cols = rec.columns

    def read(self, n: int) -> list[PositionBatch]:
        n = _remaining(self.total, self.index, n)
        if n == 0:
            return []
        sl = slice(self.index, self.index + n)
        groups = {
            g: Signals(*(self._cols[c][sl] for c in cols)) if cols[0] in self._cols else None
            for g, cols in OPTIONAL_GROUPS.items()
        }
        first, self.index = self.index, self.index + n
        return [
            PositionBatch(
                self.rig_ids[0],
                first,
                self.h,
                self._cols["t"][sl],
                self._cols["y"][sl],
                groups["analytic"],
                groups["truth"],
            )
        ]
