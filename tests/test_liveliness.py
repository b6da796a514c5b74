"""Rigs that go away are marked offline; a new run of the same rig starts afresh."""

from __future__ import annotations

import time

import pytest
import zenoh

from plant.publisher import publish
from plant.sources import ReferenceSource
from service.core.config import load
from service.core.kinds import ItemKind
from service.core.zenoh_session import make_config
from service.live.intake import Item
from service.live.service import Service
from service.live.serving import RigServing

from .procs import wait_until


def _wait(pred, timeout=20.0) -> bool:
    return wait_until(pred, timeout)


def test_offline_then_a_new_run(port):
    logs: list[str] = []
    cfg = load(methods=["backward"])
    svc_session = zenoh.open(make_config([f"tcp/127.0.0.1:{port}"]))
    rig_session = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
    svc = Service(cfg, svc_session, log=logs.append).start()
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


def test_a_silent_rig_goes_stale_then_offline_and_resumes_as_a_gap(port):
    """A hung rig keeps its token for Zenoh's whole lease: silence marks it first."""
    from plant import wire

    cfg = load(stale_after=0.3, offline_after=0.8)
    endpoint = f"tcp/127.0.0.1:{port}"
    logs: list[str] = []
    svc_session = zenoh.open(make_config([endpoint]))
    client = zenoh.open(make_config(None, [endpoint]))
    try:
        svc = Service(cfg, svc_session, log=logs.append).start()
        pub = client.declare_publisher(wire.position_key("rig0"))
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        batches = [bs[0] for bs in ReferenceSource(duration=1.0).batches(10)]
        for b in batches[:20]:
            pub.put(wire.encode_position(b))
        assert svc.wait_for(20, 10)
        states = []
        for _ in range(15):  # 1.5 s of silence
            time.sleep(0.1)
            states.append(svc.status()["rigs"].get("rig0", {}).get("state"))
        assert "stale" in states and states[-1] == "offline"
        pub.put(wire.encode_position(batches[30]))  # resumes further on: a gap
        assert svc.wait_for(21, 10)
        time.sleep(0.3)
        st = svc.status()["rigs"]["rig0"]
        assert st["state"] == "online" and st["rejected"] == {"gap": 1}
        assert st["first_seq"] == 0 and st["next_seq"] == batches[30].seq + 10
        pub.put(wire.encode_position(batches[0]))  # ... and now its seq goes back: a duplicate
        assert svc.wait_for(22, 10)
        svc.stop()
    finally:
        client.close()
        svc_session.close()
    assert any("stale: no data" in m for m in logs) and any("active again" in m for m in logs)


@pytest.mark.parametrize(
    ("step", "method"),
    [("silence check", "check_silence"), ("member change", "reconcile_members")],
)
def test_an_error_in_a_step_of_the_worker_is_counted_and_serving_goes_on(
    port, monkeypatch, step, method
):
    """A bug in the status snapshot, and a race in a member change, each once killed
    the worker (the service then hung, its callbacks blocked on the full queue)."""

    def broken(self, *args):
        raise RuntimeError(f"{step} bug")

    monkeypatch.setattr(RigServing, method, broken)
    logs: list[str] = []
    svc_session = zenoh.open(make_config([f"tcp/127.0.0.1:{port}"]))
    rig_session = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
    svc = Service(load(methods=["backward"]), svc_session, log=logs.append).start()

    def member_change() -> None:  # (what a member's token coming or going queues)
        svc.intake.put(Item(ItemKind.MEMBERS, "derivscope/service/x", b"", time.monotonic()))

    try:
        member_change()
        publish(ReferenceSource(duration=0.5), rig_session, speed=0, wait=10, log=logs.append)
        assert _wait(lambda: svc.counts["samples_in"] == 500), logs
        member_change()
        assert _wait(lambda: svc.counts["internal_errors"] > 1)
        # after the errors began, the worker still serves: a new run, estimated
        publish(ReferenceSource(duration=0.5), rig_session, speed=0, wait=10, log=logs.append)
        assert _wait(lambda: svc.counts["samples_in"] == 1000), logs
        said = [m for m in logs if f"internal error in the {step}" in m]
        assert len(said) == 1 and f"{step} bug" in said[0], said  # once, however often
        assert "at test_liveliness.py:" in said[0] and "in broken" in said[0]  # (where)
        assert _wait(lambda: svc.status()["internal_errors"] > 1)  # in the status too
        assert svc._thread.is_alive()
    finally:
        svc.stop()
        rig_session.close()
        svc_session.close()
