"""Rig description files: the default file round-trips, every bad key is named with its
range, a file changes the bench, several files make a heterogeneous lab."""

from __future__ import annotations

import subprocess
import tomllib

import numpy as np
import pytest

from plant import rig_file
from plant.sources import Lab, SimulatedRig
from service.cli import build_parser
from service.commands.sources import make_source

from .procs import derivscope_cmd


def test_the_default_file_covers_every_parameter_and_round_trips():
    rig_file._check_tables_cover_the_parameters()
    text = rig_file.default_text()
    assert rig_file.parse(tomllib.loads(text)) == rig_file.RigDescription()
    for line in text.splitlines():  # a comment with the unit on every key
        if "=" in line and not line.startswith("#"):
            assert "#" in line, line


def test_print_config_writes_the_default_file():
    proc = subprocess.run(
        derivscope_cmd("rig", "--print-config"), capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert rig_file.parse(tomllib.loads(proc.stdout)) == rig_file.RigDescription()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[plant]\nmass = 3.0\n", "unknown key plant.mass (allowed: "),
        ('[plant]\nM = "heavy"\n', "plant.M must be a number (kg), got 'heavy'"),
        ("[plant]\nM = -1.0\n", "plant.M = -1.0 is out of range: allowed 0.1 .. 1000 kg"),
        ("[plant]\nM = true\n", "plant.M must be a number"),
        ("[sensor]\nbits = 16.5\n", "sensor.bits must be an integer (bit)"),
        ('[controller]\nlaw = "pid"\n', "controller.law must be one of adaptive_twisting"),
        ("[controller]\nratio = 0.999\nK_min = 5.0\nK_max = 4.0\n", "K_min (5.0) must not"),
        ("[valve]\ntau = 1.0\n", "unknown key valve"),
        ("control_h = 1.0\n", "control_h = 1.0 is out of range: allowed 1e-05 .. 0.1 s"),
        ("history = -1\n", "history = -1 is out of range: allowed 0 .. 3600 s"),
        ('history = "long"\n', "history must be a number (s), got 'long'"),
        ("plant = 3\n", "[plant] must be a table"),
        ("[plant\n", "not valid TOML"),
        ("[plant]\np_supply = 1.6e5\np_exhaust = 1.8e5\n", "p_exhaust must be below p_supply"),
        ("[plant]\nb_critical = 0.9\n", "plant.b_critical = 0.9 is out of range"),
        ("[plant]\nleak_fraction = 0.0\n", "plant.leak_fraction = 0.0 is out of range"),
        ("[plant]\nk_stop = 1e10\nM = 1.0\n", "too stiff for the 0.1 ms integration step"),
    ],
)
def test_a_bad_file_is_an_error_naming_the_key(tmp_path, text, message):
    path = tmp_path / "bench.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as exc:
        rig_file.load(path)
    assert message in str(exc.value)
    assert str(path) in str(exc.value)  # the file is named too


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(ValueError, match="no such rig description file"):
        rig_file.load(tmp_path / "nope.toml")


def _source(*argv: str):
    return make_source(build_parser().parse_args(["demo", "--duration", "1", *argv]))


def test_a_file_describes_the_bench_and_flags_override_it(tmp_path):
    path = tmp_path / "heavy.toml"
    path.write_text(
        "control_h = 0.0005\n[plant]\nM = 34.0\ntau_valve = 0.004\n"
        '[controller]\nlaw = "twisting"\n[sensor]\nnoise_std = 2e-5\n'
    )
    src = _source("--rig-config", str(path))
    assert (src.rig.M, src.rig.tau_valve, src.controller.law) == (34.0, 0.004, "twisting")
    assert (src.sim.control_h, src.sim.k, src.sensor.noise_std) == (0.0005, 2, 2e-5)
    assert src.info("rig0")["plant"]["M"] == 34.0
    assert src.info("rig0")["description"] == str(path)
    heavy = np.concatenate([b.truth.y for b in src.read(1000)])
    plain = np.concatenate([b.truth.y for b in _source().read(1000)])
    assert not np.allclose(heavy, plain, atol=1e-5)  # another bench moves otherwise
    over = _source("--rig-config", str(path), "--noise", "1e-4", "--control-law", "plestan2010")
    assert (over.sensor.noise_std, over.controller.law, over.rig.M) == (1e-4, "plestan2010", 34.0)


def test_several_files_make_a_heterogeneous_lab(tmp_path):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text("[plant]\nM = 10.0\n")
    b.write_text("[plant]\nM = 40.0\n[sensor]\nbits = 12\n")
    lab = _source("--rigs", str(a), str(b), "--seed", "3")
    assert isinstance(lab, Lab) and lab.rig_ids == ["rig0", "rig1"]
    assert [lab.info(r)["plant"]["M"] for r in lab.rig_ids] == [10.0, 40.0]
    got = {x.rig: x.y for x in lab.read(500)}
    # rig1 is the bench of b.toml with rig1's seed, exactly
    alone = SimulatedRig(
        duration=1.0, seed=3, first_rig=1, rig=lab.parts[1].rig, sensor=lab.parts[1].sensor
    )
    np.testing.assert_array_equal(got["rig1"], alone.read(500)[0].y)
    with pytest.raises(ValueError, match="not both"):
        _source("--rigs", "2", str(a))


