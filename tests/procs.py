"""Start a derivscope command as a child process and always stop it (whole group)."""

from __future__ import annotations

import sys
import time

from service.core.processes import running  # TERM, then KILL, the child's whole group

__all__ = ["derivscope_cmd", "running", "status_json", "wait_until"]


def derivscope_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "service.cli", *args]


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
    process (the command's own code, without a Python start of its own)."""
    import contextlib
    import io
    import json

    from service.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["status", "--json", "--connect", connect])
    assert code == 0, err.getvalue()
    return json.loads(out.getvalue())
