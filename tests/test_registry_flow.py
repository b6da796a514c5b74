"""A method registered in estimators/ alone reaches the service, Zenoh, Rerun, the
dashboard, the study and the tuner with no change anywhere else."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh

import estimators
from estimators import Estimator, Param
from plant.sources import SimulatedRig
from service.core import messages
from service.core.config import ServiceConfig, load
from service.core.zenoh_session import make_config
from service.lab import study, tune
from service.live import demo
from viewer import blueprint

from . import rrd


class ToyGain(Estimator):
    """A toy 'differentiator': velocity = g * y, acceleration = 0 (for the plumbing)."""

    name = "toy_gain"
    PARAMS = (Param("g", "float", 2.0, 0.1, 10.0, doc="gain"),)

    def _init_state(self, channels: int) -> None:
        pass

    def _step(self, y, steps):
        return y.copy(), self.params["g"] * y, np.zeros_like(y)


@pytest.fixture
def toy():
    estimators.register(ToyGain)
    try:
        yield ToyGain.name
    finally:
        estimators.unregister(ToyGain.name)
    assert ToyGain.name not in estimators.METHODS


def _wait_for_client(method: str):
    """Before the rig starts: wait until the test's subscriber is known to the service."""

    def wait(session: zenoh.Session) -> None:
        pub = session.declare_publisher(messages.estimates_key("rig0"))
        try:
            deadline = time.monotonic() + 30
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.02)
            assert pub.matching_status.matching
        finally:
            pub.undeclare()

    return wait


def test_a_registered_method_is_published_recorded_studied_and_tuned(toy, tmp_path, port):
    assert toy not in [m.name for m in ServiceConfig().methods]  # default: the study's four
    cfg = load(methods=["all"])
    assert toy in [m.name for m in cfg.methods]
    got: list[dict] = []
    lock = threading.Lock()

    def on_est(sample: zenoh.Sample) -> None:
        with lock:
            got.append(json.loads(sample.payload.to_bytes()))

    client = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
    sub = client.declare_subscriber(messages.estimates_key("*"), on_est)
    try:
        out = tmp_path / "toy.rrd"
        res = demo.run(
            SimulatedRig(duration=1.0, seed=4),
            cfg,
            rrd=out,
            port=port,
            log=lambda m: None,
            before_publish=_wait_for_client(toy),
        )
        assert res.complete
    finally:
        sub.undeclare()
        client.close()
    # over Zenoh: every sample once, in order (a message may cover several batches when
    # the service catches up), velocity = g * y
    seqs = [m["seq"] for m in got]
    ends = [m["seq"] + len(m["t"]) for m in got]
    assert seqs[0] == 0 and seqs[1:] == ends[:-1] and ends[-1] == 1000
    y = np.concatenate([b.y for bs in SimulatedRig(duration=1.0, seed=4).batches(10) for b in bs])
    velocity = [m["methods"][toy]["velocity"] for m in got]
    np.testing.assert_array_equal(np.concatenate(velocity), 2.0 * y)
    # in Rerun, under the dashboard's velocity view, with steady-state metrics
    data = rrd.scalars(out)
    np.testing.assert_array_equal(data[f"/rig/rig0/velocity/{toy}"][1], 2.0 * y)
    assert f"/rig/rig0/error/acceleration/{toy}" in data
    origins = blueprint.view_origins(blueprint.build(["rig0"]))
    assert "rig/rig0/velocity" in origins  # the entity whose series include the toy
    assert toy in res.metrics["rig0"]
    # the study and the tuner
    spec = study.RunSpec(h=1e-3, f=0.5, duration=2.0, start=1.0, methods=cfg.methods)
    rows, _ = study.run_grid([spec], workers=1, progress=lambda m: None)
    assert {r["method"] for r in rows} >= {toy}
    bounds = tune.search_bounds(toy, 1e-3, 2000, 1000)
    assert [b.name for b in bounds] == ["g"] and bounds[0].low == 0.1 and bounds[0].high == 10.0
