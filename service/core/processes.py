"""Child processes in their own process group, stopped as a whole; what a group uses
(CPU seconds, resident memory) read from /proc."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def running(cmd: list[str], stop_timeout: float = 30.0, **kw) -> Iterator[subprocess.Popen]:
    """A child in its own process group; on exit TERM, then KILL after ``stop_timeout``
    s, the whole group (the tests start their processes with this too)."""
    opts = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, **kw}
    proc = subprocess.Popen(cmd, text=True, start_new_session=True, **opts)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.communicate(timeout=stop_timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                _, err = proc.communicate(timeout=10)
                _say_killed(proc, stop_timeout, err)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)


def _say_killed(proc: subprocess.Popen, waited: float, err) -> None:
    """A child that did not stop on SIGTERM, killed: said on stderr with the end of its
    own stderr (where a stop that hung says where it waited), when it was piped."""
    tail = err[-8000:] if isinstance(err, str) else ""
    print(
        f"{' '.join(map(str, proc.args))[:300]}: still running {waited:g} s after SIGTERM, killed"
        + (f"; the end of its stderr:\n{tail}" if tail else ""),
        file=sys.stderr,
    )


def process_group(pgid: int) -> list[int]:
    """The processes of a process group (the service and its recording process)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) == pgid:
                out.append(int(d.name))
    return out


def cpu_seconds(pgid: int) -> float:
    """User + system CPU time of a process group (all processes and threads), s."""
    total = 0.0
    for pid in process_group(pgid):
        with contextlib.suppress(OSError):
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def rss_mb(pgid: int) -> float:
    """Resident memory of a process group, MB."""
    total = 0.0
    for pid in process_group(pgid):
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) / 1024
    return total
