"""Markdown tables read back from a command's output (the benches' ``--markdown``)."""

from __future__ import annotations


def tables(text: str) -> list[list[dict]]:
    """Every markdown table in ``text``: a list of rows, each ``{header: cell}``."""
    found, lines = [], text.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].startswith("| ") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            head = _cells(lines[i])
            rows, i = [], i + 2
            while i < len(lines) and lines[i].startswith("| "):
                cells = _cells(lines[i])
                assert len(cells) == len(head), lines[i]
                rows.append(dict(zip(head, cells, strict=True)))
                i += 1
            found.append(rows)
        else:
            i += 1
    return found


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().removeprefix("|").removesuffix("|").split(" | ")]
