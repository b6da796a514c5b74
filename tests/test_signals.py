"""SIGTERM at random moments never hangs `rig`, `serve` or `demo` (the handlers only set
a flag and write to a self-pipe: no lock is taken in a handler)."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import time

import pytest

from .procs import derivscope_cmd, running

RUNS = int(os.environ.get("DERIVSCOPE_SIGTERM_RUNS", "5"))  # 50 for the full check


def _commands(port: int, tmp_path) -> dict[str, list[str]]:
    endpoint = f"tcp/127.0.0.1:{port}"
    return {
        "rig": derivscope_cmd(
            "rig", "--duration", "0", "--speed", "1", "--wait", "0", "--connect", endpoint
        ),
        "serve": derivscope_cmd(
            "serve",
            "--rrd",
            str(tmp_path / "s.rrd"),
            "--listen",
            endpoint,
            "--status-interval",
            "0",
        ),
        "demo": derivscope_cmd(
            "demo", "--duration", "0", "--speed", "1", "--rrd", str(tmp_path / "d.rrd")
        ),
    }


@pytest.mark.parametrize("command", ["rig", "serve", "demo"])
def test_sigterm_at_random_moments_always_ends_the_command(command, tmp_path, port):
    rng = random.Random(f"sigterm-{command}")
    for _ in range(RUNS):
        cmd = _commands(port, tmp_path)[command]
        with running(cmd) as proc:
            time.sleep(rng.uniform(0.3, 3.0))
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            try:
                proc.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{command} hung after SIGTERM")
            took = time.monotonic() - t0
        # the handler is installed before any heavy import: even a signal during start-up
        # ends the command cleanly
        assert proc.returncode == 0, (proc.returncode, proc.stderr)
        assert took < 10, f"{command} took {took:.1f} s to stop"
