"""Read a Rerun recording back (rerun.chunk.RrdReader) into numpy arrays."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import rerun.chunk as rc


def _chunks(path: str | Path):
    reader = rc.RrdReader(str(path))
    try:
        return reader.store().stream().to_chunks()
    except RuntimeError:  # a file whose writer was killed has no footer: read it whole
        return reader.stream().to_chunks()


def scalars(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Series path -> (sample time in s, finite values), sorted by time.

    An entity whose scalars are 2-D (one column per series, named by its static
    ``SeriesLines:names``) gives one entry per series, ``<entity>/<name>``; NaN (a
    sample a series does not have) is left out, as the viewer leaves a gap.
    """
    chunks = list(_chunks(path))
    names: dict[str, list[str]] = {}
    for ch in chunks:
        rb = ch.to_record_batch()
        if ch.is_static and "SeriesLines:names" in rb.schema.names:
            names[ch.entity_path] = rb.column("SeriesLines:names").to_pylist()[-1]
    parts: dict[str, list] = defaultdict(list)
    for ch in chunks:
        if ch.is_static:
            continue
        rb = ch.to_record_batch()
        if "Scalars:scalars" not in rb.schema.names or "time" not in rb.schema.names:
            continue
        t = rb.column("time").cast("int64").to_numpy() * 1e-9
        rows = [x if x is not None else [] for x in rb.column("Scalars:scalars").to_pylist()]
        width = max(len(r) for r in rows)
        v = np.array([r + [np.nan] * (width - len(r)) for r in rows], dtype=float)
        series = names.get(ch.entity_path) or [None] * width
        for k in range(width):
            key = (
                ch.entity_path
                if series[k] is None or width == 1 and not names.get(ch.entity_path)
                else f"{ch.entity_path}/{series[k]}"
            )
            parts[key].append((t, v[:, k]))
    out = {}
    for path_, ps in parts.items():
        t = np.concatenate([p[0] for p in ps])
        v = np.concatenate([p[1] for p in ps])
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
        ok = np.isfinite(v)
        out[path_] = (t[ok], v[ok])
    return out


def texts(path: str | Path, component: str) -> dict[str, list[str]]:
    """entity path -> every value of a text component, e.g. ``TextLog:text``."""
    out: dict[str, list[str]] = defaultdict(list)
    for ch in _chunks(path):
        rb = ch.to_record_batch()
        if component in rb.schema.names:
            for x in rb.column(component).to_pylist():
                out[ch.entity_path].extend(x if isinstance(x, list) else [x])
    return out


def chunks_per_entity(path: str | Path) -> dict[str, int]:
    """How many chunks (static ones left out) each entity of a recording has."""
    out: dict[str, int] = defaultdict(int)
    for ch in _chunks(path):
        if not ch.is_static:
            out[str(ch.entity_path)] += 1
    return dict(out)


def bar_charts(path: str | Path) -> dict[str, dict]:
    """Each bar entity's static abscissa and colour and its values over time."""
    out: dict[str, dict] = {}
    for ch in _chunks(path):
        rb = ch.to_record_batch()
        entity = str(ch.entity_path)
        if "/bars/" not in entity:
            continue
        got = out.setdefault(entity, {"values": []})
        names = rb.schema.names
        if "BarChart:abscissa" in names:
            got["abscissa"] = _tensor_values(rb.column("BarChart:abscissa").to_pylist()[0][0])
        if "BarChart:color" in names:
            rgba = rb.column("BarChart:color").to_pylist()[0][0]
            got["color"] = ((rgba >> 24) & 255, (rgba >> 16) & 255, (rgba >> 8) & 255)
        if "BarChart:values" in names:
            values = rb.column("BarChart:values").to_pylist()
            got["values"] += [_tensor_values(v[0])[0] for v in values]
    return out


def _tensor_values(t: dict) -> list[float]:
    """A Rerun tensor's values (a dict of shape and buffer) as floats."""
    buf = t["buffer"]
    return [float(x) for x in (buf[1] if isinstance(buf, tuple) else buf)]


def rerun_cli() -> str:
    return str(Path(sys.executable).with_name("rerun"))


def verify(path: str | Path) -> subprocess.CompletedProcess:
    """``rerun rrd verify FILE`` (the venv's rerun, analytics off via the test HOME)."""
    return subprocess.run(
        [rerun_cli(), "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ),
    )


def blueprint_origins(path: str | Path) -> set[str]:
    """The ``space_origin`` of every view in the file's (first) blueprint store."""
    reader = rc.RrdReader(str(path))
    out = set()
    for ch in reader.store(store=reader.blueprints()[0]).stream().to_chunks():
        rb = ch.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            for v in rb.column("ViewBlueprint:space_origin").to_pylist():
                out.add((v[0] if isinstance(v, list) else v).strip("/"))
    return out
