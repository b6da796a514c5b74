"""Rigs that go away are marked offline; a new run of the same rig starts afresh."""

from __future__ import annotations

import time

import zenoh

from plant.publisher import publish
from plant.sources import ReferenceSource
from service.config import load
from service.live.service import Service
from service.live.zenoh_session import make_config


def _wait(pred, timeout=20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_offline_then_a_new_run(port):
    logs: list[str] = []
    cfg = load(methods=["backward"])
    svc_session = zenoh.open(make_config([f"tcp/127.0.0.1:{port}"]))
    rig_session = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
    svc = Service(cfg, svc_session, None, log=logs.append).start()
    try:
        rig = lambda: svc.status()["rigs"].get("rig0", {})  # noqa: E731
        publish(ReferenceSource(duration=0.2), rig_session, speed=0, wait=10, log=logs.append)
        assert _wait(lambda: rig().get("samples") == 200)
        # publish() undeclared the rig's liveliness token on return
        assert _wait(lambda: rig().get("state") == "offline"), logs
        assert any("offline" in m for m in logs)
        publish(ReferenceSource(duration=0.3), rig_session, speed=0, wait=10, log=logs.append)
        assert _wait(lambda: rig().get("next_seq") == 300)  # seq 0 again: accepted, a new run
        st = svc.status()
        assert st["rejected"]["duplicate"] == 0 and st["samples_in"] == 500
        assert any("back online" in m or "a new run" in m for m in logs)
    finally:
        svc.stop()
        rig_session.close()
        svc_session.close()
