"""`serve --foxglove` and `serve --mcap`: a real WebSocket client speaking the Foxglove
WebSocket protocol (as the Foxglove app does), the MCAP files read back with the `mcap`
reader, both against the estimates the test's own Zenoh session received; the layout of
`view --foxglove-layout`; bad ports and paths."""

from __future__ import annotations

import json
import signal
import socket
import struct
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from estimators import QUANTITIES
from service.core import messages
from service.core.config import ServiceConfig
from service.core.recording.foxglove_writer import ns
from service.core.zenoh_session import free_port, make_config, wait_connected
from viewer import foxglove_layout, style
from viewer import foxglove_topics as fx

from . import rrd
from .procs import derivscope_cmd, derivscope_main, running, wait_until

SUBPROTOCOL = "foxglove.sdk.v1"  # what the SDK's server speaks (and the app offers)
MESSAGE_DATA = 0x01  # binary opcode: u32 subscription id, u64 timestamp (ns), payload
METHODS = [m.name for m in ServiceConfig().methods]


class ZenohEstimates:
    """The test's own Zenoh session: every estimate it receives, by sample time. It
    returns once connected to the service (which may still be starting: a session
    retries its connect with a back-off of up to seconds, and a rig started before it
    is connected has its first estimates go past it)."""

    def __init__(self, port: int) -> None:
        self.session = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
        self.lock = threading.Lock()
        self.by_t: dict[float, dict] = {}
        self.sub = self.session.declare_subscriber(messages.estimates_key("*"), self._on)
        assert wait_connected(self.session, 60.0), "the test's session reached no service"

    def _on(self, s: zenoh.Sample) -> None:
        m = json.loads(s.payload.to_bytes())
        with self.lock:
            for i, t in enumerate(m["t"]):
                self.by_t[t] = {
                    name: {q: est[q][i] for q in QUANTITIES} for name, est in m["methods"].items()
                }

    def __len__(self) -> int:
        with self.lock:
            return len(self.by_t)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


class FoxgloveClient(threading.Thread):
    """A client of the Foxglove WebSocket protocol: it takes the server's advertised
    channels, subscribes to ``topic`` and keeps each message data frame it receives as
    ``(subscription id, timestamp ns, message)``."""

    SUBSCRIPTION = 7

    def __init__(self, url: str, topic: str) -> None:
        super().__init__(daemon=True)
        self.url, self.topic = url, topic
        self.channels: dict[str, dict] = {}
        self.frames: list[tuple[int, int, dict]] = []
        self.connected = threading.Event()
        self.stop = threading.Event()
        self.error: Exception | None = None

    def run(self) -> None:
        deadline = time.monotonic() + 60
        while True:  # the server comes up with the recording process
            try:
                ws = connect(self.url, subprotocols=[SUBPROTOCOL], open_timeout=5)
                break
            except OSError as exc:
                if time.monotonic() > deadline:
                    self.error = exc
                    return
                time.sleep(0.2)
        with ws:
            assert ws.subprotocol == SUBPROTOCOL
            self.connected.set()
            while not self.stop.is_set():
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                except ConnectionClosed:
                    return
                self._take(ws, frame)

    def _take(self, ws, frame) -> None:
        if isinstance(frame, str):
            op = json.loads(frame)
            if op["op"] != "advertise":
                return
            for ch in op["channels"]:
                self.channels[ch["topic"]] = ch
                if ch["topic"] == self.topic:
                    sub = {"id": self.SUBSCRIPTION, "channelId": ch["id"]}
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
        elif frame[0] == MESSAGE_DATA:
            sub, stamp = struct.unpack_from("<IQ", frame, 1)
            self.frames.append((sub, stamp, json.loads(frame[13:])))


@dataclass
class Served:
    zenoh: dict[float, dict]
    client: FoxgloveClient
    mcap: Path
    rrd: Path
    err: str


def _serve_args(port: int, *sinks: str) -> list[str]:
    return ["serve", "--listen", f"tcp/127.0.0.1:{port}", "--status-interval", "0", *sinks]


def _serve(port: int, *sinks: str) -> list[str]:
    return derivscope_cmd(*_serve_args(port, *sinks))


