"""Shared test helpers: free loopback ports, a throwaway HOME for Rerun."""

from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

import service.cli  # noqa: F401 - its one OpenBLAS thread, set before numpy loads, here too
from service.core.zenoh_session import free_port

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


@pytest.fixture
def port() -> int:
    return free_port()
