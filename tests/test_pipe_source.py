"""A rig piped in (`rig --source stdin`), and a publisher written with zenoh and json only."""

from __future__ import annotations

import io
import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plant.pipe_source import PipeSource

from .procs import derivscope_cmd, running, status_json

ROOT = Path(__file__).resolve().parents[1]


def _read_all(src: PipeSource, n: int = 10) -> list:
    out = []
    while batch := src.read(n):
        out += batch
    return out


def test_samples_keep_their_own_times_and_bad_lines_are_named_and_skipped():
    text = (
        "t,y\n0.0,0.001\n0.001,0.002\nbad,3\n0.002,nan\n0.003,0.004\n"
        "0.0009,0.1\n0.006,0.007\n0.00655,1\n0.007,0.008\n0.007,0.009\n1,2,3\n"
    )
    logs: list[str] = []
    src = PipeSource(1e-3, "csv", stream=io.StringIO(text), log=logs.append)
    batches = _read_all(src, 4)
    assert [(b.seq, b.h) for b in batches] == [(0, 1e-3), (4, 1e-3)]  # seq counts the samples
    np.testing.assert_array_equal(
        np.concatenate([b.t for b in batches]), [0.0, 0.001, 0.003, 0.006, 0.00655, 0.007]
    )
    np.testing.assert_array_equal(
        np.concatenate([b.y for b in batches]), [0.001, 0.002, 0.004, 0.007, 1.0, 0.008]
    )
    said = "\n".join(logs)
    assert "stdin: nominal period h = 1 ms (--h)" in said
    assert "stdin: line 4: values: t is not a number ('bad'); skipped" in said
    assert "stdin: line 5: values: y is not finite ('nan')" in said
    assert "line 7: time: t = 0.0009 s goes back from the previous sample's 0.003 s" in said
    assert "line 11: time: t = 0.007 s repeats the previous sample's time; skipped" in said
    assert "line 12: columns: 3 values, the header has 2" in said
    assert src.summary() == (
        "12 line(s) read, 6 sample(s); refused: 1 columns, 2 time, 2 values; steps 450 us .. 3 ms"
    )


def test_without_h_the_median_of_the_first_steps_is_the_nominal_period():
    """The first INFER_STEPS steps are read ahead, then published with the rest."""
    from plant.log_reader import INFER_STEPS

    steps = np.tile([0.004, 0.005, 0.009], 40)  # median of the first 50: 5 ms
    t = np.concatenate([[0.0], np.cumsum(steps)])
    text = "".join(f"{ti!r},{i}\n" for i, ti in enumerate(t.tolist()))  # (headerless: t, y)
    logs: list[str] = []
    src = PipeSource(None, stream=io.StringIO(text), log=logs.append)
    batches = _read_all(src, 7)
    assert src.h == 0.005 == pytest.approx(np.median(np.diff(t[: INFER_STEPS + 1])), rel=1e-12)
    assert {b.h for b in batches} == {0.005}
    np.testing.assert_array_equal(np.concatenate([b.t for b in batches]), t)
    np.testing.assert_array_equal(np.concatenate([b.y for b in batches]), np.arange(len(t)))
    assert "stdin: nominal period h = 5 ms (median of the first 50 steps)" in logs
    assert "stdin: time re-based: t = 0 s is the log's 0.0 s (its first sample)" in logs
    few = PipeSource(None, stream=io.StringIO("0,1\n"), log=logs.append)
    assert few.read(10) == [] and "1 sample(s): no step to infer the nominal period" in logs[-1]


def test_jsonl_with_the_references_and_time_rebased_to_the_first_sample():
    rows = [
        {"t": 100.0 + i * 0.01, "y": 0.1 * i, "truth_y": 0.1 * i, "truth_v": 1.0, "truth_a": 0.0}
        for i in range(25)
    ]
    text = "\n".join(json.dumps(r) for r in rows) + "\n[1]\n"
    logs: list[str] = []
    batches = _read_all(PipeSource(0.01, "jsonl", "daq1", io.StringIO(text), logs.append))
    assert sum(len(b) for b in batches) == 25 and batches[0].rig == "daq1"
    assert batches[0].t[0] == 0.0 and batches[0].truth is not None and batches[0].analytic is None
    np.testing.assert_array_equal(
        np.concatenate([b.t for b in batches]), [r["t"] - 100.0 for r in rows]
    )
    np.testing.assert_array_equal(np.concatenate([b.truth.v for b in batches]), np.ones(25))
    assert [m for m in logs if "line" in m] == [
        "stdin: line 26: not JSON: expected an object with t and y; skipped"
    ]


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="--h must be in"):
        PipeSource(0.0, stream=io.StringIO(""))
    with pytest.raises(ValueError, match="--format must be one of csv, jsonl"):
        PipeSource(1e-3, "xml", stream=io.StringIO(""))
    with pytest.raises(ValueError, match="rig id"):
        PipeSource(1e-3, rig_id="a b", stream=io.StringIO(""))


def _status(listen: str) -> dict:
    return status_json(listen)["members"][0]["rigs"]


def test_a_program_piped_into_rig_and_a_plain_zenoh_publisher_are_served(tmp_path, port):
    """Real processes: a generator piped into `derivscope rig --source stdin`, and the
    minimal publisher of plant/README.md (zenoh and json only), each estimated by `serve`."""
    listen = f"tcp/127.0.0.1:{port}"
    gen = (
        "import math, sys\n"
        "print('t,y')\n"
        "for i in range(1500):\n"
        "    print(f'{i * 1e-3},{0.04 * math.sin(math.pi * i * 1e-3)}', flush=i % 100 == 0)\n"
        "    if i == 700: print('oops,0.1')\n"
    )
    (tmp_path / "gen.py").write_text(gen)
    readme = (ROOT / "plant" / "README.md").read_text()
    block = re.search(r"```python\n(# minimal publisher.*?)```", readme, re.S)
    assert block, "plant/README.md's minimal publisher"
    (tmp_path / "minimal.py").write_text(block.group(1).replace("127.0.0.1:7447", listen[4:]))
    serve = derivscope_cmd("serve", "--listen", listen, "--name", "pipes", "--methods", "backward")
    with running(serve) as svc:
        gen_cmd = [sys.executable, str(tmp_path / "gen.py")]
        with running(gen_cmd, stderr=subprocess.DEVNULL) as gen_proc:
            rig = derivscope_cmd("rig", "--source", "stdin", "--h", "0.001", "--connect", listen)
            with running(rig, stdin=gen_proc.stdout) as pub:
                _, err = pub.communicate(timeout=120)
        assert pub.returncode == 0, err
        assert "line 703: values: t is not a number ('oops')" in err
        assert "input: 1502 line(s) read, 1500 sample(s); refused: 1 values; steps" in err
        with running([sys.executable, str(tmp_path / "minimal.py")]) as minimal:
            _, err = minimal.communicate(timeout=120)
        assert minimal.returncode == 0, err
        rigs = _status(listen)
        assert rigs["stdin"]["samples"] == 1500 and rigs["stdin"]["rejected"] == {}
        assert rigs["bench1"]["samples"] == 2000 and rigs["bench1"]["rejected"] == {}
        svc.send_signal(signal.SIGTERM)
        svc.communicate(timeout=60)
