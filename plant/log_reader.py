"""Position logs as DAQs write them: how one is laid out (columns, delimiter, units) and
the reader that turns its lines, or a table's rows, into samples in SI units. The replay
(:class:`plant.sources.ReplaySource`) and the pipe (:class:`plant.pipe_source.PipeSource`)
read through it, so both take the same logs and refuse the same lines.

A text log holds one sample a line, its values separated by commas, tabs, semicolons or
whitespace (detected from the first line unless given); blank lines and ``#`` lines are
passed over. A first line that is not all numbers is a header. The time and position
columns are named by :class:`Columns` (a header name or a 0-based index); without it
the header names them (``t``, ``y`` and optionally all of ``analytic_{y,v,a}`` and/or
all of ``truth_{y,v,a}``), and a headerless log of two columns is ``t, y``. Units
(:class:`Units`): time in s, ms or us, position in m, mm or um; the analytic and truth
velocities and accelerations in those units per time unit (per time unit squared).

Each sample keeps its own time, re-based so that the first sample is at t = 0 (the
difference is taken in the log's own unit, then converted: an epoch-style clock keeps
its precision). Refused, line by line (the rest is read on): values that are not
numbers or not finite, a time that repeats or goes back, a line with another number of
values than the first. A layout that cannot read the log at all (a header without the
columns asked for, an index past the last column) is a :class:`LayoutError`.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, NamedTuple

import numpy as np

from .wire import H_RANGE, clipped

REQUIRED_COLUMNS = ("t", "y")
OPTIONAL_GROUPS = {
    "analytic": ("analytic_y", "analytic_v", "analytic_a"),
    "truth": ("truth_y", "truth_v", "truth_a"),
}
ALL_COLUMNS = (*REQUIRED_COLUMNS, *(c for cols in OPTIONAL_GROUPS.values() for c in cols))
SAID_CAP = 20  # refused lines said one by one; further ones only counted
INFER_STEPS = 50  # a pipe's nominal period: the median of its first this many steps
# an inferred period's significant digits: a clock's float noise is dropped (0.005, not
# 0.0050000000000000044), far within what the estimators take as a step of h (1e-6 h)
PERIOD_DIGITS = 9
FAR = 10  # a log's steps this many times off a given nominal period are said


class _Unit(StrEnum):
    @property
    def per_si(self) -> float:
        """How many of this unit make one SI unit (1000 for ms)."""
        return _PER_SI[self.value]


_PER_SI = {"s": 1.0, "ms": 1e3, "us": 1e6, "m": 1.0, "mm": 1e3, "um": 1e6}


class TimeUnit(_Unit):
    S = "s"
    MS = "ms"
    US = "us"


class LengthUnit(_Unit):
    M = "m"
    MM = "mm"
    UM = "um"


class Delimiter(StrEnum):
    """What separates a text log's values (``auto``: detected from its first line)."""

    AUTO = "auto"
    COMMA = "comma"
    TAB = "tab"
    SEMICOLON = "semicolon"
    WHITESPACE = "whitespace"  # any run of spaces and tabs

    @classmethod
    def detect(cls, line: str) -> Delimiter:
        """A tab, else a semicolon, else a comma in ``line``; else whitespace (a header
        may hold spaces inside its names, so spaces come last)."""
        for d in (cls.TAB, cls.SEMICOLON, cls.COMMA):
            if _CHARS[d] in line:
                return d
        return cls.WHITESPACE

    def split(self, line: str) -> list[str]:
        if self is Delimiter.WHITESPACE:
            return line.split()
        return [c.strip() for c in line.split(_CHARS[self])]


_CHARS = {Delimiter.COMMA: ",", Delimiter.TAB: "\t", Delimiter.SEMICOLON: ";"}


class LogFormat(StrEnum):
    CSV = "csv"  # a text table, any delimiter
    JSONL = "jsonl"  # one JSON object a line, keyed by column name
    PARQUET = "parquet"  # a table of named columns


class Fault(StrEnum):
    """Why a line is refused (a refusal's counter)."""

    VALUES = "values"  # not a number, not finite, missing
    TIME = "time"  # repeats or goes back
    COLUMNS = "columns"  # another number of values than the first line
    NOT_JSON = "not JSON"


class BadLine(ValueError):
    """A line (a row) that is refused; the rest of the log is read on."""

    def __init__(self, fault: Fault, message: str) -> None:
        super().__init__(f"{fault}: {message}")
        self.fault = fault


class LayoutError(ValueError):
    """A log that the layout cannot read at all."""


Column = str | int  # a header name, or a 0-based column index


@dataclass(frozen=True)
class Columns:
    """Which columns of a log hold the time and the position."""

    t: Column
    y: Column


