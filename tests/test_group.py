"""A service group on real processes over loopback: a router, members in a group, rigs
in their own processes, the test's own session watching positions and estimates."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
import time
from collections import deque
from collections.abc import Iterator

import numpy as np
import zenoh

import estimators
from service.core import messages, ownership, status_client
from service.core.zenoh_session import free_port, make_config, wait_connected

from . import rrd
from .procs import derivscope_cmd, derivscope_main, running
from .procs import wait_until as _wait

GROUP = "testlab"
METHODS = ("backward", "sliding_mode")  # the members run and the test watches these two
BATCH = 50  # samples per message: 30 rigs at 1 kHz in few messages


class Watch:
    """Positions and estimates as they arrive (test's clock), per rig. Zenoh's callbacks
    only keep each message with its arrival time: decoding waits for a read, so that on
    a loaded host this process still takes every message and every status reply."""

    def __init__(self, port: int) -> None:
        self.session = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
        self.lock = threading.Lock()
        self.raw: deque[tuple[float, bool, bytes]] = deque()  # (arrival, estimate?, payload)
        self.y: dict[str, dict[int, np.ndarray]] = {}  # rig -> seq -> samples
        self.start: dict[str, tuple[float, float]] = {}  # rig -> (clock at sample 0, h) s
        self.est: dict[tuple[str, str], list[tuple[float, str, int, list]]] = {}
        declare = self.session.declare_subscriber
        self.subs = [declare(messages.estimates_key("*"), self._keeper(True))]
        self.subs.append(declare("derivscope/rig/*/position", self._keeper(False)))
        wait_connected(self.session, 10.0)

    def _keeper(self, is_estimate: bool):
        def keep(s: zenoh.Sample) -> None:
            self.raw.append((time.monotonic(), is_estimate, s.payload.to_bytes()))

        return keep

    @contextlib.contextmanager
    def decoded(self) -> Iterator[None]:
        """Held (``with``): every message kept so far decoded, and no other read."""
        with self.lock:
            while self.raw:
                now, is_est, payload = self.raw.popleft()
                m = json.loads(payload)
                if is_est:
                    for name, est in m["methods"].items():
                        self.est.setdefault((m["rig"], name), []).append(
                            (now, m["service"], m["seq"], est["velocity"])
                        )
                    continue
                self.y.setdefault(m["rig"], {})[m["seq"]] = np.array(m["y"])
                # the rig publishes in real time: its least-delayed message dates sample 0
                start = (now - m["seq"] * m["h"], m["h"])
                self.start[m["rig"]] = min(start, self.start.get(m["rig"], start))
            yield

    def seq_at(self, rig: str, t: float) -> float:
        """The sample ``rig`` was publishing at ``t`` (test's clock)."""
        with self.decoded():
            t0, h = self.start[rig]
        return (t - t0) / h

    def estimates(self, rig: str, method: str = METHODS[0]) -> list[tuple[float, str, int, list]]:
        with self.decoded():
            return list(self.est.get((rig, method), []))

    def services(self, rig: str, since: float, until: float = float("inf")) -> set[str]:
        return {x[1] for x in self.estimates(rig) if since <= x[0] <= until}

    def members(self, timeout: float = 5.0) -> list[dict]:  # (a loaded member is slow)
        return status_client.query(self.session, GROUP, timeout)

    def statuses_of(self, names: set[str], timeout: float = 20.0) -> dict[str, dict]:
        """Every member's status by name once exactly ``names`` answer (asked again for
        up to ``timeout`` s: a member on a loaded host may miss a query)."""
        got: dict[str, dict] = {}

        def answered() -> bool:
            got.clear()
            got.update({m["name"]: m for m in self.members()})
            return set(got) == names

        assert _wait(answered, timeout), (sorted(got), sorted(names))
        return got

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _member_cmd(name: str, router: int, tmp, *extra: str) -> list[str]:
    return derivscope_cmd(
        "serve",
        "--group",
        GROUP,
        "--name",
        name,
        "--connect",
        f"tcp/127.0.0.1:{router}",
        "--listen",
        "tcp/127.0.0.1:0",
        "--status-interval",
        "0",
        "--rrd",
        str(tmp / f"{name}.rrd"),
        "--methods",
        *METHODS,
        *extra,
    )


@contextlib.contextmanager
def _member(name: str, router: int, tmp) -> Iterator[subprocess.Popen]:
    """A member in its own process, its stderr in ``tmp/<name>.log`` (for the report of
    a failed check: :func:`_group_lines`)."""
    with (
        (tmp / f"{name}.log").open("w") as log,
        running(_member_cmd(name, router, tmp), stderr=log) as proc,
    ):
        yield proc


def _counts(statuses: dict[str, dict]) -> dict[str, dict]:
    """Each member's handover counts, as its status gives them."""
    return {n: st["handovers"] for n, st in sorted(statuses.items())}


def _group_lines(tmp, names: set[str]) -> str:
    """What the members said of the group and its handovers (their logs)."""
    words = ("group", "taken over", "handed over", "joined", "left", "error", "Traceback")
    out = []
    for n in sorted(names):
        lines = (tmp / f"{n}.log").read_text(errors="replace").splitlines()
        out += [f"{n}: {line}" for line in lines if any(w in line for w in words)]
    return "\n".join(out[-200:])


def _rig_cmd(router: int, rigs: int, first: int, seconds: float) -> list[str]:
    return derivscope_cmd(
        "rig",
        "--rigs",
        str(rigs),
        "--first-rig",
        str(first),
        "--batch",
        str(BATCH),
        "--duration",
        f"{seconds:g}",
        "--connect",
        f"tcp/127.0.0.1:{router}",
    )


def _close(v: np.ndarray, off: np.ndarray, tol: float) -> bool:
    try:
        np.testing.assert_allclose(v, off, rtol=0, atol=tol)
    except AssertionError:
        return False
    return True


def _check_offline(watch: Watch, rig: str, service: str) -> int:
    """The estimates ``service`` published for ``rig`` (from its first) equal offline
    computation over the samples from there; the number of samples compared."""
    compared = 0
    for method in METHODS:
        rows = sorted(
            (x for x in watch.estimates(rig, method) if x[1] == service), key=lambda x: x[2]
        )
        first, ends = rows[0][2], [x[2] + len(x[3]) for x in rows]
        missing = [
            (e, s) for e, s in zip(ends[:-1], [x[2] for x in rows[1:]], strict=True) if e != s
        ]
        if missing:  # (the member's status of the rig: a gap it counted, or a message lost here)
            said = {m["name"]: m["rigs"].get(rig) for m in watch.members()}.get(service)
            raise AssertionError(
                f"{rig} {method} by {service}: seqs [end, next) missing {missing}; {said}"
            )
        with watch.decoded():  # every sample the member estimated, as the test saw them
            ys = dict(watch.y[rig])
        if first not in ys:  # the test's subscription came too late for this rig's start
            return 0
        while any(s not in ys for s in range(rows[-1][2], ends[-1], BATCH)):
            rows, ends = rows[:-1], ends[:-1]  # its positions are still on their way here
        v = np.array([np.nan if e is None else e for x in rows for e in x[3]])
        # a member that started the rig afresh equals the offline library from its
        # first sample; one that took it over from where the group's estimates ended
        # warmed its estimators up on the samples before: the offline library from the
        # earliest of them the test saw (within the warm-up's reach)
        y = np.concatenate([ys[s] for s in range(first, ends[-1], BATCH)])
        off = estimators.differentiate(y, 1e-3, method).velocity
        tol = 1e-9 * np.nanmax(np.abs(off))
        if not _close(v, off, tol):
            start = first
            while start - BATCH in ys and first - start < 10000:
                start -= BATCH
            y = np.concatenate([ys[s] for s in range(start, ends[-1], BATCH)])
            off = estimators.differentiate(y, 1e-3, method).velocity[first - start :]
            np.testing.assert_allclose(v, off, rtol=0, atol=tol)
        compared += len(v)
    return compared


def _stop_together(*procs: subprocess.Popen) -> None:
    """SIGTERM to each process still running, all at once, so that their shutdowns
    (a member drains and closes its recording) overlap instead of adding up; each
    ``running`` then waits for its own (and stops what is left of its group)."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)


def test_a_group_shares_rigs_hands_them_over_and_takes_a_new_member(tmp_path):
    router = free_port()
    names = ["m0", "m1", "m2"]
    with contextlib.ExitStack() as stack:
        stack.enter_context(
            running(derivscope_cmd("router", "--listen", f"tcp/127.0.0.1:{router}"))
        )
        procs = {n: stack.enter_context(_member(n, router, tmp_path)) for n in names}
        watch = Watch(router)
        stack.callback(watch.close)
        assert _wait(lambda: len(watch.members(1.0)) == 3, 60), "members did not come up"
        rigs = [f"rig{i}" for i in range(30)]
        rig_procs = []
        for first in (0, 10, 20):
            # (long enough for a slow host: the rigs must still stream at the last check;
            # the stack stops them)
            rig_procs.append(stack.enter_context(running(_rig_cmd(router, 10, first, 120))))
        assert _wait(lambda: all(watch.estimates(r) for r in rigs), 30), "not every rig served"
        # (the members' own status lists every rig before the CLI is asked for it)
        assert _wait(lambda: sum(len(m["rigs"]) for m in watch.members()) == 30, 30)

        # every rig estimated by exactly one member: the estimates' publishers, the
        # members' status (asked by the `status` command, run in this process) and
        # rendezvous hashing agree
        connect = ("--connect", f"tcp/127.0.0.1:{router}")
        out = derivscope_main("status", "--group", GROUP, "--json", *connect)
        assert out.returncode == 0, out.stderr
        members = json.loads(out.stdout)["members"]
        assert sorted(m["name"] for m in members) == names
        served = {r: m["name"] for m in members for r in m["rigs"]}
        assert sum(len(m["rigs"]) for m in members) == 30 and sorted(served) == sorted(rigs)
        for r in rigs:
            assert watch.services(r, 0.0) == {served[r]} == {ownership.owner(set(names), r)}, r
        table = derivscope_main("status", "--group", GROUP, *connect).stdout
        assert "3 member(s)" in table and all(n in table for n in names)
        assert table.splitlines()[-1].split()[:2] == ["total", "30"]
        # each member's estimates are what offline computation gives over what it received
        # (once every rig's cover more than 3 s)
        covered = lambda r: sum(len(x[3]) for x in watch.estimates(r))  # noqa: E731
        assert _wait(lambda: all(covered(r) > 3000 for r in rigs), 30)
        compared = [_check_offline(watch, r, served[r]) for r in rigs]
        assert sum(n > 2 * 1000 for n in compared) >= 25, compared  # (the rest: see above)

        # kill -9 of one member: its rigs move to the survivors, counted. The closed link
        # ends its token, not Zenoh's 10 s lease (the time itself, ~0.1 s, is measured
        # by `bench service --workers 2`; a loaded host took 2.3 s to deliver the first
        # estimate here, hence the rig's samples, not the estimates' arrival, for the 2 s)
        dead = [r for r in rigs if served[r] == "m2"]
        assert dead
        # (members that came up apart on a loaded host counted the rigs they took from
        # each other at the start: only what this kill causes is compared below)
        before = {n: m["handovers"]["in"] for n, m in watch.statuses_of(set(names)).items()}
        t_kill = time.monotonic()
        os.killpg(procs["m2"].pid, signal.SIGKILL)
        assert _wait(lambda: all(watch.services(r, t_kill) - {"m2"} for r in dead), 10)
        for r in dead:
            rows = watch.estimates(r)
            first = min((x for x in rows if x[1] != "m2" and x[0] > t_kill), key=lambda x: x[2])
            # within 2 s of the kill a survivor owns it and estimates it: its first sample
            # was published at most 2 s after the kill, in the rig's own time (samples at
            # 1 kHz, whatever the survivor's backlog, m2's or the test's receive lag)
            late = first[2] - watch.seq_at(r, t_kill)
            assert late < 2000, (r, late)
            assert first[0] - t_kill < 8.0, (r, first[0] - t_kill)  # (and it arrives here)
        survivors: dict[str, dict] = {}

        def taken() -> int:  # (every survivor's status counts its handovers since before)
            survivors.update(watch.statuses_of({"m0", "m1"}))
            return sum(m["handovers"]["in"] - before[n] for n, m in survivors.items())

        said = lambda: (before, _counts(survivors), _group_lines(tmp_path, {"m0", "m1"}))  # noqa: E731
        assert _wait(lambda: taken() >= len(dead), 20), said()
        assert taken() == len(dead), said()
        t0 = time.monotonic()
        time.sleep(1.5)
        for r in rigs:  # nobody twice, nobody never
            assert watch.services(r, t0) == {ownership.owner({"m0", "m1"}, r)}, r

        # a new member joins: it takes its share, counted, losing no more than the
        # restart (the messages in flight while the members saw it join)
        t_join = time.monotonic()
        procs["m3"] = stack.enter_context(_member("m3", router, tmp_path))
        stack.callback(_stop_together, procs["m3"], *rig_procs)  # (if a check fails)
        now_names = {"m0", "m1", "m3"}
        moved = [r for r in rigs if ownership.owner(now_names, r) == "m3"]
        assert moved
        assert _wait(lambda: all("m3" in watch.services(r, t_join) for r in moved), 60)
        after: dict[str, dict] = {}

        def handed() -> tuple[int, int]:  # (m3's handovers in, the others' out)
            after.update(watch.statuses_of(now_names))
            out = after["m0"]["handovers"]["out"] + after["m1"]["handovers"]["out"]
            return after["m3"]["handovers"]["in"], out

        said = lambda: (len(moved), _counts(after), _group_lines(tmp_path, now_names))  # noqa: E731
        assert _wait(lambda: min(handed()) >= len(moved), 20), said()
        assert handed() == (len(moved), len(moved)), said()
        t1 = time.monotonic()
        time.sleep(1.0)
        for r in rigs:
            assert watch.services(r, t1) == {ownership.owner(now_names, r)}, r
        for r in moved:
            rows = watch.estimates(r)
            old_end = max(x[2] + len(x[3]) for x in rows if x[1] != "m3")
            new_first = min(x[2] for x in rows if x[1] == "m3")
            assert new_first - old_end <= 4 * BATCH, (r, new_first - old_end)
            _check_offline(watch, r, "m3")  # a fresh stream from its first sample
        # the members drain and close their recordings side by side (the rigs stop too)
        _stop_together(procs["m0"], procs["m1"], procs["m3"], *rig_procs)
        for n in ("m0", "m1", "m3"):
            procs[n].communicate(timeout=60)
            assert procs[n].returncode == 0, n
    # the handover is in the new owner's Rerun log of that rig
    logs = {}
    for n in ("m0", "m1"):
        assert rrd.verify(tmp_path / f"{n}.rrd").returncode == 0
        for path, texts in rrd.texts(tmp_path / f"{n}.rrd", "TextLog:text").items():
            logs.setdefault(path, []).extend(texts)
    for r in dead:
        assert any("taken over from m2" in t for t in logs[f"/rig/{r}/log"]), r


def test_a_stopped_member_keeps_its_rigs_until_its_lease_expires(tmp_path):
    router = free_port()
    lease = tmp_path / "lease.json5"
    lease.write_text("{ transport: { link: { tx: { lease: 2000, keep_alive: 4 } } } }")
    cfg = ("--zenoh-config", str(lease))
    with contextlib.ExitStack() as stack:
        stack.enter_context(
            running(derivscope_cmd("router", "--listen", f"tcp/127.0.0.1:{router}", *cfg))
        )
        procs = {
            n: stack.enter_context(running(_member_cmd(n, router, tmp_path, *cfg)))
            for n in ("a", "b")
        }
        watch = Watch(router)
        stack.callback(watch.close)
        assert _wait(lambda: len(watch.members(1.0)) == 2, 60)
        rigs = [f"rig{i}" for i in range(8)]
        rig = stack.enter_context(running(_rig_cmd(router, 8, 0, 40)))
        stack.callback(_stop_together, rig, *procs.values())  # (at the end, all at once)
        assert _wait(lambda: all(watch.estimates(r) for r in rigs), 30)
        of_b = [r for r in rigs if ownership.owner({"a", "b"}, r) == "b"]
        assert of_b

        # slow, not gone: stopped for less than the lease, b keeps its rigs
        os.killpg(procs["b"].pid, signal.SIGSTOP)
        time.sleep(0.8)
        os.killpg(procs["b"].pid, signal.SIGCONT)
        t_back = time.monotonic()
        assert _wait(lambda: all("b" in watch.services(r, t_back) for r in of_b), 10)
        st = {m["name"]: m for m in watch.members()}
        assert st["a"]["handovers"]["in"] == 0 and st["b"]["handovers"]["out"] == 0
        assert all(watch.services(r, t_back) == {"b"} for r in of_b)

        # stopped past its lease: its token expires and a takes its rigs over
        t_stop = time.monotonic()
        os.killpg(procs["b"].pid, signal.SIGSTOP)
        try:
            assert _wait(lambda: all("a" in watch.services(r, t_stop) for r in of_b), 15)
            moved_after = max(
                min(x[0] for x in watch.estimates(r) if x[1] == "a" and x[0] > t_stop) for r in of_b
            )
            assert moved_after - t_stop < 2.0 + 6.0  # the lease, then the handover

            def taken() -> int:  # (the status is a snapshot at most 0.2 s old)
                st = {m["name"]: m for m in watch.members()}
                return st["a"]["handovers"]["in"] if "a" in st else -1

            assert _wait(lambda: taken() == len(of_b), 20), taken()
        finally:
            os.killpg(procs["b"].pid, signal.SIGCONT)


def test_serve_workers_starts_a_group_and_one_recording(tmp_path):
    port = free_port()
    run = tmp_path / "run.rrd"
    sup = derivscope_cmd(
        "serve",
        "--workers",
        "2",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--rrd",
        str(run),
        "--status-interval",
        "0",
    )
    with running(sup) as svc:
        session = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
        try:
            wait_connected(session, 10)

            def members():
                return status_client.query(session, "derivscope", 1.0)

            assert _wait(lambda: len(members()) == 2, 60)
            rigs = derivscope_cmd(  # (1 s of each: every sample once is the check)
                "rig", "--rigs", "6", "--duration", "1", "--connect", f"tcp/127.0.0.1:{port}"
            )
            with running(rigs) as rig:
                rig.communicate(timeout=60)
            assert _wait(lambda: sum(len(m["rigs"]) for m in members()) == 6, 20)
            # the status is a snapshot (at most 0.2 s old) and the last messages may still
            # be on their way when the rig exits: every sample, once, within seconds
            assert _wait(lambda: sum(m["samples_in"] for m in members()) == 6 * 1000, 20)
            got = members()
            assert sorted(m["name"] for m in got) == ["derivscope-0", "derivscope-1"]
            assert sum(m["samples_in"] for m in got) == 6 * 1000
        finally:
            session.close()
        svc.send_signal(signal.SIGTERM)
        _, err = svc.communicate(timeout=90)
        assert svc.returncode == 0, err
    files = sorted(tmp_path.glob("run.*.rrd"))
    assert [f.name for f in files] == ["run.derivscope-0.rrd", "run.derivscope-1.rrd"]
    ids = set()
    for f in files:
        assert rrd.verify(f).returncode == 0
        import rerun.chunk as rc

        ids |= {r.recording_id for r in rc.RrdReader(str(f)).recordings()}
    assert len(ids) == 1  # one recording, two files
    out = derivscope_main("view", str(run), "--save-blueprint", str(tmp_path / "d.rbl"))
    assert out.returncode == 0, out.stderr
    assert "opening 2 files as one recording" in out.stdout
    assert all(f"rig{i}" in out.stdout for i in range(6))
