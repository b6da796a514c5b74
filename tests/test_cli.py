"""The command line: options reach the objects they describe, bad ones are named."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from service.cli import build_parser, main
from service.commands.sources import make_source

from .procs import derivscope_cmd


def test_source_options_reach_the_source():
    args = build_parser().parse_args(
        [
            "demo",
            "--noise",
            "1e-4",
            "--amplitude",
            "0.02",
            "--bits",
            "12",
            "--bias",
            "1e-3",
            "--h",
            "0.005",
            "--f",
            "0.3",
            "--rigs",
            "2",
            "--duration",
            "3",
            "--seed",
            "9",
        ]
    )
    src = make_source(args)
    assert (src.h, src.f, src.A, src.rigs, src.seed, src.total) == (0.005, 0.3, 0.02, 2, 9, 600)
    assert (src.sensor.noise_std, src.sensor.bits, src.sensor.bias) == (1e-4, 12, 1e-3)
    b = src.read(600)[0]
    err = b.y - b.truth.y
    assert np.mean(err) == pytest.approx(1e-3, abs=2e-5)  # the bias shows in the samples
    assert np.std(err) == pytest.approx(np.hypot(1e-4, 0.5 / 2**12 / np.sqrt(12)), rel=0.1)
    assert (src.sim.control_h, src.sim.k) == (1e-3, 5)  # the plant's loop at its own 1 ms
    same = make_source(build_parser().parse_args(["demo", "--h", "0.005", "--control-h", "same"]))
    assert (same.sim.control_h, same.sim.k) == (0.005, 1)


NOISE_RANGE = "--noise: sensor.noise_std = -1.0 is out of range: allowed 0 .. 0.01 m"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["demo", "--noise", "-1"],
            NOISE_RANGE,
        ),
        (["demo", "--rigs", "0"], "--rigs: 0 is out of range: must be in 1 .. 1000"),
        (["demo", "--h", "0"], "--h: 0 is out of range: must be > 0"),
        (["demo", "--h", "0.0025"], "must be an integer multiple of the control period"),
        (["demo", "--methods", "nope"], "unknown method 'nope'"),
        (["demo", "--param", "backward.H=-1"], "method 'backward'"),
        (["rig", "--source", "replay"], "needs --file"),
        (["rig", "--rig-id", "mine", "--duration", "0.01"], "--rig-id mine: it names a replayed"),
        (
            ["rig", "--batch", "0", "--wait", "0", "--duration", "0.01"],
            "--batch: 0 is out of range",
        ),
        (["serve", "--config", "/nonexistent.toml"], "no such file"),
        (["serve", "--group", "bad/group"], "group name must match"),
        (["serve", "--workers", "2", "--rerun-server"], "--rerun-server hosts one gRPC server"),
        (
            ["study", "--noise", "-1", "--out", "/tmp/derivscope-never"],
            NOISE_RANGE,
        ),
    ],
)
def test_bad_options_exit_2_with_a_named_error(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    if "--out" in argv:  # nothing written for a command that cannot run
        from pathlib import Path

        assert not Path(argv[argv.index("--out") + 1]).exists()


def test_a_control_period_that_is_not_seconds_is_a_usage_error(capsys):
    assert main(["rig", "--control-h", "fast"]) == 2
    assert "expected seconds or 'same', got 'fast'" in capsys.readouterr().err


def test_every_command_is_wired():
    import argparse

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    names = (
        "bench rig serve router status variant demo view convert study tune analyze export "
        "security".split()
    )
    assert set(sub.choices) == set(names)
    out = subprocess.run(derivscope_cmd("--help"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "{" + ",".join(names) + "}" in out.stdout


def test_study_sensor_noise_changes_the_samples():
    from plant.params import SensorParams
    from plant.rig_file import RigDescription
    from service.lab import study

    quiet = study.simulate(study.RunSpec(h=1e-3, f=0.5, duration=1.0))
    noisy = study.simulate(
        study.RunSpec(
            h=1e-3, f=0.5, duration=1.0, bench=RigDescription(sensor=SensorParams(noise_std=1e-4))
        )
    )
    np.testing.assert_array_equal(quiet.truth["y"], noisy.truth["y"])  # same physics
    assert np.std(noisy.y - noisy.truth["y"]) == pytest.approx(1e-4, rel=0.1)
    assert np.std(quiet.y - quiet.truth["y"]) < 1e-5


def test_bench_rig_closes_the_loop_when_asked(capsys):
    assert (
        main(
            [
                "bench",
                "rig",
                "--rigs",
                "2",
                "--seconds",
                "0.2",
                "--json",
                "--feedback",
                "backward",
                "H=0.005",
            ]
        )
        == 0
    )
    (row,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert row["rigs"] == 2 and row["feedback"] == "backward H=0.005" and row["x_realtime"] > 0
    assert main(["bench", "rig", "--feedback", "nosuch"]) == 2
    assert "--feedback: unknown method 'nosuch'" in capsys.readouterr().err


# --- ranges, cross-option checks, renamed options -------------------------------------


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["tune", "--duration", "0"], "--duration: 0 is out of range: must be > 0"),
        (["demo", "--duration", "-5"], "--duration: -5 is out of range: must be >= 0"),
        (["rig", "--duration", "-3"], "--duration: -3 is out of range: must be >= 0"),
        (["analyze", "--duration", "0"], "--duration: 0 is out of range: must be > 0"),
        (["rig", "--speed", "-1"], "--speed: -1 is out of range: must be >= 0"),
        (["rig", "--wait", "-1"], "--wait: -1 is out of range"),
        (["rig", "--seed", "-1"], "--seed: -1 is out of range"),
        (["rig", "--f", "0"], "--f: 0 is out of range"),
        (["rig", "--amplitude", "nan"], "--amplitude: nan is out of range"),
        (["rig", "--first-rig", "-2"], "--first-rig: -2 is out of range"),
        (["study", "--h", "0.001", "-0.005"], "--h: -0.005 is out of range"),
        (["study", "--workers", "0"], "--workers: 0 is out of range"),
        (["serve", "--window", "0"], "--window: metrics_window must be in [0.001, 3600]"),
        (["serve", "--max-rigs", "0"], "--max-rigs: max_rigs must be in [1, 100000]"),
        (["serve", "--max-payload", "10"], "--max-payload: max_payload must be in [256"),
        (["serve", "--queue-messages", "x"], "--queue-messages: expected int, got 'x'"),
        (["serve", "--record-rate", "-1"], "--record-rate: record_rate must be in [0"),
        (["serve", "--steady-start", "-1"], "--steady-start: steady_start must be in [0"),
        (["serve", "--drain-timeout", "-1"], "--drain-timeout: -1 is out of range"),
        (["serve", "--status-interval", "-1"], "--status-interval: -1 is out of range"),
        (["serve", "--rerun-server", "70000"], "--rerun-server: 70000 is out of range"),
        (["serve", "--prometheus", "99999"], "--prometheus: port must be in [0, 65535]"),
        (["serve", "--live-window", "0"], "--live-window: 0 is out of range"),
        (["serve", "--workers", "-1"], "--workers: -1 is out of range"),
        (["status", "--timeout", "0"], "--timeout: 0 is out of range"),
        (["variant", "list", "--timeout", "-1"], "--timeout: -1 is out of range"),
        (["view", "--web-port", "0"], "--web-port: 0 is out of range"),
        (["tune", "--max-delay", "-0.01"], "--max-delay: -0.01 is out of range"),
        (["tune", "--smoothed-window", "0"], "--smoothed-window: smoothed_window must be in"),
        (["analyze", "--fmin", "0"], "--fmin: 0 is out of range"),
        (["demo", "--bits", "x"], "--bits: expected an integer, got 'x'"),
    ],
)
def test_every_range_is_checked_at_parse_time_naming_the_option(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"argument {message}" in err, err


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["study", "--duration", "3"], ("--duration 3 s", "--steady-start 5 s")),
        (["study", "--duration", "6", "--steady-start", "6"], ("--duration 6 s", "6 s")),
        (["tune", "--duration", "4"], ("--duration 4 s", "--steady-start 5 s")),
        (["demo", "--duration", "3"], ("--duration 3 s", "--steady-start 5 s")),
        (["analyze", "--duration", "2", "--steady-start", "2.5"], ("--duration 2 s", "2.5 s")),
    ],
)
def test_a_run_that_ends_before_its_steady_state_is_refused(argv, named, tmp_path, capsys):
    out = tmp_path / "never"
    argv = [*argv, ("--rrd" if argv[0] == "demo" else "--out"), str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"usage: derivscope {argv[0]}" in err  # a usage error of the command
    assert all(n in err for n in named) and "give a longer --duration" in err, err
    assert not out.exists()  # nothing run, nothing written


@pytest.mark.parametrize(
    ("argv", "new"),
    [
        (["serve", "--serve"], "--serve: renamed, use --rerun-server"),
        (["serve", "--serve", "9877"], "--serve: renamed, use --rerun-server"),
        (["serve", "--start", "2"], "--start: renamed, use --steady-start"),
        (["demo", "--start", "2"], "--start: renamed, use --steady-start"),
        (["study", "--start", "2"], "--start: renamed, use --steady-start"),
        (["analyze", "--start", "2"], "--start: renamed, use --steady-start"),
        (["tune", "--start", "2"], "--start: renamed, use --steady-start"),
        (
            ["view", "--connect", "rerun+http://127.0.0.1:9876/proxy"],
            "give the Rerun URL as the target",
        ),
    ],
)
def test_a_renamed_option_is_refused_naming_the_new_one(argv, new, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"derivscope {argv[0]}: error: {new}" in err or new in err, err
    assert "unrecognized arguments" not in err


def test_the_new_spellings_parse():
    p = build_parser()
    assert p.parse_args(["serve", "--rerun-server"]).rerun_server == 9876
    assert p.parse_args(["serve", "--rerun-server", "9877"]).rerun_server == 9877
    assert p.parse_args(["serve", "--steady-start", "2"]).steady_start == 2.0
    assert p.parse_args(["tune"]).steady_start == 5.0  # ServiceConfig's default
    assert p.parse_args(["tune", "--steady-start", "1"]).steady_start == 1.0
    url = "rerun+http://127.0.0.1:9876/proxy"
    assert p.parse_args(["view", url]).target == [url]


def test_study_feedback_is_repeatable_and_its_parameters_are_words(capsys):
    from service.commands.study import feedback_specs

    args = build_parser().parse_args(
        ["study", "--feedback", "truth", "--feedback", "backward", "H=0.005"]
    )
    assert feedback_specs(args.feedback) == ["truth", "backward H=0.005"]
    args = build_parser().parse_args(["study", "--feedback", "all"])
    assert feedback_specs(args.feedback) == ["all"]
    assert main(["study", "--feedback", "backward H=0.005", "--out", "/tmp/derivscope-never"]) == 2
    err = capsys.readouterr().err
    assert "one feedback per --feedback" in err and "--feedback backward H=0.005" in err


def test_tune_keeps_the_default_delay_budget_of_zero():
    args = build_parser().parse_args(["tune"])
    assert args.max_delay == 0.0 and args.methods is None
    assert build_parser().parse_args(["tune", "--max-delay", "0"]).max_delay == 0.0


# --- help -------------------------------------------------------------------------------


def _commands():
    """Every command's parser by name, nested ones (``bench service``) included."""
    import argparse

    def walk(parser, prefix):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    yield f"{prefix}{name}", sub
                    yield from walk(sub, f"{prefix}{name} ")

    return dict(walk(build_parser(), ""))