@dataclass(frozen=True)
class Units:
    """The units of a log's time and position columns."""

    t: TimeUnit = TimeUnit.S
    y: LengthUnit = LengthUnit.M

    def __str__(self) -> str:
        """As ``--units`` takes them: ``t=ms,y=mm``."""
        return f"t={self.t},y={self.y}"


@dataclass(frozen=True)
class LogLayout:
    """How a log is laid out: ``columns`` (None: the header's names, or ``t, y`` for a
    headerless log of two columns), the delimiter of a text log, the units."""

    columns: Columns | None = None
    delimiter: Delimiter = Delimiter.AUTO
    units: Units = field(default_factory=Units)


def _pairs(text: str, form: str) -> dict[str, str]:
    """``k=v,k=v`` with keys among ``t`` and ``y``, each once; ValueError showing ``form``."""
    out: dict[str, str] = {}
    for item in text.split(","):
        key, eq, value = (s.strip() for s in item.partition("="))
        if not eq or not key or not value:
            raise ValueError(f"expected {form}, got {text!r}")
        if key not in REQUIRED_COLUMNS:
            raise ValueError(f"unknown key {key!r} in {text!r}: the keys are t and y ({form})")
        if key in out:
            raise ValueError(f"{key} given twice in {text!r}")
        out[key] = value
    return out


def parse_columns(text: str) -> Columns:
    """``t=COL,y=COL``, COL a header name or a 0-based column index (all digits)."""
    form = "t=COL,y=COL (COL: a header name or a 0-based column index)"
    found = _pairs(text, form)
    if len(found) != 2:
        raise ValueError(f"needs both t and y: {form}, got {text!r}")
    cols = {k: int(v) if v.isdigit() else v for k, v in found.items()}
    if cols["t"] == cols["y"]:
        raise ValueError(f"t and y are the same column in {text!r}")
    return Columns(**cols)


def parse_units(text: str) -> Units:
    """``t=UNIT,y=UNIT`` (either may be left out: s and m), time in s, ms or us, position
    in m, mm or um (``µ`` for ``u`` too)."""
    found = _pairs(text, "t=s|ms|us,y=m|mm|um")
    units = {}
    for key, kind in (("t", TimeUnit), ("y", LengthUnit)):
        value = found.get(key, getattr(Units(), key).value).replace("µ", "u")
        try:
            units[key] = kind(value)
        except ValueError:
            names = ", ".join(u.value for u in kind)
            raise ValueError(f"{key} takes one of {names}, got {value!r}") from None
    return Units(**units)


class Sample(NamedTuple):
    """One sample in SI units, its time re-based (the log's first sample at 0)."""

    t: float  # s
    y: float  # m
    analytic: tuple[float, float, float] | None  # y (m), v (m/s), a (m/s^2)
    truth: tuple[float, float, float] | None


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


