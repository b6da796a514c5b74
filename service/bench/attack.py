"""`derivscope bench attack`: a real `serve` with a good rig at 1 kHz, and one attack at a
time from a separate process (:mod:`.attacker`) for ``seconds`` s.

Per attack, one row: ``good_rig_samples_kept`` (the fraction of the good rig's samples
published during the attack that the service estimated), ``rss_growth_mb`` (the serve
process group's resident memory after the attack less before), ``refused`` (how the
service counted the attack: its rejection counters' growth, the member tokens that never
answered, the rigs whose slot went to another), ``recovered_s`` (from the attack's end
until the good rig's estimates are again within 50 samples of its newest position).
Targets: kept >= 0.99, growth <= 100 MB, recovered <= 2 s. ``forged_estimates`` runs in
the secured deployment (``security init``: the service a member, the good rig and the
bench's observer identities of their own, the attacker a viewer's): it puts fake
estimates of the good rig and declares 50 ghost member tokens; ``forged_seen`` counts the
fakes that reached the observer and ``members`` the group the service saw (targets: 0
and the service alone).
"""

from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import zenoh

from plant import wire

from ..core import messages, zenoh_session
from ..core.processes import rss_mb, running
from .attacker import Attack
from .launch import derivscope, logged
from .report import Column, Format, render

GOOD = "rig0"
LAG_OK = 50  # samples: the good rig is "back to normal" when its estimates are this close
TARGETS = {"good_rig_samples_kept": 0.99, "rss_growth_mb": 100.0, "recovered_s": 2.0}
SETTLE = 3.0  # s of the good rig before the attack (its baseline)

COLUMNS = [
    Column("attack", "attack"),
    Column("good rig kept", "good_rig_samples_kept", ".4f"),
    Column("RSS growth (MB)", "rss_growth_mb", ".1f"),
    Column("recovered (s)", "recovered_s", ".2f"),
    Column("refused", lambda r: _refused_text(r.get("refused")) or r.get("skipped", "-")),
    Column("forged seen", "forged_seen"),
    Column("members", lambda r: " ".join(r["members"]) if r.get("members") else None),
]


def _refused_text(refused: dict | None) -> str:
    if not refused:
        return ""
    return ", ".join(f"{k} {v}" for k, v in sorted(refused.items()))


