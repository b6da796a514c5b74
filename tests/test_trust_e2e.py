"""Peers that lie or blunder, against a real `serve` and a real 1 kHz rig on loopback:
ghost member tokens never take a rig, offline rigs give their slots back, a tiny ``h``
is refused without costing memory; the good rig is estimated throughout."""

from __future__ import annotations

import json
import time

from plant import wire
from service.core import messages
from service.core.processes import rss_mb

from .procs import derivscope_cmd, running, wait_until
from .test_service_e2e import Client, _msg, _status_ok


def _rate(client: Client, rig: str, seconds: float) -> float:
    """Estimates messages of ``rig`` per s over the next ``seconds``."""
    with client.lock:
        before = len(client.estimates.get((rig, "backward"), []))
    time.sleep(seconds)
    with client.lock:
        return (len(client.estimates.get((rig, "backward"), [])) - before) / seconds


def _watch_positions(client: Client, rig: str):
    """Every position message ``rig`` publishes from now on (a list filled as they come),
    and the subscriber to undeclare."""
    positions: list[dict] = []
    watch = client.session.declare_subscriber(
        wire.position_key(rig), lambda s: positions.append(json.loads(s.payload.to_bytes()))
    )
    return positions, watch


def _samples_rate(client: Client, rig: str, seconds: float) -> float:
    """Samples of ``rig`` estimated per s over the next ``seconds`` (a busy service
    gathers input: fewer messages, the same samples)."""

    def count() -> int:
        with client.lock:
            return sum(len(m["velocity"]) for m in client.estimates.get((rig, "backward"), []))

    before = count()
    time.sleep(seconds)
    return (count() - before) / seconds


def _every_sample_once(estimates: list[dict]) -> None:
    """The estimates messages cover each sample from the first to the last exactly once."""
    spans = sorted((m["seq"], m["seq"] + len(m["velocity"])) for m in estimates)
    for (_, end), (start, _) in zip(spans, spans[1:], strict=False):
        assert start == end, f"samples {end} .. {start - 1} missing or twice"


def _same_as_the_library(positions: list[dict], estimates: list[dict]) -> None:
    """The service's backward estimates of every sample it estimated equal the library's
    on the positions the rig published (from the first sample seen on)."""
    import numpy as np

    import estimators

    pos = sorted(positions, key=lambda m: m["seq"])
    first = pos[0]["seq"]
    seq = np.concatenate([m["seq"] + np.arange(len(m["t"])) for m in pos])
    assert (np.diff(seq) == 1).all(), "the watcher missed positions"
    t = np.concatenate([m["t"] for m in pos])
    y = np.concatenate([m["y"] for m in pos])
    want = estimators.create("backward", pos[0]["h"]).update(y, t).velocity
    est = [m for m in estimates if m["seq"] >= first + 200]  # its window filled from here
    assert len(est) > 100
    for m in est:
        i = m["seq"] - first
        got = np.array(m["velocity"], dtype=float)
        np.testing.assert_allclose(got, want[i : i + len(got)], rtol=1e-12, atol=1e-15)


def test_ghosts_slots_and_a_tiny_h_leave_the_good_rig_alone(port):
    serve = derivscope_cmd(
        *("serve", "--listen", f"tcp/127.0.0.1:{port}", "--status-interval", "0"),
        *("--max-rigs", "4"),
    )
    rig = derivscope_cmd("rig", "--duration", "0", "--connect", f"tcp/127.0.0.1:{port}")
    with running(serve) as svc, running(rig):
        client = Client(port)
        live = client.session.liveliness()
        positions, watch = _watch_positions(client, "rig0")
        try:
            assert wait_until(lambda: _status_ok(client), 30)
            assert wait_until(lambda: _rate(client, "rig0", 0.5) > 80, 30)
            # 1. fifty member tokens with nothing behind them
            group = messages.status_key("x", "derivscope").rsplit("/member/", 1)[0]
            ghosts = [live.declare_token(f"{group}/member/ghost{i}") for i in range(50)]
            seen = lambda: client.status().get("unverified_members", {}).get("seen")  # noqa: E731
            assert wait_until(lambda: seen() == 50, 10), seen()  # each asked, none answered
            assert _rate(client, "rig0", 2.0) > 90  # 100 messages/s: none taken away
            st = client.status()
            assert st["members"] == ["derivscope"]
            assert st["unverified_members"]["seen"] == 50
            assert st["rigs"]["rig0"]["handovers"] == 0
            for g in ghosts:
                g.undeclare()
            # 2. three one-message rigs whose tokens go: their slots come back
            for name in ("a", "b", "c"):
                token = live.declare_token(wire.alive_key(name))
                client.put(name, json.dumps(_msg(name, 0)).encode())
                assert wait_until(lambda n=name: n in client.status()["rigs"], 10)
                token.undeclare()
            assert wait_until(
                lambda: all(client.status()["rigs"][n]["state"] == "offline" for n in "abc"), 10
            )
            for name in ("d", "e"):  # the table (4) is full: an offline rig gives way
                client.put(name, json.dumps(_msg(name, 0)).encode())
            assert wait_until(lambda: "e" in client.status()["rigs"], 10)
            st = client.status()
            assert {"d", "e"} <= set(st["rigs"]) and st["rejected"]["too_many_rigs"] == 0
            retired = [n for n in "abc" if st["rigs"][n].get("retired")]
            assert len(retired) == 2 and st["rigs"][retired[0]]["samples"] == 10
            # 3. a rig at h = 1 us: refused by its budget, no memory spent on it
            rss = rss_mb(svc.pid)
            for seq in range(0, 50, 10):
                client.put("tiny", json.dumps(_msg("tiny", seq, h=1e-6)).encode())
            assert wait_until(
                lambda: (
                    client.status()["rigs"].get("tiny", {}).get("rejected", {}).get("budget") == 5
                ),
                10,
            )
            assert _rate(client, "rig0", 1.0) > 90
            assert rss_mb(svc.pid) - rss < 50  # (a 5 s window at 1 us would be 916 MiB)
            # 4. a 100 MB message: refused as oversize and counted (Zenoh has reassembled
            # it before the callback; the service does not copy it)
            import zenoh

            block = zenoh.CongestionControl.BLOCK  # (else Zenoh drops it at the sender)
            client.session.put(
                wire.position_key("huge"), b"x" * (100 << 20), congestion_control=block
            )
            assert wait_until(
                lambda: client.status()["rigs"].get("huge", {}).get("rejected") == {"oversize": 1},
                20,
            )
        finally:
            watch.undeclare()
            client.close()
        svc.terminate()
        _, err = svc.communicate(timeout=30)
    # throughout, the good rig was estimated as the library estimates its samples
    _same_as_the_library(positions, client.estimates[("rig0", "backward")])
    assert "member token 'ghost" in err and "has no status behind it" in err
    assert "its slot goes to d" in err
    assert "per-rig budget" in err
    assert "[huge] oversize: payload of 104857600 bytes > cap 1048576" in err


