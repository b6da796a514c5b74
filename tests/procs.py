"""Start a derivscope command as a child process and always stop it (whole group)."""

from __future__ import annotations

import sys

from service.bench.live import running  # TERM, then KILL, the child's whole group

__all__ = ["derivscope_cmd", "running"]


def derivscope_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "service.cli", *args]
