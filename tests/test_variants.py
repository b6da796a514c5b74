"""Method variants added and removed while a rig streams (real processes)."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
import zenoh

import estimators
from service.cli import build_parser
from service.commands.sources import make_source
from service.core import messages
from service.core.zenoh_session import make_config

from . import rrd
from .procs import derivscope_cmd, derivscope_main, running, wait_until


def _smoothed_difference(taps: int = 40) -> tuple[float, ...]:
    """Taps of a Hann-weighted difference, exact on ramps (``sum w = 0``, ``sum i w = -1``)."""
    w = np.diff(np.hanning(taps + 1))
    return tuple(float(x) for x in w / -np.sum(np.arange(taps) * w))


FIR_TAPS = _smoothed_difference()


class Tap:
    """The estimates messages of rig0, as they arrive."""

    def __init__(self, listen: str) -> None:
        self.session = zenoh.open(make_config(None, [listen]))
        self.lock = threading.Lock()
        self.est: list[dict] = []
        self.subs = [self.session.declare_subscriber(messages.estimates_key("rig0"), self._on_est)]

    def _on_est(self, s) -> None:
        with self.lock:
            self.est.append(json.loads(s.payload.to_bytes()))

    def has_sample(self, seq: int) -> bool:
        """Whether the estimates of sample ``seq`` came in."""
        with self.lock:
            return any(m["seq"] <= seq < m["seq"] + len(m["t"]) for m in self.est)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _variant(listen: str, *args: str) -> subprocess.CompletedProcess:
    """`derivscope variant ARGS` run in this process (:func:`~.procs.derivscope_main`)."""
    return derivscope_main("variant", *args, "--connect", listen)


STREAM = 8  # s of the rig while a variant is added, listed and removed (in about 2 s)


def test_a_variant_added_and_removed_while_a_rig_streams(tmp_path, port):
    listen = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "v.rrd"
    serve = derivscope_cmd(
        "serve", "--listen", listen, "--rrd", str(out), "--methods", "backward", "three_point"
    )
    rig = derivscope_cmd("rig", "--duration", str(STREAM), "--connect", listen)
    n = STREAM * 1000
    with running(serve) as svc:
        tap = Tap(listen)
        try:
            with running(rig) as pub:
                assert wait_until(lambda: len(tap.est) > 100, 30)
                add = _variant(listen, "add", "bw5", "backward", "H=0.005")
                assert add.returncode == 0, add.stderr
                assert "bw5 = backward {'H': 0.005}" in add.stdout
                listed = _variant(listen, "list")
                assert "backward, three_point, bw5 = backward" in listed.stdout
                gone = _variant(listen, "remove", "bw5")
                assert gone.returncode == 0 and "bw5" not in gone.stdout
                for args, why in (
                    (("add", "x", "nosuch"), "unknown method 'nosuch'"),
                    (("add", "y", "backward", "H=-1"), "method 'y': H out of range"),
                    (("add", "three_point", "kalman"), "method 'three_point' is configured twice"),
                    (("remove", "backward"), "'backward' is a configured method"),
                    (("remove", "bw5"), "no variant named 'bw5'"),
                ):
                    bad = _variant(listen, *args)
                    assert bad.returncode == 1 and why in bad.stderr, (args, bad.stderr)
                _, err = pub.communicate(timeout=60)
                assert pub.returncode == 0, err
            # (the rig waited for its last sample's estimates: on their way here)
            assert wait_until(lambda: tap.has_sample(n - 1), 10)
        finally:
            tap.close()
        svc.send_signal(signal.SIGTERM)
        _, err = svc.communicate(timeout=60)
    assert "variant add bw5" in err and "variant remove bw5" in err
    with tap.lock:
        est = list(tap.est)
    # the rig's samples, offline: the same source the command line built
    src = make_source(build_parser().parse_args(["rig", "--duration", str(STREAM)]))
    y = src.read(src.total)[0].y
    # (while the routes to a new publisher settle, its first messages may not all reach the
    # tap (one of the first ten went missing twice on a loaded host): from the 50th on, before
    # the variant comes, every sample once; a busy worker merges a rig's messages of one
    # pass into one segment, so messages may cover more than the rig's 10 samples)
    spans = sorted((m["seq"], m["seq"] + len(m["t"])) for m in est)
    start = spans[50][0]
    covered = [k for a, b in spans if a >= start for k in range(a, b)]
    assert covered == list(range(start, n))
    # the configured methods' streams are untouched: the offline computation throughout
    for name in ("backward", "three_point"):
        v = np.full(len(y), np.nan)
        for m in est:
            v[m["seq"] : m["seq"] + len(m["t"])] = np.array(m["methods"][name]["velocity"], float)
        want = estimators.differentiate(y, 1e-3, name).velocity
        np.testing.assert_allclose(
            v[start:], want[start:], rtol=0, atol=1e-12 * np.nanmax(np.abs(want))
        )
    # the variant from its first sample on: a fresh estimator, the offline computation
    with_v = [m for m in est if "bw5" in m["methods"]]
    assert with_v, "the variant was never published"
    first = min(m["seq"] for m in with_v)
    last = max(m["seq"] + len(m["t"]) for m in with_v)
    assert 0 < first and last < n  # added and removed mid-stream
    got = np.full(last - first, np.nan)
    for m in with_v:
        got[m["seq"] - first : m["seq"] - first + len(m["t"])] = np.array(
            m["methods"]["bw5"]["velocity"], float
        )
    want = estimators.differentiate(y[first:last], 1e-3, "backward", H=0.005).velocity
    assert np.isnan(got[:5]).all()  # its warm-up shows
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.nanmax(np.abs(want)))
    # recorded like any method (a series of the velocity view), the recording verified
    assert rrd.verify(out).returncode == 0
    data = rrd.scalars(out)
    assert any(k.startswith("/rig/rig0/velocity") and k.endswith("bw5") for k in data), sorted(data)


def test_a_delayed_variant_is_published_with_its_delay_and_recorded_at_its_time(tmp_path, port):
    listen = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "late.rrd"
    serve = derivscope_cmd("serve", "--listen", listen, "--rrd", str(out), "--methods", "backward")
    rig = derivscope_cmd("rig", "--duration", "4", "--connect", listen)
    with running(serve) as svc:
        tap = Tap(listen)
        try:
            with running(rig) as pub:
                assert wait_until(lambda: len(tap.est) > 50, 30)
                add = _variant(listen, "add", "ks", "kalman_smoother", "lag=0.02", "q=1e3")
                assert add.returncode == 0, add.stderr
                taps = f"weights=[{', '.join(repr(x) for x in FIR_TAPS)}]"  # fitted-like
                add = _variant(listen, "add", "wf", "wiener_fir", "lag=0.01", taps, "fit_h=1e-3")
                assert add.returncode == 0, add.stderr
                assert "wf = wiener_fir {'lag': 0.01, 'weights': '<40 values>'" in add.stdout
                _, err = pub.communicate(timeout=60)
                assert pub.returncode == 0, err
            assert wait_until(lambda: tap.has_sample(4000 - 1), 10)  # (as above)
        finally:
            tap.close()
        svc.send_signal(signal.SIGTERM)
        svc.communicate(timeout=60)
    src = make_source(build_parser().parse_args(["rig", "--duration", "4"]))
    b = src.read(src.total)[0]
    with tap.lock:
        late = [m for m in tap.est if "ks" in m["methods"]]
    assert late and all(m["methods"]["ks"]["delay"] == 0.02 for m in late)
    assert all("delay" not in m["methods"]["backward"] for m in tap.est)
    first = min(m["seq"] for m in late)
    last = max(m["seq"] + len(m["t"]) for m in late)
    got = np.full(last - first, np.nan)
    for m in late:
        got[m["seq"] - first : m["seq"] - first + len(m["t"])] = np.array(
            m["methods"]["ks"]["velocity"], float
        )
    want = estimators.differentiate(b.y[first:last], 1e-3, "kalman_smoother", lag=0.02, q=1e3)
    np.testing.assert_allclose(got, want.velocity, rtol=0, atol=1e-12)
    # recorded at the time each estimate is of: 20 samples before it was made
    assert rrd.verify(out).returncode == 0
    t, v = rrd.scalars(out)["/rig/rig0/velocity/ks"]
    assert t[0] == pytest.approx(b.t[first], abs=1e-9)  # (its first 20 are warm-up)
    k = np.rint(t / 1e-3).astype(int)
    np.testing.assert_allclose(v, want.velocity[k - first + 20], rtol=0, atol=1e-12)
    # the fitted FIR: its taps over the wire, 10 samples late, its other derivative none
    with tap.lock:
        fir = [m for m in tap.est if "wf" in m["methods"]]
    assert fir and all(m["methods"]["wf"]["delay"] == 0.01 for m in fir)
    first = min(m["seq"] for m in fir)
    got = np.concatenate([np.array(m["methods"]["wf"]["velocity"], float) for m in fir])
    acc = np.concatenate([np.array(m["methods"]["wf"]["acceleration"], float) for m in fir])
    seqs = np.concatenate([m["seq"] + np.arange(len(m["t"])) for m in fir])
    want = estimators.differentiate(b.y[first:], 1e-3, "wiener_fir", lag=0.01, weights=FIR_TAPS)
    ok = seqs - first >= 39  # after its window filled
    np.testing.assert_allclose(got[ok], want.velocity[seqs[ok] - first], rtol=0, atol=1e-9)
    assert np.isnan(acc).all()


def test_a_request_asked_again_is_applied_once_and_answered_the_same(port):
    """The command asks a member that did not answer again with the same request id (its
    answer may have been lost): the member applies it once and repeats its answer; a
    new id is a new request (refused: the name is taken)."""
    from service.core.config import load
    from service.live.service import Service
    from service.live.variants import ask

    svc_session = zenoh.open(make_config([f"tcp/127.0.0.1:{port}"]))
    client = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
    svc = Service(load(methods=["backward"]), svc_session, log=lambda m: None).start()
    try:
        add = {"op": "add", "name": "bw5", "method": "backward", "params": {"H": 0.005}}
        first = ask(client, messages.DEFAULT_GROUP, {**add, "id": "r1"}, 5.0)
        again = ask(client, messages.DEFAULT_GROUP, {**add, "id": "r1"}, 5.0)
        assert [a["ok"] for a in first] == [True] and [a["ok"] for a in again] == [True]
        assert [m["name"] for m in again[0]["methods"]] == ["backward", "bw5"]
        other = ask(client, messages.DEFAULT_GROUP, {**add, "id": "r2"}, 5.0)
        assert [a["ok"] for a in other] == [False]
        assert "configured twice" in other[0]["error"]
        bad = {"op": "remove", "name": "nosuch", "id": "r3"}
        refusals = [ask(client, messages.DEFAULT_GROUP, bad, 5.0)[0] for _ in range(2)]
        assert [a["error"] for a in refusals] == ["no variant named 'nosuch'"] * 2
    finally:
        svc.stop()
        client.close()
        svc_session.close()


def test_a_variant_reaches_every_member_of_a_group_and_every_rig(port):
    """`serve --workers 2`: the request goes to both members (each answers for itself,
    none consolidated away; one the first query missed is asked again on its own key),
    and every rig's estimates carry the variant, whichever member serves it (rig0 and
    rig2 are derivscope-0's, rig1 and rig3 derivscope-1's); removed the same way."""
    from service.core.ownership import owner

    members = frozenset({"derivscope-0", "derivscope-1"})
    assert {owner(members, f"rig{i}") for i in range(4)} == members  # both serve some
    listen = f"tcp/127.0.0.1:{port}"
    serve = derivscope_cmd(
        "serve",
        "--workers",
        "2",
        "--listen",
        listen,
        "--methods",
        "backward",
        "--status-interval",
        "0",
    )
    rigs = derivscope_cmd("rig", "--rigs", "4", "--duration", "30", "--connect", listen)
    with running(serve) as svc:
        session = zenoh.open(make_config(None, [listen]))
        lock, seen, served = threading.Lock(), {}, {}

        def on_est(s) -> None:
            msg = json.loads(s.payload.to_bytes())
            with lock:
                seen.setdefault(msg["rig"], []).append((msg["seq"], set(msg["methods"])))
                served[msg["rig"]] = msg["service"]

        sub = session.declare_subscriber("derivscope/rig/*/estimates", on_est)
        try:
            with running(rigs) as pub:
                # both members up and serving their own rigs (one that started first
                # serves all four until the other joins: then it alone would answer)
                owners = {f"rig{i}": owner(members, f"rig{i}") for i in range(4)}

                def each_rig_by_its_owner() -> bool:
                    with lock:
                        return served == owners

                assert wait_until(each_rig_by_its_owner, 60), (served, owners)
                add = _variant(listen, "add", "bw5", "backward", "H=0.005")
                assert add.returncode == 0, add.stderr
                lines = sorted(add.stdout.splitlines())
                assert [line.split(":")[0] for line in lines] == sorted(members), lines
                assert all("bw5 = backward {'H': 0.005}" in line for line in lines), lines

                def every_rig_has(name: str, present: bool) -> bool:
                    with lock:
                        return all((name in ms[-1][1]) == present for ms in seen.values() if ms)

                assert wait_until(lambda: every_rig_has("bw5", True), 20)
                gone = _variant(listen, "remove", "bw5")
                assert gone.returncode == 0 and len(gone.stdout.splitlines()) == 2, gone
                assert wait_until(lambda: every_rig_has("bw5", False), 20)
                pub.send_signal(signal.SIGTERM)
                pub.communicate(timeout=60)
        finally:
            sub.undeclare()
            session.close()
        svc.send_signal(signal.SIGTERM)
        _, err = svc.communicate(timeout=90)
        assert svc.returncode == 0, err


def test_a_member_the_first_query_missed_is_asked_again_on_its_own_key(port):
    """Two members present by their tokens; one ignores the group-wide query (as one
    whose route a fresh session did not know yet), the other answers it: the asker
    asks the silent one again on its own key and has both answers."""
    from service.core.ownership import member_key
    from service.core.zenoh_session import ask_members

    group = "g"
    members = zenoh.open(make_config([f"tcp/127.0.0.1:{port}"]))
    client = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
    asked: dict[str, list[str]] = {"a": [], "b": []}

    def queryable(name: str):
        def on_query(q) -> None:
            asked[name].append(str(q.key_expr))
            if name == "b" and len(asked["b"]) == 1:
                return  # the first query goes unanswered
            q.reply(messages.variants_key(name, group), json.dumps({"member": name}).encode())

        return on_query

    held = []
    try:
        for name in ("a", "b"):
            held.append(members.liveliness().declare_token(member_key(group, name)))
            held.append(
                members.declare_queryable(messages.variants_key(name, group), queryable(name))
            )
        time.sleep(0.5)
        every = messages.group_variants_keys(group)
        got = ask_members(
            client, group, every, lambda n: messages.variants_key(n, group), "member", 3.0
        )
        assert [a["member"] for a in got] == ["a", "b"]
        assert asked["a"] == [every] and asked["b"] == [every, messages.variants_key("b", group)]
    finally:
        for h in held:
            h.undeclare()
        client.close()
        members.close()