def _rig(port: int, duration: str) -> list[str]:
    return derivscope_cmd(
        "rig", "--duration", duration, "--speed", "1", "--connect", f"tcp/127.0.0.1:{port}"
    )


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Served:
    """`serve --foxglove --mcap --rrd` with a 2 s rig, a WebSocket client subscribed to
    rig0's estimates meanwhile; the service stopped by SIGTERM after the rig ended."""
    tmp = tmp_path_factory.mktemp("foxglove")
    port, ws_port = free_port(), free_port()
    mcap, rec = tmp / "run.mcap", tmp / "run.rrd"
    cmd = _serve(port, "--foxglove", str(ws_port), "--mcap", str(mcap), "--rrd", str(rec))
    client = FoxgloveClient(f"ws://127.0.0.1:{ws_port}", fx.rig_topic("rig0", "estimates"))
    with running(cmd) as svc:
        est = ZenohEstimates(port)
        try:
            client.start()
            assert client.connected.wait(60), f"no WebSocket connection: {client.error}"
            rig = subprocess.run(_rig(port, "2"), capture_output=True, text=True, timeout=120)
            assert rig.returncode == 0, rig.stderr
            assert wait_until(lambda: len(est) >= 2000, 30), len(est)
            time.sleep(1.0)  # (the last hand-over reaches the recording process)
            svc.send_signal(signal.SIGTERM)
            _, err = svc.communicate(timeout=60)
            assert svc.returncode == 0, err
        finally:
            client.stop.set()
            client.join(10)
            est.close()
    return Served(dict(est.by_t), client, mcap, rec, err)