WARM_SAMPLES = 3000  # a rig's samples served before an attack's memory is measured


def _served(client: Client, rig: str) -> int:
    """Samples of ``rig`` the service has served (0 before its status lists it)."""
    try:
        st = client.status(timeout=1.0)
    except AssertionError:  # (no reply yet)
        return 0
    return int(st.get("rigs", {}).get(rig, {}).get("samples", 0))


def _attacker(attack: str, endpoint: str, seconds: float) -> list[str]:
    """The attack bench's attacker (:mod:`service.bench.attacker`) in its own process,
    which imports it at once and attacks once a line reaches its stdin (so that its
    Python start is not part of the attack's window, nor of the test's time)."""
    import sys

    code = (
        "import sys; from service.bench.attacker import Attack, run; sys.stdin.readline(); "
        f"run(Attack({attack!r}), {endpoint!r}, {seconds!r})"
    )
    return [sys.executable, "-c", code]


def test_h_flipping_heavy_variants_and_a_flood_leave_the_good_rig_alone(port):
    """The attack bench's attackers, each in its own process for 3 s, one after the other
    against one real service and a real 1 kHz rig: the rig is estimated at its rate
    during each and as the library estimates it throughout."""
    import contextlib
    import subprocess

    endpoint = f"tcp/127.0.0.1:{port}"
    serve = derivscope_cmd("serve", "--listen", endpoint, "--status-interval", "0")
    rig = derivscope_cmd("rig", "--duration", "0", "--connect", endpoint)
    attacks = ("h_flip", "variant_heavy", "flood")
    with contextlib.ExitStack() as stack:
        svc = stack.enter_context(running(serve))
        stack.enter_context(running(rig))
        # (each attacker's process starts with the service and waits for its turn)
        peers = {
            a: stack.enter_context(running(_attacker(a, endpoint, 3.0), stdin=subprocess.PIPE))
            for a in attacks
        }
        client = Client(port)
        positions, watch = _watch_positions(client, "rig0")
        try:
            assert wait_until(lambda: _status_ok(client), 30)
            assert wait_until(lambda: _rate(client, "rig0", 0.5) > 80, 30)
            # the service warmed up before the first attack's RSS is taken: 3 s of the rig
            # (windows filled and recomputed, metrics taken, every kernel compiled), so an
            # attack's growth is its own, not the first seconds' of any stream
            assert wait_until(lambda: _served(client, "rig0") >= WARM_SAMPLES, 30)
            rates, rss = {}, {}
            for attack in attacks:
                before = rss_mb(svc.pid)
                peer = peers[attack]
                peer.stdin.write("go\n")
                peer.stdin.flush()
                time.sleep(0.5)
                rates[attack] = _samples_rate(client, "rig0", 2.0)
                assert peer.wait(timeout=60) == 0, peer.stderr.read()
                rss[attack] = rss_mb(svc.pid) - before
            assert wait_until(lambda: _samples_rate(client, "rig0", 0.5) > 900, 5)
            st = client.status()
        finally:
            watch.undeclare()
            client.close()
        svc.terminate()
        _, err = svc.communicate(timeout=30)
    # 1000 samples/s throughout (the flood's callbacks cost the service CPU: its latency
    # grows while the flood lasts, no sample is lost)
    assert rates["h_flip"] > 900 and rates["variant_heavy"] > 900, rates
    assert rates["flood"] > 500, rates
    _every_sample_once(client.estimates[("rig0", "backward")])
    _same_as_the_library(positions, client.estimates[("rig0", "backward")])
    assert st["rigs"]["rig0"]["rejected"] == {}
    # h flipping between 1 us and 2 us: refused by the budget, nothing rebuilt or kept
    assert st["rigs"]["flip"]["rejected"]["budget"] > 0 and rss["h_flip"] < 50
    # four variants of a million-sample window: each refused by its cost on these rigs
    assert st["variants_refused"] == 4 and rss["variant_heavy"] < 50, st["variants_refused"]
    assert not [m for m in st["methods"] if m.startswith("heavy")]
    # the flood: shed first, counted against the flooder, the others keep every sample
    assert st["rigs"]["flood"]["rejected"]["overload"] > 0 and rss["flood"] < 100
    assert "[flood] overload:" in err and "over its" in err
