"""`derivscope serve --workers N`: N members of one service group on this machine.

The supervisor runs a Zenoh router on the command's listen endpoints (where rigs
connect, as to a single service) and starts N ``derivscope serve --group G`` members,
each its own process and Zenoh session, connected to that router on a private loopback
port. The members share the rigs by rendezvous hashing (:mod:`.group`); the supervisor
only starts, restarts (a member that died) and stops them. Their recordings are one
Rerun recording (one recording id), one file per member: ``run.rrd`` becomes
``run.<member>.rrd``, opened together by ``derivscope view run.rrd``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from viewer.recording_files import member_rrd

from ..core import zenoh_session
from . import router

# options of the member command line that the supervisor sets itself
_OWN = {"--workers", "--listen", "--connect", "--name", "--rrd", "--recording-id", "--member-of"}
RESTART_DELAY = 1.0  # s before a member that died is started again
STOP_GRACE = 30.0  # s a member gets after SIGTERM (beyond --drain-timeout) before SIGKILL


def _without(argv: list[str], options: set[str]) -> list[str]:
    """``argv`` without ``options`` and their values (tokens up to the next ``--x``)."""
    out, skipping = [], False
    for tok in argv:
        if tok.startswith("--"):
            name = tok.split("=", 1)[0]
            skipping = name in options and "=" not in tok
            if name in options:
                continue
        elif skipping:
            continue
        out.append(tok)
    return out


@dataclass
class Member:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    starts: int = 0
    died_at: float | None = None
    files: list[Path] = field(default_factory=list)


def run(args: argparse.Namespace) -> int:
    """Router, members, then wait for SIGINT/SIGTERM; stop the members, then the router."""
    n = args.workers if args.workers > 0 else (os.cpu_count() or 1)
    stop = args.stop
    say = lambda m: print(f"derivscope serve: {m}", file=sys.stderr, flush=True)  # noqa: E731
    private = zenoh_session.free_port()
    conf = router.router_config(args)
    listen = json.loads(conf.get_json("listen/endpoints") or "[]")
    conf.insert_json5("listen/endpoints", json.dumps([*listen, f"tcp/127.0.0.1:{private}"]))
    hub = router.open_router(conf)
    base = args.name or "derivscope"
    rec_id = args.recording_id or str(uuid.uuid4())
    rrd = args.rrd if args.rrd or args.viewer else "derivscope.rrd"
    common = _without(args.argv, _OWN)  # the member's own options, as given
    members = [Member(f"{base}-{i}", common) for i in range(n)]
    try:
        for m in members:
            _start(m, private, rrd, rec_id, args)
        say(
            f"{n} member(s) of group {args.group or 'derivscope'} "
            f"({', '.join(m.name for m in members)}); router: "
            f"{zenoh_session.endpoints_text(args)}"
            + (f"; recording {rec_id}: {member_rrd(rrd, base + '-*')}" if rrd else "")
            + ". Ctrl-C to stop."
        )
        while not stop.wait(0.2):
            now = time.monotonic()
            for m in members:
                if m.proc is not None and m.proc.poll() is not None:
                    say(f"member {m.name} exited ({m.proc.returncode}); restarting it")
                    m.proc, m.died_at = None, now
                if m.proc is None and now - (m.died_at or 0) >= RESTART_DELAY:
                    _start(m, private, rrd, rec_id, args)
    finally:
        _stop_all(members, args.drain_timeout + STOP_GRACE)
        hub.close()
    if rrd:
        files = [str(f) for m in members for f in m.files if f.exists()]
        say(f"recording: {' '.join(files)} (open them together: derivscope view {rrd})")
    return 0


def _start(m: Member, private: int, rrd: str | None, rec_id: str, args) -> None:
    argv = [
        *m.argv,
        "--name",
        m.name,
        "--listen",
        "tcp/127.0.0.1:0",
        "--connect",
        f"tcp/127.0.0.1:{private}",
        "--recording-id",
        rec_id,
        "--member-of",
        str(os.getpid()),
    ]
    if rrd:
        suffix = f".r{m.starts}" if m.starts else ""
        path = member_rrd(rrd, m.name + suffix)
        m.files.append(path)
        argv += ["--rrd", str(path)]
    m.starts += 1
    # same process group: Ctrl-C in a terminal reaches every member, and so does a
    # signal to the group (tests, systemd)
    m.proc = subprocess.Popen([sys.executable, "-m", "service.cli", *argv])


def _stop_all(members: list[Member], grace: float) -> None:
    live = [m.proc for m in members if m.proc is not None and m.proc.poll() is None]
    for p in live:
        with contextlib.suppress(ProcessLookupError):
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace
    for p in live:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
            p.wait(5)