def test_each_rig_says_what_it_is_to_the_service_status_and_recording(tmp_path, port):
    import signal

    from . import rrd
    from .procs import running, status_json

    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text("[plant]\nM = 10.0\n")
    b.write_text('[plant]\nM = 40.0\n[controller]\nlaw = "twisting"\n')
    out = tmp_path / "run.rrd"
    listen = f"tcp/127.0.0.1:{port}"
    serve = derivscope_cmd("serve", "--rrd", str(out), "--listen", listen, "--name", "infos")
    rig = derivscope_cmd(
        "rig", "--rigs", str(a), str(b), "--duration", "1", "--speed", "1", "--connect", listen
    )
    with running(serve) as svc:
        with running(rig) as pub:
            _, err = pub.communicate(timeout=120)
            assert pub.returncode == 0, err
        status = status_json(listen)
        rigs = status["members"][0]["rigs"]
        for name, mass, law in (("rig0", 10.0, "adaptive_twisting"), ("rig1", 40.0, "twisting")):
            info = rigs[name]["info"]
            assert info["schema"] == "derivscope.rig_info/1" and info["rig"] == name
            assert (info["plant"]["M"], info["controller"]["law"]) == (mass, law)
            assert info["control_h"] == 1e-3 and info["h"] == 1e-3
            assert info["description"].endswith(("a.toml", "b.toml"))
        svc.send_signal(signal.SIGTERM)
        svc.communicate(timeout=60)
    logs = rrd.texts(out, "TextLog:text")
    said = [t for t in logs["/rig/rig1/log"] if t.startswith("rig parameters")]
    assert len(said) == 1 and '"M":40.0' in said[0]


@pytest.mark.parametrize(
    ("answer", "error"),
    [
        (b'{"schema": "derivscope.rig_info/1", "rig": "other"}', "names 'other', not 'rig0'"),
        (b"[1, 2", "not JSON"),
        (b'{"rig": "rig0"}', "must be a derivscope.rig_info/1 object"),
        (
            b'{"schema": "derivscope.rig_info/1", "rig": "rig0", "x": '
            + b"[" * 300
            + b"]" * 300
            + b"}",
            "nests too deep",
        ),
    ],
)
def test_a_bad_info_answer_is_refused_and_the_stream_served(port, answer, error):
    import zenoh

    from plant import wire
    from plant.publisher import publish
    from plant.sources import ReferenceSource
    from service.core.config import load
    from service.core.zenoh_session import make_config
    from service.live.service import Service

    from .procs import wait_until

    logs: list[str] = []
    svc_session = zenoh.open(make_config([f"tcp/127.0.0.1:{port}"]))
    rig_session = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
    key = wire.info_key("rig0")
    bad = rig_session.declare_queryable(key, lambda q: q.reply(key, answer))
    svc = Service(load(methods=["backward"]), svc_session, log=logs.append).start()
    try:

        class Silent(ReferenceSource):  # its info is the bad queryable's alone
            def info(self, rig: str) -> None:
                return None

        publish(Silent(duration=0.2), rig_session, speed=0, wait=10, log=logs.append)
        rig = lambda: svc.status()["rigs"].get("rig0", {})  # noqa: E731
        assert wait_until(lambda: rig().get("info_error") and rig().get("samples") == 200, 20)
        assert error in rig()["info_error"] and rig()["info"] is None
        assert any("[rig0] rig info refused" in m for m in logs)
    finally:
        svc.stop()
        bad.undeclare()
        rig_session.close()
        svc_session.close()


def test_study_and_analyze_run_the_bench_a_file_describes(tmp_path, capsys):
    """The commands in this process (one run each: the study runs it here, not in a pool),
    on 3 s runs: enough to tell the motions apart."""
    import csv

    from service.cli import main

    path = tmp_path / "slow_valve.toml"
    path.write_text("[plant]\ntau_valve = 0.006\n")
    rows = {}
    for name, extra in (("default", []), ("file", ["--rig-config", str(path)])):
        out = tmp_path / name
        argv = ["study", "--out", str(out), "--h", "0.001", "--f", "0.5", "--duration", "3"]
        assert main([*argv, "--steady-start", "1", *extra]) == 0, capsys.readouterr().err
        with open(out / "metrics.csv") as fh:
            rows[name] = {
                (r["method"], r["quantity"], r["reference"]): float(r["mse"])
                for r in csv.DictReader(fh)
            }
    key = ("backward", "acceleration", "truth")
    assert rows["file"][key] != rows["default"][key]  # a slower valve: another motion
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\ntau_valve = 1.0\n")
    capsys.readouterr()
    assert main(["analyze", "--rig-config", str(bad), "--out", str(tmp_path / "a")]) == 2
    assert "plant.tau_valve = 1.0 is out of range" in capsys.readouterr().err


