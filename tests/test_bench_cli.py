"""`derivscope bench` as sub-commands: each with its own options only, checked at parse
time, the old spellings refused by name; every bench's figures as JSON lines and as a
markdown table (parsed back here); a rig publisher's summary read from its JSON line."""

from __future__ import annotations

import io
import json
import math
import subprocess

import pytest

from service.bench import launch, rig
from service.bench.report import Column, Format, Table, markdown
from service.cli import build_parser, main
from service.core import messages, zenoh_session

from .markdown import tables
from .procs import derivscope_main, running


def _bench(*args: str) -> subprocess.CompletedProcess:
    """`derivscope bench ARGS` run in this process (its output is what is checked here,
    not a Python start of its own)."""
    return derivscope_main("bench", *args)


def _json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines()]


# --- the options ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["estimators", "--overload", "5"], "unrecognized arguments: --overload 5"),
        (["rig", "--step-seconds", "3"], "unrecognized arguments: --step-seconds"),
        (["tune", "--noise", "0.01"], "--noise: use --noise-levels"),
        (["tune", "--noise-levels", "0.5"], "invalid choice: 0.5"),
        (
            ["rig", "--feedback", "backward H=0.005"],
            "separate words: --feedback backward H=0.005",
        ),
        (["estimators", "--json", "--markdown"], "not allowed with argument --json"),
        (["estimators", "--repeat", "0"], "argument --repeat: 0 is out of range"),
        (["rig", "--seconds", "-1"], "argument --seconds: -1 is out of range"),
        (["service", "--step-seconds", "0"], "argument --step-seconds: 0 is out of range"),
        (["service", "--workers", "0"], "argument --workers: 0 is out of range"),
        (["service", "--offline", "--rigs", "5"], "runs the worker alone: not --rigs"),
        (["service", "--seconds", "3"], "--seconds is --offline's"),
        (["service", "--overload", "9", "--workers", "2"], "--overload is one run"),
        (["service", "--latency-only", "--rigs", "5"], "--latency-only is one run"),
        (["service", "--offline", "--latency-only"], "runs the worker alone: not --latency-only"),
        (["nosuch"], "invalid choice: 'nosuch'"),
    ],
)
def test_each_bench_takes_its_own_options_only(argv, said, capsys):
    try:
        code = main(["bench", *argv])
    except SystemExit as exc:  # argparse's own refusal
        code = exc.code
    out = capsys.readouterr()
    assert code == 2 and said in out.err, out.err
    assert out.out == ""


# --- the figures ------------------------------------------------------------------------


