"""Shared test helpers: free loopback ports, a throwaway HOME for Rerun."""

from __future__ import annotations

import atexit
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

# Keep Rerun's analytics off and its config out of the real HOME for every test process.
_HOME = tempfile.mkdtemp(prefix="derivscope-test-home-")
os.environ["HOME"] = _HOME
atexit.register(shutil.rmtree, _HOME, ignore_errors=True)
os.environ.setdefault("RERUN_ANALYTICS", "false")


def _disable_rerun_analytics() -> None:
    """The env var alone does not stop the first run writing its config (measured)."""
    rerun = Path(sys.executable).with_name("rerun")
    if rerun.exists():
        subprocess.run([str(rerun), "analytics", "disable"], capture_output=True, timeout=60)


_disable_rerun_analytics()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def port() -> int:
    return free_port()
