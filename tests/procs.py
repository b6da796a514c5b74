"""Start a derivscope command as a child process and always stop it (whole group)."""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys
import time

from service.core.processes import running  # TERM, then KILL, the child's whole group

__all__ = [
    "derivscope_cmd",
    "derivscope_main",
    "loaded_by",
    "running",
    "status_json",
    "wait_until",
]


def derivscope_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "service.cli", *args]


def derivscope_main(*args: str) -> subprocess.CompletedProcess:
    """`derivscope ARGS` run in this process (the command's own code, without a Python
    start of its own): its exit status and what it printed on stdout and stderr, as
    :func:`subprocess.run` gives them for :func:`derivscope_cmd`. A command stopped by a
    signal (`view`, ...) installs its SIGINT and SIGTERM handlers: this process's own
    are put back once it returns (so that pytest still stops on them)."""
    import signal

    from service.cli import main

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(list(args))
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def loaded_by(imports: tuple[str, ...], modules: tuple[str, ...]) -> set[str]:
    """Which of ``modules`` a fresh Python has loaded once it imported ``imports`` (what a
    command's start pays for, without this process's own imports)."""
    code = (
        f"import sys\nfor m in {list(imports)!r}: __import__(m)\n"
        f"print(' '.join(m for m in {list(modules)!r} if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split())


def wait_until(pred, timeout: float) -> bool:
    """Poll ``pred`` every 20 ms until it is true (True) or ``timeout`` s pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def status_json(connect: str) -> dict:
    """`derivscope status --json` of the group reached at ``connect``, run in this
    process."""
    import json

    proc = derivscope_main("status", "--json", "--connect", connect)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)