class LogReader:
    """Samples from a log's lines (:meth:`line`) or a table's rows (:meth:`header`, then
    :meth:`row`), checked and in SI units. Raises :class:`BadLine` for a line to skip,
    :class:`LayoutError` for a log it cannot read."""

    def __init__(self, layout: LogLayout | None = None, fmt: LogFormat = LogFormat.CSV) -> None:
        layout = layout or LogLayout()
        if fmt is not LogFormat.CSV and layout.delimiter is not Delimiter.AUTO:
            raise LayoutError(f"a delimiter is for text tables, not {fmt}")
        cols = layout.columns
        if fmt is LogFormat.JSONL and cols and any(isinstance(c, int) for c in (cols.t, cols.y)):
            raise LayoutError("jsonl objects have no column order: name the keys (t=KEY,y=KEY)")
        self.layout = layout
        self.fmt = fmt
        self.samples = 0  # accepted so far
        self.t0: float | None = None  # the first sample's time as the log has it
        self.steps = (math.inf, 0.0)  # the shortest and the longest step, s
        self._delimiter = None if layout.delimiter is Delimiter.AUTO else layout.delimiter
        self._index: dict[str, int] | None = None  # column -> its index in a row
        self._width: int | None = None  # values a row has (None: the first row's)
        self._named = False  # the width is the header's
        self._last = -math.inf  # the previous sample's time as the log has it
        self._last_t = 0.0  # ... and re-based, s
        t, y = layout.units.t.per_si, layout.units.y.per_si
        # divisors to SI: position columns by the length unit, velocities by length per
        # time, accelerations by length per time squared
        self._per_si = {"y": y}
        for cols_ in OPTIONAL_GROUPS.values():
            self._per_si.update(zip(cols_, (y, y / t, y / (t * t)), strict=True))

    # -- the front ends -------------------------------------------------------------------
    def line(self, text: str) -> Sample | None:
        """The sample of one line of a text log; None for a header, a blank or ``#`` line."""
        text = text.strip().lstrip("\ufeff")  # (a byte-order mark starts some exports)
        if not text or text.startswith("#"):
            return None
        if self.fmt is LogFormat.JSONL:
            return self._record(text)
        if self._delimiter is None:
            self._delimiter = Delimiter.detect(text)
        cells = self._delimiter.split(text)
        if self._index is None:
            if not all(_is_number(c) for c in cells):
                self.header(cells)
                return None
            self._resolve(None)
        return self.row(cells)

    def header(self, names: Sequence[str]) -> None:
        """A table's column names (a text log's header line, a parquet file's columns)."""
        self._resolve([str(n).strip().strip('"') for n in names])

    def row(self, cells: Sequence[Any]) -> Sample:
        """The sample of one row of values (after the header, if any)."""
        assert self._index is not None, "header() before row()"
        if self._width is None:
            self._set_width(len(cells))
        elif len(cells) != self._width:
            first = "the header has" if self._named else "the first line has"
            raise BadLine(Fault.COLUMNS, f"{len(cells)} values, {first} {self._width}")
        return self._sample({k: cells[i] for k, i in self._index.items()})

    def _record(self, text: str) -> Sample:
        try:
            obj = json.loads(text)
        except ValueError:
            obj = None
        if not isinstance(obj, dict):
            raise BadLine(Fault.NOT_JSON, "expected an object with t and y")
        cols = self.layout.columns
        keys = {"t": cols.t, "y": cols.y} if cols else {k: k for k in ALL_COLUMNS}
        return self._sample({k: obj[key] for k, key in keys.items() if key in obj})

    # -- which column is which ------------------------------------------------------------
    def _resolve(self, names: list[str] | None) -> None:
        """Each used column's index, from the header ``names`` (None: headerless). Rows
        must have as many values as a header that names a used column; else as the
        first row (a header that only precedes indices may split otherwise: names with
        spaces between whitespace-separated values)."""
        cols = self.layout.columns
        if cols is None and names is not None:
            index = self._by_convention(names)
        elif cols is None:
            index = {"t": 0, "y": 1}
        else:
            index = {k: self._find(k, c, names) for k, c in (("t", cols.t), ("y", cols.y))}
        self._named = names is not None and (cols is None or not self._indices_only)
        self._index = index
        self._width = None
        if self._named:
            self._set_width(len(names))

    @property
    def _indices_only(self) -> bool:
        cols = self.layout.columns
        return cols is not None and isinstance(cols.t, int) and isinstance(cols.y, int)

    def _set_width(self, width: int) -> None:
        """Every row's width (the header's or the first row's), checked against the
        columns asked for."""
        if self.layout.columns is None and not self._named and width != 2:
            raise LayoutError(
                f"no header and {width} columns: say which hold the time and the position "
                "with --columns t=COL,y=COL (0-based indices)"
            )
        for key, i in self._index.items():
            if i >= width:
                raise LayoutError(f"--columns {key}={i}: the log has {width} column(s)")
        self._width = width

    @staticmethod
    def _by_convention(names: list[str]) -> dict[str, int]:
        """The header convention: ``t``, ``y`` and whole optional groups."""
        missing = [c for c in REQUIRED_COLUMNS if c not in names]
        if missing:
            raise LayoutError(
                f"header: missing column(s) {missing}; need t (s) and y (m), or say which "
                f"columns hold them with --columns t=COL,y=COL (the header has {names})"
            )
        index = {c: names.index(c) for c in REQUIRED_COLUMNS}
        for group, cols in OPTIONAL_GROUPS.items():
            present = [c for c in cols if c in names]
            if present and len(present) != len(cols):
                raise LayoutError(f"header: {group} needs all of {list(cols)}, got {present}")
            index.update({c: names.index(c) for c in present})
        return index

    @staticmethod
    def _find(key: str, col: Column, names: list[str] | None) -> int:
        if isinstance(col, int):
            return col  # (checked against the first row)
        if names is None:
            raise LayoutError(
                f"--columns {key}={col}: the log has no header (its first line is numbers); "
                "give 0-based column indices"
            )
        if col not in names:
            raise LayoutError(f"--columns {key}={col}: no such column; the header has {names}")
        return names.index(col)

    # -- the values -------------------------------------------------------------------------
    def _sample(self, raw: dict[str, Any]) -> Sample:
        for key in REQUIRED_COLUMNS:
            if key not in raw:
                raise BadLine(Fault.VALUES, f"no {key}")
        vals = {key: _number(key, cell) for key, cell in raw.items()}
        groups = {}
        for group, cols in OPTIONAL_GROUPS.items():
            present = [c for c in cols if c in vals]
            if present and len(present) != len(cols):
                raise BadLine(Fault.VALUES, f"{group} needs all of {list(cols)}")
            groups[group] = tuple(vals[c] / self._per_si[c] for c in cols) if present else None
        t_log = vals["t"]
        if t_log <= self._last:
            unit = self.layout.units.t
            what = (
                "repeats the previous sample's time"
                if t_log == self._last
                else f"goes back from the previous sample's {self._last!r} {unit}"
            )
            raise BadLine(Fault.TIME, f"t = {t_log!r} {unit} {what}")
        if self.t0 is None:
            self.t0 = t_log
        t = (t_log - self.t0) / self.layout.units.t.per_si
        if self.samples:
            step = t - self._last_t
            self.steps = (min(self.steps[0], step), max(self.steps[1], step))
        self._last, self._last_t = t_log, t
        self.samples += 1
        return Sample(t, vals["y"] / self._per_si["y"], groups["analytic"], groups["truth"])

    def origin(self) -> str:
        """Where time starts, for the user: ``t = 0 s is the log's 12.5 s (its first sample)``."""
        return f"t = 0 s is the log's {self.t0!r} {self.layout.units.t} (its first sample)"

    def steps_text(self) -> str:
        """The shortest and the longest step, ``steps 10 ms .. 310 ms`` (or empty)."""
        if self.samples < 2:
            return ""
        return f"steps {duration_text(self.steps[0])} .. {duration_text(self.steps[1])}"


