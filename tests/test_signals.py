"""SIGTERM at random moments never hangs `rig`, `serve` or `demo` (the handlers only set
a flag and write to a self-pipe: no lock is taken in a handler)."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from service.core.zenoh_session import free_port

from .procs import derivscope_cmd, running

RUNS = int(os.environ.get("DERIVSCOPE_SIGTERM_RUNS", "5"))  # 50 for the full check
COMMANDS = ("rig", "serve", "demo")
HUNG = 15.0  # s after SIGTERM that count as a hang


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


def _runs(command: str, port: int, tmp_path) -> list[tuple[int | None, float, str]]:
    """``command`` started ``RUNS`` times, one after the other, each sent SIGTERM at its
    seeded random moment after its start: per run its exit status (None: it hung), the
    s it took to stop after the signal, and its stderr."""
    rng = random.Random(f"sigterm-{command}")
    out = []
    for _ in range(RUNS):
        cmd = _commands(port, tmp_path)[command]
        with running(cmd) as proc:
            time.sleep(rng.uniform(0.3, 3.0))
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            try:
                _, err = proc.communicate(timeout=HUNG)
            except subprocess.TimeoutExpired:
                out.append((None, HUNG, ""))
                continue  # (stopped by running's kill of its group)
            took = time.monotonic() - t0
        out.append((proc.returncode, took, err))
    return out


@pytest.fixture(scope="module")
def stopped(tmp_path_factory) -> dict[str, list[tuple[int | None, float, str]]]:
    """Every command's runs (:func:`_runs`). The three commands' runs go side by side,
    each command on its own port and files: each run's moment is its own, from its own
    start, whatever the others do meanwhile."""
    with ThreadPoolExecutor(len(COMMANDS)) as pool:
        runs = {c: pool.submit(_runs, c, free_port(), tmp_path_factory.mktemp(c)) for c in COMMANDS}
        return {c: f.result() for c, f in runs.items()}


@pytest.mark.parametrize("command", COMMANDS)
def test_sigterm_at_random_moments_always_ends_the_command(command, stopped):
    assert len(stopped[command]) == RUNS
    for code, took, err in stopped[command]:
        if code is None:
            pytest.fail(f"{command} hung after SIGTERM")
        # the handler is installed before any heavy import: even a signal during start-up
        # ends the command cleanly
        assert code == 0, (code, err)
        assert took < 10, f"{command} took {took:.1f} s to stop"