def _help_of(parser, action) -> str:
    return parser._get_formatter()._expand_help(action)


def _shown(value) -> str:
    if isinstance(value, list):
        value = value[0]
    return f"{value:g}" if isinstance(value, float) else str(value)


def test_every_option_has_help_and_shows_its_default():
    import argparse

    missing, hidden_default = [], []
    for name, parser in _commands().items():
        for a in parser._actions:
            if a.help == argparse.SUPPRESS or isinstance(a, argparse._HelpAction):
                continue
            where = f"{name} {'/'.join(a.option_strings) or a.dest}"
            text = _help_of(parser, a) if a.help else ""
            if not text.strip():
                missing.append(where)
            # (a flag's default is its absence: nothing to show)
            shows = a.nargs != 0 and a.default not in (None, False, [], argparse.SUPPRESS)
            if shows and _shown(a.default) not in text:
                hidden_default.append(f"{where} ({a.default!r}): {text}")
    assert not missing, f"options without help: {missing}"
    assert not hidden_default, f"defaults not shown: {hidden_default}"


def test_the_service_options_show_the_configurations_defaults():
    import dataclasses

    from service.core.config import ServiceConfig

    defaults = {f.name: f.default for f in dataclasses.fields(ServiceConfig)}
    serve = _commands()["serve"]
    by_option = {o: a for a in serve._actions for o in a.option_strings}
    for option, field, shown in (
        ("--max-rigs", "max_rigs", str(defaults["max_rigs"])),
        ("--max-payload", "max_payload", f"{defaults['max_payload'] >> 20} MiB"),
        ("--queue-messages", "queue_messages", str(defaults["queue_messages"])),
        ("--window", "metrics_window", f"{defaults['metrics_window']:g}"),
        ("--steady-start", "steady_start", f"{defaults['steady_start']:g}"),
        ("--max-gather", "max_gather", f"{defaults['max_gather']:g}"),
        ("--name", "name", defaults["name"]),
    ):
        assert shown in _help_of(serve, by_option[option]), (option, field)
    methods = _help_of(serve, by_option["--methods"])
    assert all(word in methods for word in ("study", "all", "delayed"))
    tune = _commands()["tune"]
    for option in ("--quantity", "--source"):
        action = next(a for a in tune._actions if option in a.option_strings)
        assert len(_help_of(tune, action)) > 20, option


