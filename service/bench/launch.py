"""The processes a live bench starts: `derivscope serve` and `derivscope rig --json`
command lines, their logs, the rigs' summaries (read from their JSON line on stdout) and
``rerun rrd verify``."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from ..core import messages
from ..core.processes import running
from .status import BATCH

RIGS_PER_PUBLISHER = 30


def derivscope(*args: str) -> list[str]:
    """The command line of ``derivscope ARGS`` with this interpreter."""
    return [sys.executable, "-m", "service.cli", *args]


@contextlib.contextmanager
def logged(cmd: list[str], out: Path, name: str, **kw) -> Iterator[subprocess.Popen]:
    """``cmd`` :func:`running`, its stderr in ``out/<name>.log`` (a pipe the bench does
    not read while a step runs would fill)."""
    with (out / f"{name}.log").open("w") as log, running(cmd, stderr=log, **kw) as proc:
        yield proc


def serve_cmd(
    port: int, rrd: Path, name: str, extra: tuple[str, ...] = (), rigs: int = 1, workers: int = 0
) -> list[str]:
    """`derivscope serve` listening on ``port``, recording to ``rrd``, as member ``name``
    (with ``workers``: a router and that many members)."""
    return derivscope(
        "serve",
        *("--rrd", str(rrd), "--listen", f"tcp/127.0.0.1:{port}", "--name", name),
        *("--status-interval", "0", "--max-rigs", str(max(64, rigs))),
        *extra,
        *(["--workers", str(workers)] if workers else []),
    )


def sink_args(out: Path, name: str, foxglove: bool | None, mcap: bool | None) -> tuple:
    """`serve`'s options for the Foxglove sinks a bench adds: a WebSocket server on a
    free loopback port, an MCAP file ``out/<name>.mcap``."""
    from ..core import zenoh_session

    args: tuple[str, ...] = ()
    if foxglove:
        args += ("--foxglove", f"127.0.0.1:{zenoh_session.free_port()}")
    if mcap:
        args += ("--mcap", str(out / f"{name}.mcap"))
    return args


def rig_cmds(
    port: int, rigs: int, seconds: float, batch: int = BATCH, precompute: bool = False
) -> list[list[str]]:
    """`derivscope rig --json` publishers of ``rigs`` rigs (``RIGS_PER_PUBLISHER`` a
    process) at 1 kHz in real time for ``seconds``, connected to ``port``. With
    ``precompute`` each simulates and encodes its whole stream before the first sample,
    so that while it streams the host's CPU goes to the service, not to simulating the
    benches (about 18 MB of memory per rig and 20 s)."""
    out = []
    for first in range(0, rigs, RIGS_PER_PUBLISHER):
        n = min(RIGS_PER_PUBLISHER, rigs - first)
        out.append(
            derivscope(
                "rig",
                *("--rigs", str(n), "--first-rig", str(first), "--seed", "0", "--speed", "1"),
                *("--duration", f"{seconds:g}", "--batch", str(batch), "--wait", "20"),
                *("--connect", f"tcp/127.0.0.1:{port}", "--json"),
                *(["--precompute"] if precompute else []),
            )
        )
    return out


@dataclass
class Publisher:
    """A running `derivscope rig --json` and its log."""

    proc: subprocess.Popen
    log: Path

    def running(self) -> bool:
        return self.proc.poll() is None

    def summary(self, timeout: float = 30.0) -> dict:
        """Its summary once it has finished (RuntimeError if it printed none)."""
        stdout, _ = self.proc.communicate(timeout=timeout)
        for line in (stdout or "").splitlines():
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if isinstance(msg, dict) and msg.get("schema") == messages.RIG_SUMMARY_SCHEMA:
                return msg
        raise RuntimeError(
            f"a rig publisher (exit code {self.proc.returncode}) printed no "
            f"{messages.RIG_SUMMARY_SCHEMA} line; its log: {self.log}"
        )


def start_rigs(
    stack: contextlib.ExitStack,
    port: int,
    rigs: int,
    seconds: float,
    out: Path,
    run: str,
    precompute: bool = False,
) -> list[Publisher]:
    """The publishers of :func:`rig_cmds`, entered on ``stack`` (each stopped with its
    process group on the way out), their stderr in ``out/<run>_rigs<first rig>.log``."""
    pubs = []
    for i, cmd in enumerate(rig_cmds(port, rigs, seconds, precompute=precompute)):
        name = f"{run}_rigs{i * RIGS_PER_PUBLISHER}"
        pubs.append(Publisher(stack.enter_context(logged(cmd, out, name)), out / f"{name}.log"))
    return pubs


def samples_published(pubs: list[Publisher]) -> int:
    """Samples (all rigs) the finished publishers published, by their summaries."""
    return sum(int(p.summary()["samples"]) for p in pubs)


def verify_rrd(rrd: Path) -> bool:
    """``rerun rrd verify`` (its launcher starts a child: run it as a group)."""
    rerun = Path(sys.executable).with_name("rerun")
    exe = str(rerun) if rerun.exists() else shutil.which("rerun") or "rerun"
    with tempfile.TemporaryDirectory() as home:
        env = dict(os.environ, HOME=home, RERUN_ANALYTICS="false")
        with running([exe, "rrd", "verify", str(rrd)], env=env) as proc:
            try:
                proc.communicate(timeout=300)
            except subprocess.TimeoutExpired:
                return False
            return proc.returncode == 0
