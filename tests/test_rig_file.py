"""Rig description files: the default file round-trips, every bad key is named with its
range, a file changes the bench, several files make a heterogeneous lab."""

from __future__ import annotations

import subprocess
import tomllib

import numpy as np
import pytest

from plant import rig_file
from plant.sources import Lab, SimulatedRig
from service.cli import build_parser, make_source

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
        ("plant = 3\n", "[plant] must be a table"),
        ("[plant\n", "not valid TOML"),
        ("[plant]\np_supply = 1.6e5\np_exhaust = 1.8e5\n", "p_exhaust must be below p_supply"),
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