def test_top_level_help_and_version():
    from importlib.metadata import version

    from service.cli import DESCRIPTION

    out = subprocess.run(derivscope_cmd("--help"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert " ".join(DESCRIPTION.split()[:6]) in " ".join(out.stdout.split())
    assert "dispatch" not in out.stdout
    ver = subprocess.run(derivscope_cmd("--version"), capture_output=True, text=True, timeout=60)
    assert ver.returncode == 0 and ver.stdout.strip() == f"derivscope {version('derivscope')}"


def test_help_does_not_load_the_estimators():
    code = (
        "import sys; from service.cli import build_parser; build_parser(); "
        "heavy = [m for m in ('estimators', 'numba', 'rerun', 'scipy') if m in sys.modules]; "
        "print(','.join(heavy))"
    )
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"building the parser imported {out.stdout.strip()}"


# --- rig --json, the demo's summary -------------------------------------------------------


def test_rig_json_prints_one_summary_line(port):
    import re

    from .procs import running

    cmd = derivscope_cmd(
        "rig",
        "--rigs",
        "2",
        "--duration",
        "0.5",
        "--speed",
        "0",
        "--batch",
        "10",
        "--wait",
        "0",
        "--json",
        "--connect",
        f"tcp/127.0.0.1:{port}",
    )
    with running(cmd) as proc:
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    (line,) = out.splitlines()  # one line, nothing else on stdout
    row = json.loads(line)
    assert row["schema"] == "derivscope.rig_summary/1"
    assert row["rigs"] == ["rig0", "rig1"]
    assert (row["samples_per_rig"], row["samples"], row["messages"]) == (500, 1000, 100)
    assert row["seconds"] > 0
    said = re.search(r"published (\d+) samples x (\d+) rig\(s\) in (\d+) messages", err)
    assert said, err  # the stderr line stays, with the same figures
    n, rigs, messages = map(int, said.groups())
    assert (n, n * rigs, messages) == (row["samples_per_rig"], row["samples"], row["messages"])


def test_the_demo_summary_says_what_it_counts():
    from service.commands.demo import summary

    status = {
        "methods": ["backward", "three_point", "algebraic", "sliding_mode"],
        "samples_in": 20000,
        "messages_in": 2000,
        "estimates_out": 631 * 4,
        "rejected": {"overload": 0, "bad_payload": 1},
        "latency_ms": {"p50": 0.5, "p99": 2.0},
    }
    text = summary(status)
    assert "20000 samples in 2000 position messages" in text
    assert "estimated by 4 methods (80000 estimates)" in text
    assert "sent in 631 estimates messages" in text
    assert "queued together" in text and "rejected 1" in text


# --- a failed start stops its children quietly ---------------------------------------


def _failed_start(*argv: str, timeout: float = 120) -> str:
    """stderr of a `serve` that must fail at start: exit 2, no traceback, and nothing of
    its process group left running."""
    from service.core.processes import process_group

    from .procs import running, wait_until

    with running(derivscope_cmd("serve", "--status-interval", "0", *argv)) as proc:
        _, err = proc.communicate(timeout=timeout)
        # (multiprocessing's resource tracker ends once its parent has: a moment later)
        gone = wait_until(lambda: not _running_in(process_group(proc.pid)), 10)
    assert proc.returncode == 2, err
    assert "Traceback" not in err, err
    assert gone, f"processes left running: {_running_in(process_group(proc.pid))}"
    return err


def _running_in(pids: list[int]) -> list[int]:
    """The processes of ``pids`` that still run (a zombie has ended)."""
    from pathlib import Path

    out = []
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            out.append(pid)
    return out


def test_serve_with_a_missing_zenoh_config_fails_quietly(tmp_path, port):
    missing = tmp_path / "missing.json5"
    err = _failed_start("--zenoh-config", str(missing), "--rrd", str(tmp_path / "a.rrd"))
    assert f"derivscope: error: --zenoh-config {missing}: no such file" in err


def test_serve_with_a_broken_zenoh_config_fails_quietly(tmp_path):
    broken = tmp_path / "broken.json5"
    broken.write_text("{ listen: ")
    err = _failed_start("--zenoh-config", str(broken), "--rrd", str(tmp_path / "a.rrd"))
    assert f"derivscope: error: --zenoh-config {broken}: " in err


def test_serve_on_a_port_taken_fails_quietly(tmp_path, port):
    import socket
    from concurrent.futures import ThreadPoolExecutor

    with socket.socket() as taken, ThreadPoolExecutor(2) as pool:
        taken.bind(("127.0.0.1", port))
        taken.listen()
        # (the two refused starts side by side: each a process of its own)
        zenoh_port = ["--listen", f"tcp/127.0.0.1:{port}", "--rrd", str(tmp_path / "a.rrd")]
        grpc = ["--listen", "tcp/127.0.0.1:0", "--rerun-server", str(port)]
        refused = [pool.submit(_failed_start, *argv) for argv in (zenoh_port, grpc)]
        err = refused[0].result()
        assert "derivscope: error: cannot open a Zenoh session" in err and "in use" in err
        err = refused[1].result()
        assert f"derivscope: error: --rerun-server {port} on 127.0.0.1: " in err


def test_serve_whose_name_is_taken_stops_its_recording_quietly(tmp_path, port):
    from .procs import running, wait_until

    listen = f"tcp/127.0.0.1:{port}"
    first = derivscope_cmd(
        "serve", "--listen", listen, "--rrd", str(tmp_path / "a.rrd"), "--status-interval", "0"
    )
    with running(first) as svc:
        assert wait_until(lambda: _answers(listen), 60), "the first service did not start"
        err = _failed_start(
            "--listen", "tcp/127.0.0.1:0", "--connect", listen, "--rrd", str(tmp_path / "b.rrd")
        )
        assert "a member named 'derivscope' is already in group 'derivscope'" in err
        assert svc.poll() is None  # the first one serves on


def _answers(connect: str) -> bool:
    """Whether `derivscope status` (run in this process) gets an answer at ``connect``."""
    from .procs import derivscope_main

    proc = derivscope_main("status", "--json", "--timeout", "1", "--connect", connect)
    return proc.returncode == 0


@pytest.mark.parametrize("argv", [["serve", "--work", "2"], ["bench", "service", "--step", "5"]])
def test_an_abbreviated_option_is_refused(argv, capsys):
    # serve --workers hands its own options on to its members by their full names: an
    # abbreviation would reach each member and start members of its own
    assert main(argv) == 2
    assert "unrecognized arguments" in capsys.readouterr().err


@pytest.mark.parametrize("given", [None, "3"])
def test_the_command_line_runs_one_openblas_thread_unless_the_environment_says(given):
    """Set before numpy loads (a second thread's spinning waits cost as much CPU again on
    the estimators' small matrices); a value the user gave is kept."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if given is not None:
        env["OPENBLAS_NUM_THREADS"] = given
    code = (
        "import sys, os, service.cli; "
        "print(os.environ['OPENBLAS_NUM_THREADS'], 'numpy' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.split() == [given or "1", "False"], out.stderr
