"""The hostile or careless peer of `derivscope bench attack`, in its own process:
``python -m service.bench.attacker ATTACK ENDPOINT SECONDS`` runs one attack against the
service at ``ENDPOINT`` (a Zenoh locator) for ``SECONDS`` s, then leaves. Each attack is
what the bench's docstring names; nothing here is used by the product itself."""

from __future__ import annotations

import json
import sys
import time
from enum import StrEnum

import numpy as np

from plant import wire

from ..core import messages, zenoh_session
from ..core.ownership import member_key


class Attack(StrEnum):
    GHOST_MEMBERS = "ghost_members"  # 50 member tokens with nothing behind them
    TINY_H = "tiny_h"  # rigs at h = 1 us (a 5 s window would be 5e6 samples each)
    H_FLIP = "h_flip"  # one rig alternating h between 1 us and 2 us, 10 messages/s
    SLOT_FILL = "slot_fill"  # 80 one-message rigs whose tokens go, then a late one
    VARIANT_HEAVY = "variant_heavy"  # variants with a million-sample algebraic window
    FLOOD = "flood"  # one-sample messages on its own key, as fast as it can
    # (secured deployment, as a viewer identity) fake estimates and ghost member tokens
    FORGED_ESTIMATES = "forged_estimates"


def _message(rig: str, seq: int, h: float, n: int) -> bytes:
    t = ((seq + np.arange(n)) * h).tolist()
    return json.dumps(
        {"schema": wire.POSITION_SCHEMA, "rig": rig, "seq": seq, "h": h, "t": t, "y": [0.01] * n}
    ).encode()


def run(attack: Attack, endpoint: str, seconds: float, group: str = "derivscope") -> None:
    """``endpoint``: a Zenoh locator, or the attacker's own config file (``*.json5``)."""
    if endpoint.endswith(".json5"):
        conf = zenoh_session.make_config(None, None, endpoint)
    else:
        conf = zenoh_session.make_config(None, [endpoint])
    session = zenoh_session.open_session(conf)
    zenoh_session.wait_connected(session, 5.0)
    live = session.liveliness()
    end = time.monotonic() + seconds
    held = []
    try:
        if attack is Attack.GHOST_MEMBERS:
            held = [live.declare_token(member_key(group, f"ghost{i}")) for i in range(50)]
            time.sleep(max(0.0, end - time.monotonic()))
        elif attack is Attack.TINY_H:
            seq = 0
            while time.monotonic() < end:
                for i in range(5):
                    session.put(wire.position_key(f"tiny{i}"), _message(f"tiny{i}", seq, 1e-6, 10))
                seq += 10
                time.sleep(0.2)
        elif attack is Attack.H_FLIP:
            seq, k = 0, 0
            while time.monotonic() < end:
                h = 1e-6 if k % 2 == 0 else 2e-6
                session.put(wire.position_key("flip"), _message("flip", seq, h, 10))
                seq, k = seq + 10, k + 1
                time.sleep(0.1)
        elif attack is Attack.SLOT_FILL:
            for i in range(80):
                name = f"slot{i}"
                token = live.declare_token(wire.alive_key(name))
                session.put(wire.position_key(name), _message(name, 0, 1e-3, 10))
                time.sleep(0.01)
                token.undeclare()
            time.sleep(1.0)
            while time.monotonic() < end:  # a newcomer, once the old ones are offline
                session.put(wire.position_key("late"), _message("late", 0, 1e-3, 10))
                time.sleep(0.5)
        elif attack is Attack.VARIANT_HEAVY:
            for i in range(4):
                req = {
                    "op": "add",
                    "name": f"heavy{i}",
                    "method": "algebraic",
                    "params": {"T_samples": 1_000_000},
                }
                zenoh_session.ask_members(
                    session,
                    group,
                    messages.group_variants_keys(group),
                    lambda name: messages.variants_key(name, group),
                    "member",
                    5.0,
                    json.dumps({**req, "id": f"heavy{i}"}).encode(),
                )
            time.sleep(max(0.0, end - time.monotonic()))
        elif attack is Attack.FORGED_ESTIMATES:
            held = [live.declare_token(member_key(group, f"ghost{i}")) for i in range(50)]
            forged = {"schema": messages.ESTIMATES_SCHEMA, "rig": "rig0", "service": "forger"}
            seq = 0
            while time.monotonic() < end:
                msg = {**forged, "seq": seq, "t": [0.0], "methods": {}}
                session.put(messages.estimates_key("rig0"), json.dumps(msg).encode())
                seq += 1
                time.sleep(0.01)
        elif attack is Attack.FLOOD:
            pub = session.declare_publisher(wire.position_key("flood"))
            seq = 0
            while time.monotonic() < end:
                for _ in range(1000):
                    pub.put(_message("flood", seq, 1e-3, 1))
                    seq += 1
            pub.undeclare()
    finally:
        for token in held:
            token.undeclare()
        session.close()


if __name__ == "__main__":
    run(Attack(sys.argv[1]), sys.argv[2], float(sys.argv[3]))
    sys.exit(0)
