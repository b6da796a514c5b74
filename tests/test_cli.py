"""The command line: options reach the objects they describe, bad ones are named."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from service.cli import build_parser, main, make_source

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
        (["demo", "--rigs", "0"], "--rigs must be in"),
        (["demo", "--h", "0"], "h must"),
        (["demo", "--h", "0.0025"], "must be an integer multiple of the control period"),
        (["demo", "--methods", "nope"], "unknown method 'nope'"),
        (["demo", "--param", "backward.H=-1"], "method 'backward'"),
        (["rig", "--source", "replay"], "needs --file"),
        (["rig", "--batch", "0", "--wait", "0", "--duration", "0.01"], "--batch must"),
        (["serve", "--config", "/nonexistent.toml"], "no such file"),
        (["serve", "--group", "bad/group"], "group name must match"),
        (["serve", "--workers", "2", "--serve"], "--serve hosts one gRPC server"),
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
    with pytest.raises(SystemExit) as exc:
        main(["rig", "--control-h", "fast"])
    assert exc.value.code == 2
    assert "expected seconds or 'same', got 'fast'" in capsys.readouterr().err


def test_every_command_is_wired():
    import argparse

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    names = "bench rig serve router status variant demo view study tune analyze".split()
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