def _number(key: str, cell: Any) -> float:
    if cell == "":
        raise BadLine(Fault.VALUES, f"{key} is empty")
    try:
        v = float(cell)
    except (TypeError, ValueError):
        raise BadLine(Fault.VALUES, f"{key} is not a number ({clipped(cell)})") from None
    if not math.isfinite(v):
        raise BadLine(Fault.VALUES, f"{key} is not finite ({clipped(cell)})")
    return v


class Refusals:
    """The lines a log's reader refused: the first :data:`SAID_CAP` said (where, why),
    all counted by :class:`Fault`."""

    def __init__(self, log: Callable[[str], None], prefix: str = "") -> None:
        self.log = log
        self.prefix = prefix
        self.counts: Counter[Fault] = Counter()

    def add(self, where: str, exc: BadLine) -> None:
        self.counts[exc.fault] += 1
        total = self.total
        if total <= SAID_CAP:
            more = " (further bad lines only counted)" if total == SAID_CAP else ""
            self.log(f"{self.prefix}{where}: {exc}; skipped{more}")

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def __str__(self) -> str:
        """``1 columns, 2 time`` (by fault), or ``none``."""
        return ", ".join(f"{n} {f}" for f, n in sorted(self.counts.items())) or "none"


def duration_text(s: float) -> str:
    """``s`` seconds as one reads them, to 3 digits: ``1.2 s``, ``16.7 ms``, ``250 us``."""
    for scale, unit in ((1.0, "s"), (1e-3, "ms")):
        if float(text := f"{s / scale:.3g}") >= 1.0:  # (as rounded: 0.9999 ms is 1 ms)
            return f"{text} {unit}"
    return f"{s * 1e6:.3g} us"


def check_period(h: Any, what: str = "--h") -> float:
    """``h`` (s) if it is a nominal period the position message takes, else ValueError."""
    if not (isinstance(h, int | float) and H_RANGE[0] <= h <= H_RANGE[1]):
        raise ValueError(f"{what} must be in [{H_RANGE[0]:g}, {H_RANGE[1]:g}] s, got {h!r}")
    return float(h)


def median_period(t: Sequence[float] | np.ndarray, units: Units, what: str) -> float:
    """The median step of the times ``t`` (s) to :data:`PERIOD_DIGITS` significant digits,
    checked as a nominal period; ``what`` names it in the error (which suggests the
    unit a time in ms read as s would need)."""
    h = float(f"{np.median(np.diff(np.asarray(t, dtype=float))):.{PERIOD_DIGITS}g}")
    if not H_RANGE[0] <= h <= H_RANGE[1]:
        raise ValueError(
            f"{what}, {h:g} s, is not a sampling period in [{H_RANGE[0]:g}, {H_RANGE[1]:g}] "
            f"s{_unit_hint(h, units)}"
        )
    return h


def _unit_hint(step: float, units: Units) -> str:
    """What steps of ``step`` s may mean: a time in ms read as seconds."""
    return "; is the time in ms? (--units t=ms)" if step > 1 and units.t is TimeUnit.S else ""


def off_period(h: float, step: float, units: Units, what: str = "its median step") -> str | None:
    """A warning when a log's ``step`` (s; ``what`` names it) is :data:`FAR` times off the
    given nominal period ``h`` (s), else None."""
    if h / FAR <= step <= h * FAR:
        return None
    return (
        f"{what}, {duration_text(step)}, is far from the nominal period --h "
        f"{duration_text(h)}{_unit_hint(step, units)}"
    )