class Observer:
    """The bench's own session: the good rig's positions and estimates, by seq."""

    def __init__(self, endpoint: str, config: Path | None = None, timeout: float = 30.0) -> None:
        conf = zenoh_session.make_config(None, None if config else [endpoint], config)
        # a client (the secured deployment's viewer) cannot open before its member listens
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.session = zenoh_session.open_session(conf)
                break
            except ValueError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.forged = 0  # estimates messages that did not come from the service
        self.lock = threading.Lock()
        self.published: dict[int, float] = {}  # first seq of a message -> arrival (s)
        self.estimated: dict[int, float] = {}  # sample seq -> arrival of its estimate (s)
        self.newest_pos = -1
        self.newest_est = -1
        self.subs = [
            self.session.declare_subscriber(wire.position_key(GOOD), self._on_position),
            self.session.declare_subscriber(messages.estimates_key(GOOD), self._on_estimates),
        ]

    def _on_position(self, s: zenoh.Sample) -> None:
        m = json.loads(s.payload.to_bytes())
        with self.lock:
            for k in range(len(m["t"])):
                self.published[m["seq"] + k] = time.monotonic()
            self.newest_pos = max(self.newest_pos, m["seq"] + len(m["t"]) - 1)

    def _on_estimates(self, s: zenoh.Sample) -> None:
        m = json.loads(s.payload.to_bytes())
        with self.lock:
            if m.get("service") != "derivscope":
                self.forged += 1
                return
            for k in range(len(m["t"])):
                self.estimated[m["seq"] + k] = time.monotonic()
            self.newest_est = max(self.newest_est, m["seq"] + len(m["t"]) - 1)

    def window(self, start: float, end: float) -> float:
        """The fraction of the positions that arrived in ``[start, end)`` estimated."""
        with self.lock:
            seqs = [q for q, t in self.published.items() if start <= t < end]
            if not seqs:
                return float("nan")
            return sum(1 for q in seqs if q in self.estimated) / len(seqs)

    def lag(self) -> int:
        """Samples between the newest position and the newest estimate."""
        with self.lock:
            return self.newest_pos - self.newest_est

    def status(self, name: str = "derivscope") -> dict:
        for reply in self.session.get(messages.status_key(name), timeout=5.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return {}

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _counted(before: dict, after: dict) -> dict:
    """How the service counted the attack: the growth of its counters."""
    grown = Counter(after.get("rejected", {})) - Counter(before.get("rejected", {}))
    out = {k: v for k, v in grown.items() if v}
    variants = after.get("variants_refused", 0) - before.get("variants_refused", 0)
    if variants:
        out["variants_refused"] = variants
    ghosts = (after.get("unverified_members") or {}).get("seen", 0)
    if ghosts:
        out["unverified_members"] = ghosts
    retired = sum(1 for r in after.get("rigs", {}).values() if r.get("retired"))
    if retired:
        out["slots_given_back"] = retired
    if "late" in after.get("rigs", {}):
        out["late_rig_served"] = after["rigs"]["late"].get("samples", 0) > 0
    return out


def one(attack: str, seconds: float, port: int, out: Path) -> dict:
    """One attack against a fresh service and good rig; its row."""
    endpoint = f"tcp/127.0.0.1:{port}"
    secured = attack == Attack.FORGED_ESTIMATES
    if secured:  # every process an identity of its own, the attacker a viewer
        from ..core import security

        lab = out / "lab"
        ids = security.Identities((GOOD,), ("derivscope",), ("observer", "attacker"))
        security.init(lab, ids, port=port)
        confs = {k: ("--zenoh-config", str(lab / f"{k}.json5")) for k in ("derivscope", GOOD)}
        serve_net, rig_net = confs["derivscope"], confs[GOOD]
        peer_at, observer_conf = str(lab / "attacker.json5"), lab / "observer.json5"
    else:
        serve_net, rig_net = ("--listen", endpoint), ("--connect", endpoint)
        peer_at, observer_conf = endpoint, None
    serve = derivscope(
        *("serve", *serve_net, "--status-interval", "0", "--name", "derivscope"),
        *("--rrd", str(out / f"serve-{attack}.rrd")),
    )
    rig = derivscope("rig", "--duration", "0", *rig_net, "--rig-id", GOOD)
    with logged(serve, out, f"serve-{attack}") as svc:
        obs = Observer(endpoint, observer_conf)
        try:
            zenoh_session.wait_connected(obs.session, 10.0)
            with logged(rig, out, f"rig-{attack}"):
                deadline = time.monotonic() + 30
                while obs.lag() < 0 or not obs.estimated:
                    if time.monotonic() > deadline:
                        raise RuntimeError("the good rig was never estimated")
                    time.sleep(0.1)
                time.sleep(SETTLE)
                before, rss0 = obs.status(), rss_mb(svc.pid)
                start = time.monotonic()
                cmd = [sys.executable, "-m", "service.bench.attacker", attack, peer_at]
                with running([*cmd, str(seconds)]) as peer:
                    peer.wait(timeout=seconds + 60)
                end = time.monotonic()
                recovered = _recovered(obs, end)
                time.sleep(1.0)
                after, rss1 = obs.status(), rss_mb(svc.pid)
                kept = obs.window(start, end)
                forged = obs.forged
        finally:
            obs.close()
    row = {
        "attack": attack,
        "seconds": seconds,
        "good_rig_samples_kept": kept,
        "rss_growth_mb": rss1 - rss0,
        "refused": _counted(before, after),
        "recovered_s": recovered,
    }
    if secured:
        row |= {"forged_seen": forged, "members": after.get("members")}
    return row


def _recovered(obs: Observer, end: float, limit: float = 30.0) -> float:
    """Seconds from ``end`` until the good rig's estimates are within :data:`LAG_OK`."""
    while time.monotonic() - end < limit:
        if 0 <= obs.lag() <= LAG_OK:
            return time.monotonic() - end
        time.sleep(0.02)
    return float("inf")


def run(attacks: list[str], seconds: float, port: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, attack in enumerate(attacks):
            rows.append(one(attack, seconds, port + i, Path(tmp)))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def target(rows: list[dict]) -> dict:
    """Whether every measured attack met the targets (skipped ones are not met)."""
    met = all(
        "skipped" not in r
        and r["good_rig_samples_kept"] >= TARGETS["good_rig_samples_kept"]
        and r["rss_growth_mb"] <= TARGETS["rss_growth_mb"]
        and r["recovered_s"] <= TARGETS["recovered_s"]
        and r.get("forged_seen", 0) == 0
        and r.get("members", ["derivscope"]) == ["derivscope"]
        for r in rows
    )
    return {"met": met, "skipped": [r["attack"] for r in rows if "skipped" in r]}


def report(rows: list[dict], fmt: Format) -> str:
    return render(rows, COLUMNS, fmt)
