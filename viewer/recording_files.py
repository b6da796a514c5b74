"""Where a service group's recording lives: one file per member, one recording id.

`derivscope serve --workers N --rrd run.rrd` writes ``run.<member>.rrd`` for each member
(``run.<member>.r<k>.rrd`` after its k-th restart); `derivscope view run.rrd` opens them
together when ``run.rrd`` itself does not exist.
"""

from __future__ import annotations

from pathlib import Path


def member_rrd(rrd: str | Path, member: str) -> Path:
    """The file member ``member`` records to, for a group recording ``rrd``."""
    p = Path(rrd)
    return p.with_name(f"{p.stem}.{member}{p.suffix or '.rrd'}")


def member_files(rrd: str | Path) -> list[Path]:
    """The member files of ``rrd`` that exist (``run.rrd`` -> ``run.*.rrd``), sorted."""
    p = Path(rrd)
    found = sorted(p.parent.glob(f"{p.stem}.*{p.suffix or '.rrd'}"))
    return [f for f in found if not f.name.endswith(".repaired.rrd")]


def resolve(targets: list[str]) -> list[Path]:
    """The files to open for ``targets``: each file as it is, or, for a group recording
    that is not a file itself, its members' files."""
    out: list[Path] = []
    for t in targets:
        p = Path(t)
        if p.is_file():
            out.append(p)
        elif members := member_files(p):
            out.extend(members)
        else:
            raise ValueError(f"{p}: no such recording (nor member files {p.stem}.*{p.suffix})")
    return out