def test_bench_estimators_as_json_and_as_markdown():
    args = ("estimators", "--methods", "backward", "algebraic", "--samples", "12000")
    proc = _bench(*args, "--repeat", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    rows = _json_lines(proc.stdout)
    modes = {(r["method"], r["mode"], r["channels"]) for r in rows}
    assert ("numpy_copy", "batch", 64) in modes and ("backward", "stream", 1) in modes
    assert ("algebraic[T=2000h]", "python_loop", 1) in modes
    assert all(r["samples_per_s"] > 0 for r in rows)
    assert all(r["vs_copy"] > 0 for r in rows if r["mode"] == "batch" and "vs_copy" in r)
    md = _bench(*args, "--repeat", "1", "--markdown")
    assert md.returncode == 0, md.stderr
    (table,) = tables(md.stdout)
    assert [r["method"] for r in table] == [
        "numpy_copy",
        "backward",
        "algebraic",
        "algebraic[T=2000h]",
    ]
    for r in table[1:]:  # every method has all four figures
        figures = [float(v) for k, v in r.items() if k != "method"]
        assert len(figures) == 4 and all(f > 0 for f in figures), r
    assert table[0]["stream (us per 10 samples)"] == "-"  # a copy has no stream
    assert "batch 64 ch (M samples/s)" in table[0]


def test_bench_rig_as_markdown_and_json():
    md = _bench("rig", "--rigs", "1", "2", "--seconds", "0.2", "--markdown")
    assert md.returncode == 0, md.stderr
    (table,) = tables(md.stdout)
    assert [int(r["rigs"]) for r in table] == [1, 2]
    assert all(float(r["x real time"]) > 0 for r in table)
    assert {r["loop on"] for r in table} == {"the true state (open)"}
    assert {float(r["h (ms)"]) for r in table} == {1.0}
    js = _bench(
        "rig", "--rigs", "1", "--seconds", "0.2", "--feedback", "backward", "H=0.005", "--json"
    )
    assert js.returncode == 0, js.stderr
    (row,) = _json_lines(js.stdout)
    assert row["feedback"] == "backward H=0.005" and row["rigs"] == 1
    assert row["x_realtime"] == pytest.approx(row["simulated_s"] / row["wall_s"])
    # without --json the bench prints its text table: the same run's, the loop named in it
    args = build_parser().parse_args(["bench", "rig", "--feedback", "backward", "H=0.005"])
    assert args.format is Format.TEXT
    text = rig.report([row], Format.TEXT).splitlines()
    assert len(text) == 2 and "backward H=0.005" in text[1]


def test_bench_service_offline_as_json_and_as_markdown():
    """One run's JSON lines, and the markdown tables the bench prints for the same figures
    (the bench takes seconds a run: its markdown is rendered from the run's parsed rows)."""
    import numpy as np

    from service.bench import offline

    js = _bench("service", "--offline", "--seconds", "0.5", "--json")
    assert js.returncode == 0, js.stderr
    lines = _json_lines(js.stdout)
    (fit,) = [r for r in lines if "per_rig_pass_us" in r]
    rows = [r for r in lines if r.get("mode") in ("estimate", "estimate+record")]
    lab = [r for r in lines if r.get("mode") == "lab"]
    assert [(r["rigs"], r["banks"]) for r in lab] == [
        (k, banks) for k in (1, 10, 60) for banks in ("own", "shared")
    ]
    assert all(r["us_per_rig_pass"] > 0 and r["methods"] == rows[0]["methods"] for r in lab)
    assert [r["mode"] for r in rows] == ["estimate"] * 5 + ["estimate+record"]
    assert [r["messages_per_pass"] for r in rows] == [1, 2, 5, 10, 20, 1]
    assert all(r["us_per_message"] > 0 and r["batch"] == 10 for r in rows)
    for r in rows:  # 0.5 s at 1 kHz in batches of 10: 50 messages
        assert r["x_realtime"] == pytest.approx(0.5 / (50 * r["us_per_message"] * 1e-6))
    # the fit: us per message = per rig and pass / k + per message, least squares
    k = np.array([r["messages_per_pass"] for r in rows[:5]], dtype=float)
    us = np.array([r["us_per_message"] for r in rows[:5]])
    want = np.linalg.lstsq(np.stack((1 / k, np.ones(5)), 1), us)[0]
    assert [fit["per_rig_pass_us"], fit["per_message_us"]] == pytest.approx(want, abs=0.051)
    table, fitted, labs = tables(offline.report(lines, Format.MARKDOWN))
    assert [r["banks"] for r in labs] == ["own", "shared"] * 3
    assert [r["mode"] for r in table] == ["estimate"] * 5 + ["estimate+record"]
    assert {r["methods"] for r in table} == {str(rows[0]["methods"])}
    assert all(float(r["us per message"]) > 0 and float(r["x real time"]) > 0 for r in table)
    for r, row in zip(table, rows, strict=True):  # each cell the run's own figure
        assert r["us per message"] == f"{row['us_per_message']:.0f}"
        assert r["x real time"] == f"{row['x_realtime']:.1f}"
    for r, row in zip(labs, lab, strict=True):
        assert int(r["rigs per pass"]) == row["rigs"]
        assert r["us per rig and pass (1 message)"] == f"{row['us_per_rig_pass']:.0f}"
    assert fitted == [
        {
            "us per rig and pass": f"{fit['per_rig_pass_us']:.0f}",
            "us per message": f"{fit['per_message_us']:.0f}",
        }
    ]


# --- the shared table and the rigs' summaries -------------------------------------------


def test_a_table_streams_its_rows_in_each_format():
    cols = [Column("name", "name"), Column("x (ms)", lambda r: r["x"] * 1e3, ".1f")]
    rows = [{"name": "a|b", "x": 0.0123}, {"name": "c", "x": math.nan}]
    out = {}
    for fmt in Format:
        buf = io.StringIO()
        table = Table(cols, fmt, buf)
        for r in rows:
            table.add(r)
        out[fmt] = buf.getvalue()
    assert tables(out[Format.MARKDOWN]) == [
        [{"name": "a\\|b", "x (ms)": "12.3"}, {"name": "c", "x (ms)": "-"}]
    ]
    assert out[Format.MARKDOWN] == markdown(rows, cols) + "\n"
    assert [json.loads(line)["name"] for line in out[Format.JSON].splitlines()] == ["a|b", "c"]
    text = out[Format.TEXT].splitlines()
    assert text[0].split() == ["name", "x", "(ms)"] and text[1].split() == ["a|b", "12.3"]


def test_a_rig_publishers_summary_is_read_from_its_json_line(tmp_path):
    """`rig --json` (nobody listening: --wait 0) ends with one summary line on stdout,
    which the live benches count their samples from."""
    import contextlib

    port = zenoh_session.free_port()
    cmd = launch.rig_cmds(port, 2, 0.3, batch=10)[0]
    cmd[cmd.index("--wait") + 1] = "0"
    cmd[cmd.index("--speed") + 1] = "0"
    with contextlib.ExitStack() as stack:
        pub = launch.Publisher(
            stack.enter_context(launch.logged(cmd, tmp_path, "rigs")), tmp_path / "rigs.log"
        )
        summary = pub.summary(timeout=120)
    assert summary["schema"] == messages.RIG_SUMMARY_SCHEMA
    assert summary["rigs"] == ["rig0", "rig1"] and summary["samples_per_rig"] == 300
    assert summary["samples"] == 600 and summary["messages"] == 60
    assert summary["seconds"] >= 0
    assert launch.samples_published([]) == 0
    with running(["true"]) as proc:
        with pytest.raises(RuntimeError, match="printed no derivscope.rig_summary/1 line"):
            launch.Publisher(proc, tmp_path / "none.log").summary()
