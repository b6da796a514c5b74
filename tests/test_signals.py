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


def test_a_stop_that_takes_long_writes_where_every_thread_waits(monkeypatch, capfd):
    """`serve`'s stop watchdog: past its time it says so and writes every thread's stack
    (so a hung stop shows where it waits); cancelled in time, it writes nothing."""
    import threading

    from service.commands import serve

    monkeypatch.setattr(serve, "STOP_STACKS_AFTER", 0.2)
    release = threading.Event()
    waiting = threading.Thread(target=release.wait, name="a-stuck-stop", daemon=True)
    waiting.start()
    serve._stop_watchdog().cancel()
    time.sleep(0.4)
    assert capfd.readouterr().err == ""
    serve._stop_watchdog()
    time.sleep(0.6)
    err = capfd.readouterr().err
    release.set()
    assert "derivscope serve: still stopping after 0.2 s; every thread:" in err
    assert "in wait" in err and "threading.py" in err and "test_signals.py" in err, err


def test_a_child_still_running_after_sigterm_is_killed_and_its_stderr_said(capfd):
    """`running`: a child that ignores SIGTERM is killed (its whole group), and the end
    of what it wrote on stderr is said, for the test report or the bench's log."""
    import sys

    from service.core import processes

    ignore = "import signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN);"
    code = ignore + " print('waiting here', file=sys.stderr, flush=True); time.sleep(120)"
    t0 = time.monotonic()
    with processes.running([sys.executable, "-c", code], stop_timeout=1.0) as proc:
        time.sleep(0.5)
    assert proc.returncode == -signal.SIGKILL and time.monotonic() - t0 < 10
    err = capfd.readouterr().err
    assert "still running 1 s after SIGTERM, killed" in err and "waiting here" in err, err