def test_a_new_run_under_the_same_name_is_asked_again(port):
    import dataclasses

    import zenoh

    from plant.params import RigParams
    from plant.publisher import publish
    from service.core.config import load
    from service.core.zenoh_session import make_config
    from service.live.service import Service

    from .procs import wait_until

    logs: list[str] = []
    svc_session = zenoh.open(make_config([f"tcp/127.0.0.1:{port}"]))
    rig_session = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
    svc = Service(load(methods=["backward"]), svc_session, log=logs.append).start()
    rig = lambda: svc.status()["rigs"].get("rig0", {})  # noqa: E731
    mass = lambda: (rig().get("info") or {}).get("plant", {}).get("M")  # noqa: E731
    try:
        for m in (10.0, 40.0):
            bench = dataclasses.replace(RigParams(), M=m)
            src = SimulatedRig(duration=0.5, rig=bench)  # in real time: there to answer
            publish(src, rig_session, speed=1, wait=10, log=logs.append)
            assert wait_until(lambda m=m: mass() == m, 20), (m, rig())
            assert wait_until(lambda: rig().get("state") == "offline", 20)
    finally:
        svc.stop()
        rig_session.close()
        svc_session.close()


def test_a_new_run_found_in_the_data_forgets_the_description_and_asks_again():
    from plant.sources import ReferenceSource
    from service.core.config import ServiceConfig
    from service.core.pipeline import RigPipeline

    pipe = RigPipeline("rig0", ServiceConfig())
    assert pipe.info_wanted  # a new rig is asked
    run = [b for bs in ReferenceSource(duration=0.2).batches(10) for b in bs]
    pipe.accept_many(run)
    pipe.info, pipe.info_wanted = {"rig": "rig0"}, False
    pipe.state = "offline"  # its token went; the new run's data overtakes its new token
    _, warnings, _ = pipe.accept_many(run[:1])  # seq 0 again
    assert any(kind == "new_run" for kind, _ in warnings)
    assert pipe.info is None and pipe.info_wanted


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["demo", "--control-h", "1e-8"], "--control-h: control_h = 1e-08 is out of range"),
        (["demo", "--noise", "1.0"], "--noise: sensor.noise_std = 1.0 is out of range"),
        (["demo", "--bits", "40"], "--bits: sensor.bits = 40 is out of range: allowed 1 .. 32"),
        (["demo", "--rigs", "a.toml", "--rig-config", "b.toml"], "not both"),
        (["demo", "--rigs", "a.toml", "--source", "reference"], "not --source reference"),
        (["study", "--h", "0.0005", "--out", "/tmp/derivscope-never"], "integer multiple"),
    ],
)
def test_bad_bench_options_exit_2_before_anything_runs(argv, message, capsys):
    from pathlib import Path

    from service.cli import main

    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not Path("/tmp/derivscope-never").exists()


def test_each_rig_keeps_the_history_its_file_says(tmp_path, port):
    """``history`` in rig files: each rig of ``--rigs FILE ...`` keeps its own (a real
    rig process; its caches asked with plain queries), ``--history`` overrides them."""
    import zenoh

    from plant import wire
    from service.commands.rig import histories
    from service.core.zenoh_session import make_config

    from .procs import running, wait_until

    kept, none = tmp_path / "kept.toml", tmp_path / "none.toml"
    kept.write_text("history = 2.5\n")
    none.write_text("history = 0\n")
    args = build_parser().parse_args(["rig", "--rigs", str(kept), str(none)])
    assert histories(args, ["rig0", "rig1"]) == {"rig0": 2.5, "rig1": 0.0}
    over = build_parser().parse_args(["rig", "--rigs", str(kept), "--history", "4"])
    assert histories(over, ["rig0"]) == 4.0
    plain = build_parser().parse_args(["rig", "--source", "reference", "--rig-config", str(kept)])
    assert histories(plain, ["rig0"]) == 2.5

    ep = f"tcp/127.0.0.1:{port}"
    rig = derivscope_cmd(
        "rig", *("--rigs", str(kept), str(none), "--duration", "30", "--listen", ep)
    )
    with running(rig), zenoh.open(make_config(None, [ep])) as s:
        s.declare_subscriber(wire.position_key("*"), lambda _: None)  # (it waits for one)

        def cached(r: str) -> int:
            replies = s.get(
                f"{wire.position_key(r)}/@adv/**",
                consolidation=zenoh.ConsolidationMode.NONE,
                accept_replies=zenoh.ReplyKeyExpr.ANY,
                timeout=2,
            )
            return sum(x.ok is not None for x in replies)

        assert wait_until(lambda: cached("rig0") == 250, 60)  # 2.5 s in messages of 10 ms
        assert cached("rig1") == 0