def _read(path: Path) -> tuple[dict, dict[str, list[tuple[int, dict]]]]:
    """The file's ``{topic: schema}`` (schema name, encoding, bytes) and each topic's
    ``(log time ns, message)``, in file order."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, f"{path} has no summary (not closed?)"
        schemas = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        by_topic: dict[str, list] = {}
        for _, ch, msg in reader.iter_messages():
            by_topic.setdefault(ch.topic, []).append((msg.log_time, json.loads(msg.data)))
        names = [s.name for s in summary.schemas.values()]
    assert len(names) == len(set(names)), f"a schema registered more than once: {names}"
    return schemas, by_topic


def _check_mcap(path: Path, zenoh_est: dict[float, dict]) -> None:
    """Every channel with its schema; every sample once with every method, stamped with
    its sample time, equal to what Zenoh carried for it."""
    schemas, by_topic = _read(path)
    for stream in ("position", "estimates", "metrics", "log"):
        topic = fx.rig_topic("rig0", stream)
        assert topic in schemas, (topic, sorted(schemas))
        name, _ = fx.SCHEMAS[stream]
        assert (schemas[topic].name, schemas[topic].encoding) == (name, "jsonschema")
        assert schemas[topic].data == fx.schema_bytes(stream)
    for stream in ("position", "estimates", "metrics"):
        for stamp, msg in by_topic[fx.rig_topic("rig0", stream)]:
            assert stamp == ns(msg["t"]), (stream, stamp, msg["t"])
    est = by_topic[fx.rig_topic("rig0", "estimates")]
    ts = [m["t"] for _, m in est]
    assert len(ts) == len(set(ts)), "a sample recorded twice"
    pos_ts = [m["t"] for _, m in by_topic[fx.rig_topic("rig0", "position")]]
    assert pos_ts == ts
    recorded = {m["t"]: m["methods"] for _, m in est}
    assert all(list(methods) == METHODS for methods in recorded.values())
    missing = [t for t in zenoh_est if t not in recorded]
    assert not missing, f"{len(missing)} of {len(zenoh_est)} samples missing, e.g. {missing[:3]}"
    for t, methods in zenoh_est.items():
        for name, values in methods.items():
            got = {q: recorded[t][name][q] for q in QUANTITIES}
            assert got == values, (t, name, got, values)


def test_websocket_client_receives_the_zenoh_estimates(served):
    c = served.client
    assert c.error is None
    est_channel = c.channels[fx.rig_topic("rig0", "estimates")]
    assert est_channel["encoding"] == "json" and est_channel["schemaName"] == "derivscope.Estimates"
    assert json.loads(est_channel["schema"]) == fx.SCHEMAS["estimates"][1]
    assert len(c.frames) >= 1000, len(c.frames)
    for sub, stamp, msg in c.frames:
        assert sub == FoxgloveClient.SUBSCRIPTION and stamp == ns(msg["t"])
        zenoh_values = served.zenoh[msg["t"]]  # the sample Zenoh carried
        for name in METHODS:
            got = {q: msg["methods"][name][q] for q in QUANTITIES}
            assert got == zenoh_values[name], (msg["t"], name)
    ts = [msg["t"] for _, _, msg in c.frames]
    assert ts == sorted(set(ts))  # each sample once, in order


def test_mcap_holds_every_sample_of_every_method(served):
    _check_mcap(served.mcap, served.zenoh)
    assert served.rrd.stat().st_size > 0  # the Rerun recording beside it
    assert f"writing MCAP to {served.mcap}" in served.err
    _, by_topic = _read(served.mcap)
    logs = [m for _, m in by_topic[fx.rig_topic("rig0", "log")]]
    first = [m for m in logs if "first sample" in m["message"]]
    assert len(first) == 1 and first[0]["level"] == fx.LOG_LEVEL["INFO"]
    assert any("offline" in m["message"] and m["level"] == fx.LOG_LEVEL["WARN"] for m in logs)


def test_mcap_cut_by_sigterm_mid_stream(tmp_path, port):
    mcap = tmp_path / "cut.mcap"
    # (the rig, which waits for the service, starts with it: what the test's session
    # misses of the first estimates is not checked, only that all it got are recorded)
    with running(_serve(port, "--mcap", str(mcap))) as svc, running(_rig(port, "0")) as rig:
        est = ZenohEstimates(port)
        try:
            assert wait_until(lambda: len(est) >= 800, 60), len(est)
            svc.send_signal(signal.SIGTERM)  # the rig still streaming
            _, err = svc.communicate(timeout=60)
            assert svc.returncode == 0, err
            assert rig.poll() is None
        finally:
            est.close()
    assert not list(tmp_path.glob("*.rrd"))  # Foxglove alone: no default Rerun file
    _check_mcap(mcap, dict(est.by_t))


def test_layout_names_every_channel_it_plots(served, tmp_path):
    path = tmp_path / "layout.json"
    proc = derivscope_main("view", "--foxglove-layout", str(path), "--rigs", "rig0")
    assert proc.returncode == 0, proc.stderr
    layout = json.loads(path.read_text())
    topics = foxglove_layout.topics_of(layout)
    assert topics <= set(fx.rig_topics("rig0")) | {fx.SERVICE_LOG}
    _, by_topic = _read(served.mcap)
    series = _plot_series(layout)
    assert len(series) > 20
    for s in series:  # each plotted field is in the messages serve wrote
        topic = foxglove_layout._topic(s["value"])
        msg = by_topic[topic][-1][1]
        for key in s["value"][len(topic) + 1 :].split("."):
            assert key in msg, (s["value"], key)
            msg = msg[key]
        if s["label"] in METHODS:  # the method's colour of the Rerun dashboard
            rgb = style.method_color(METHODS.index(s["label"]))
            assert s["color"] == "#{:02x}{:02x}{:02x}".format(*rgb)
    table = [v for v in _values(layout, "topicPath") if v.endswith("/metrics.table")]
    assert table == [fx.rig_topic("rig0", "metrics") + ".table"]
    rows = by_topic[fx.rig_topic("rig0", "metrics")][-1][1]["table"]
    assert [r["method"] for r in rows] == METHODS and all("t" in r for r in rows)


def _plot_series(node) -> list[dict]:
    if isinstance(node, dict):
        own = node.get("paths", []) if node.get("panelType") is None else []
        return [s for s in own if "value" in s] + [
            s for v in node.values() for s in _plot_series(v)
        ]
    if isinstance(node, list):
        return [s for v in node for s in _plot_series(v)]
    return []


def _values(node, key: str) -> list[str]:
    if isinstance(node, dict):
        own = [node[key]] if key in node else []
        return own + [x for v in node.values() for x in _values(v, key)]
    if isinstance(node, list):
        return [x for v in node for x in _values(v, key)]
    return []


def test_bad_ports_and_paths_are_refused_at_start(tmp_path, port):
    # (each refusal run in the test's process: the refusal is checked, not a Python start)
    for bad, said in (("70000", "port must be in [0, 65535]"), ("x", "expected [HOST:]PORT")):
        p = derivscope_main("serve", "--foxglove", bad)
        assert p.returncode == 2 and said in p.stderr, p.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = taken.getsockname()[1]
        p = derivscope_main(*_serve_args(port, "--foxglove", str(busy)))
        assert p.returncode == 2 and f"--foxglove 127.0.0.1:{busy}" in p.stderr, p.stderr
    p = derivscope_main(*_serve_args(port, "--mcap", "/proc/no/such/run.mcap"))
    assert p.returncode == 2 and "--mcap /proc/no/such/run.mcap" in p.stderr, p.stderr
    p = derivscope_main("view", "--foxglove-layout", "/proc/no/such/layout.json")
    assert p.returncode == 2 and "--foxglove-layout /proc/no/such" in p.stderr, p.stderr
    p = derivscope_main("serve", "--workers", "2", "--mcap", str(tmp_path / "x.mcap"))
    assert p.returncode == 2 and "--workers" in p.stderr, p.stderr


def test_convert_rewrites_the_recording_as_the_mcap_serve_wrote(served, tmp_path):
    # (convert run in the test's process: the files it writes are checked)
    out = tmp_path / "converted.mcap"
    proc = derivscope_main("convert", str(served.rrd), "--mcap", str(out))
    assert proc.returncode == 0, proc.stderr
    schemas, converted = _read(out)
    live_schemas, live = _read(served.mcap)
    for stream in ("position", "estimates", "metrics", "log"):
        topic = fx.rig_topic("rig0", stream)
        assert schemas[topic].data == live_schemas[topic].data
    for stream in ("position", "estimates"):  # the recording keeps times to the ns
        topic = fx.rig_topic("rig0", stream)
        assert len(converted[topic]) == len(live[topic]), stream
        for (stamp, got), (live_stamp, want) in zip(converted[topic], live[topic], strict=True):
            assert abs(stamp - live_stamp) <= 1 and abs(got.pop("t") - want.pop("t")) < 2e-9
            assert got == want, stream
    assert len(converted[fx.rig_topic("rig0", "metrics")]) >= 5
    logs = [m["message"] for _, m in converted[fx.rig_topic("rig0", "log")]]
    assert len([x for x in logs if "first sample" in x]) == 1
    back = tmp_path / "back.rrd"  # and the reverse: every recorded series comes back
    proc = derivscope_main("convert", str(out), "--rrd", str(back))
    assert proc.returncode == 0, proc.stderr
    before, after = rrd.scalars(served.rrd), rrd.scalars(back)
    assert set(after) == set(before) and len(before) > 20
    for key, (t, v) in before.items():
        assert np.allclose(after[key][0], t, rtol=0, atol=2e-9) and np.array_equal(
            after[key][1], v
        ), key
    p = derivscope_main("convert", str(tmp_path / "none.rrd"), "--mcap", str(out))
    assert p.returncode == 2 and "no such recording" in p.stderr, p.stderr


def test_a_loop_rig_gets_its_loop_tab():
    layout = json.loads(foxglove_layout.build(["rig0", "rig1"], METHODS, loops=["rig1"]).to_json())
    tabs = [t["title"] for t in layout["content"]["tabs"]]
    assert tabs == ["rig0", "rig1", "rig1 loop", "service log"]
    topics = foxglove_layout.topics_of(layout)
    assert {fx.rig_topic("rig1", "loop"), fx.rig_topic("rig1", "loop_figures")} <= topics
    assert fx.rig_topic("rig0", "loop") not in topics
    loop_fields = {
        s["value"].rsplit(".", 1)[1] for s in _plot_series(layout) if "/loop" in s["value"]
    }
    assert loop_fields == set(fx.SCHEMAS["loop"][1]["properties"]) - {"t"}


def test_the_recorder_writes_a_loop_and_the_service_log(tmp_path):
    """A rig with a position loop (its loop channels) and a delayed method, in process:
    each sample's values as the segment holds them, NaN as null, every message of the
    slices between which the recorder paces itself."""
    from service.core.recording.foxglove_writer import SLICE, FoxgloveRecorder, FoxgloveSinks
    from service.core.recording.handover import Segment, columns_dtype, loop_column

    methods = ("backward", "savgol")
    names = columns_dtype(methods).names
    rng = np.random.default_rng(0)
    n = 5 * SLICE + 3  # (a last slice shorter than the others)
    block = rng.normal(size=(n, len(names)))
    block[:, 0] = np.arange(n) * 1e-3
    block[::5, names.index("velocity/savgol")] = np.nan
    seg = Segment("rig7", 0, 1e-3, "truth", methods, (0, 4), True, block)
    path = tmp_path / "loop.mcap"
    paced = []
    with FoxgloveSinks(mcap=path) as sinks:
        rec = FoxgloveRecorder(sinks, list(methods), pace=lambda: paced.append(1))
        rec.add_segment(seg)
        assert len(paced) == 5  # between the 6 slices (every per-sample channel in each)
        rec.add_loop_figures("rig7", 0.049, {"feedback": "backward", "unstable": None})
        rec.warn(None, None, "a line of the service")
    schemas, by_topic = _read(path)
    assert schemas[fx.rig_topic("rig7", "loop")].name == "derivscope.Loop"
    cols = seg.columns
    loop = [m for _, m in by_topic[fx.rig_topic("rig7", "loop")]]
    assert [m["t"] for m in loop] == cols["t"].tolist()
    for part in ("u", "sigma", "e"):
        assert [m[part] for m in loop] == cols[loop_column(part)].tolist()
    est = [m for _, m in by_topic[fx.rig_topic("rig7", "estimates")]]
    savgol = [m["methods"]["savgol"] for m in est]
    assert all(s["delay"] == 4e-3 for s in savgol) and "delay" not in est[0]["methods"]["backward"]
    want = [None if np.isnan(v) else v for v in cols["velocity/savgol"].tolist()]
    assert [s["velocity"] for s in savgol] == want
    ((stamp, fig),) = by_topic[fx.rig_topic("rig7", "loop_figures")]
    assert stamp == ns(0.049) and fig["feedback"] == "backward"
    ((stamp, line),) = by_topic[fx.SERVICE_LOG]
    assert line["name"] == "service" and stamp == ns(cols["t"][-1])  # the latest sample time
