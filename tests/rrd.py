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
    return rc.RrdReader(str(path)).store().stream().to_chunks()


def scalars(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """entity path -> (sample time in s, values), sorted by time, static chunks left out."""
    parts: dict[str, list] = defaultdict(list)
    for ch in _chunks(path):
        if ch.is_static:
            continue
        rb = ch.to_record_batch()
        if "Scalars:scalars" not in rb.schema.names or "time" not in rb.schema.names:
            continue
        t = rb.column("time").cast("int64").to_numpy() * 1e-9
        v = np.array([x[0] for x in rb.column("Scalars:scalars").to_pylist()], dtype=float)
        parts[ch.entity_path].append((t, v))
    out = {}
    for path_, ps in parts.items():
        t = np.concatenate([p[0] for p in ps])
        v = np.concatenate([p[1] for p in ps])
        order = np.argsort(t, kind="stable")
        out[path_] = (t[order], v[order])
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


def rerun_cli() -> str:
    return str(Path(sys.executable).with_name("rerun"))


def verify(path: str | Path) -> subprocess.CompletedProcess:
    """``rerun rrd verify FILE`` (the venv's rerun, analytics off via the test HOME)."""
    return subprocess.run(
        [rerun_cli(), "rrd", "verify", str(path)],
        capture_output=True, text=True, timeout=120, env=dict(os.environ),
    )  # fmt: skip
