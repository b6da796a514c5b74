"""How every bench prints its figures: JSON lines (one object a row, the rows' own keys),
a markdown table (the table the docs paste) or an aligned text table, from one column
list per table."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, TextIO


class Format(StrEnum):
    """A bench's output: ``text`` (the default), ``json`` or ``markdown``."""

    TEXT = "text"
    JSON = "json"
    MARKDOWN = "markdown"


def add_format_options(parser: argparse.ArgumentParser) -> None:
    """``--json`` and ``--markdown`` (mutually exclusive) as ``args.format``."""
    g = parser.add_mutually_exclusive_group()
    for fmt, what in (
        (Format.JSON, "one JSON object per line (the figures' own keys)"),
        (Format.MARKDOWN, "a markdown table of the same figures"),
    ):
        g.add_argument(f"--{fmt}", dest="format", action="store_const", const=fmt, help=what)
    parser.set_defaults(format=Format.TEXT)


@dataclass(frozen=True)
class Column:
    """One column: its header, the row's ``key`` (or a function of the row) and the
    format of a number (``fmt``, e.g. ``".3g"``); a missing value prints as ``-``."""

    header: str
    key: str | Callable[[dict], Any]
    fmt: str = ""

    def value(self, row: dict) -> Any:
        return self.key(row) if callable(self.key) else row.get(self.key)

    def cell(self, row: dict) -> str:
        return cell(self.value(row), self.fmt)


def cell(value: Any, fmt: str = "") -> str:
    """``value`` as a table cell: ``-`` for none or a non-finite number."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int | float) and fmt:
        return format(value, fmt)
    return str(value)


def json_line(row: dict) -> str:
    return json.dumps(row)


def markdown(rows: Iterable[dict], columns: list[Column]) -> str:
    """A markdown table, one line per row."""
    lines = [_md_line(c.header for c in columns), "|---" * len(columns) + "|"]
    lines += [_md_line(c.cell(r) for c in columns) for r in rows]
    return "\n".join(lines)


def text(rows: Iterable[dict], columns: list[Column]) -> str:
    """An aligned table: text left, numbers right."""
    rows = list(rows)
    cells = [[c.cell(r) for c in columns] for r in rows]
    right = [any(_numeric(c.value(r)) for r in rows) for c in columns]
    widths = [max([len(c.header), *(len(row[i]) for row in cells)]) for i, c in enumerate(columns)]
    lines = [_aligned([c.header for c in columns], widths, [False] * len(columns))]
    return "\n".join(lines + [_aligned(row, widths, right) for row in cells])


def render(rows: list[dict], columns: list[Column], fmt: Format) -> str:
    """``rows`` in the format ``fmt``: JSON lines (every key), or the table of ``columns``."""
    if fmt == Format.JSON:
        return "\n".join(json_line(r) for r in rows)
    return (markdown if fmt == Format.MARKDOWN else text)(rows, columns)


FIGURES = [Column("figure", "figure"), Column("value", "value")]  # a one-row result's table


def as_figures(row: dict) -> list[dict]:
    """``row``'s keys as the rows of the :data:`FIGURES` table (a dict value as
    ``k v, ...``)."""

    def show(v: Any) -> Any:
        if isinstance(v, dict):
            return ", ".join(f"{k} {cell(x, '.4g')}" for k, x in v.items()) or "-"
        return cell(v, ".4g") if isinstance(v, float) else v

    return [{"figure": k, "value": show(v)} for k, v in row.items()]


class Table:
    """Rows printed as they come (a bench's steps run for minutes): JSON lines, or a
    table whose header leads the first row (text columns as wide as their headers, at
    least ``TEXT_WIDTH``)."""

    TEXT_WIDTH = 8

    def __init__(self, columns: list[Column], fmt: Format, out: TextIO | None = None) -> None:
        self.columns, self.fmt, self.out = columns, fmt, out or sys.stdout
        self.rows = 0
        self._widths = [max(len(c.header), self.TEXT_WIDTH) for c in columns]

    def add(self, row: dict) -> None:
        if self.fmt == Format.JSON:
            self._print(json_line(row))
        elif self.fmt == Format.MARKDOWN:
            if not self.rows:
                self._print(markdown([], self.columns))
            self._print(_md_line(c.cell(row) for c in self.columns))
        else:
            if not self.rows:
                heads = [c.header for c in self.columns]
                self._print(_aligned(heads, self._widths, [False] * len(heads)))
            right = [_numeric(c.value(row)) for c in self.columns]
            self._print(_aligned([c.cell(row) for c in self.columns], self._widths, right))
        self.rows += 1

    def _print(self, line: str) -> None:
        print(line, file=self.out, flush=True)


def _numeric(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _aligned(cells: list[str], widths: list[int], right: list[bool]) -> str:
    out = (v.rjust(w) if r else v.ljust(w) for v, w, r in zip(cells, widths, right, strict=True))
    return "  ".join(out).rstrip()


def _md_line(cells: Iterable[str]) -> str:
    return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"
