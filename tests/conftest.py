"""Shared test helpers: free loopback ports, a throwaway HOME for Rerun."""

from __future__ import annotations

import os

# One OpenBLAS thread in the test process and every process it starts (they inherit the
# environment), set before numpy loads: the estimators' small matrices (Riccati solves
# of a candidate's setup) gain nothing from a second thread, whose spinning waits took
# as much CPU again on 2 shared cores (measured: `bench tune` 57 s wall, 59 s CPU with
# the default, 31 s and 23 s with one thread).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import atexit
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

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
