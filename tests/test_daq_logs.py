"""Real rigs' logs as DAQs write them (`rig --source replay|stdin`): each sample at its own
time, any delimiter, a header or none, columns by name or index, units; the lines that
cannot be used named and skipped, the same by both sources; bad specs are usage errors."""

from __future__ import annotations

import dataclasses
import io
import json
import subprocess
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from plant import wire
from plant.log_reader import (
    INFER_STEPS,
    Columns,
    Delimiter,
    LayoutError,
    LengthUnit,
    LogLayout,
    LogReader,
    TimeUnit,
    Units,
    duration_text,
    parse_units,
)
from plant.pipe_source import PipeSource
from plant.sources import ReplaySource
from plant.wire import PositionBatch
from service.cli import build_parser, main
from service.commands.sources import make_source
from service.core.zenoh_session import free_port

from .procs import derivscope_cmd, loaded_by, running, wait_until
from .test_rig_publisher import Collector

MS_MM = LogLayout(units=Units(TimeUnit.MS, LengthUnit.MM))
H_DAQ = 16.7  # ms, the logging loop's nominal period
PAUSES = {1500: 304.25, 3100: 297.5}  # step index -> ms: the loop stalled twice


def daq_log(n: int = 4183, seed: int = 3) -> tuple[str, np.ndarray, np.ndarray]:
    """A PC logging loop's log as it writes it: tab-separated, no header, time in ms on an
    epoch-style clock, position in mm; steps wandering between 0.6 h and 1.8 h and two
    pauses of ~0.3 s. Returns the text and the times (s, re-based) and positions (m)
    that its cells hold."""
    rng = np.random.default_rng(seed)
    steps = rng.uniform(0.6, 1.8, n - 1) * H_DAQ
    for i, ms in PAUSES.items():
        if i < len(steps):
            steps[i] = ms
    t_ms = 1_712_345_678_000.0 + np.concatenate([[0.0], np.cumsum(steps)])
    y_mm = 40 * np.sin(2 * np.pi * 0.5 * (t_ms - t_ms[0]) / 1e3) + rng.normal(0, 0.01, n)
    lines = [f"{t:.3f}\t{y:.4f}" for t, y in zip(t_ms, y_mm, strict=True)]
    cells = np.array([[float(c) for c in line.split("\t")] for line in lines])
    return "\n".join(lines) + "\n", (cells[:, 0] - cells[0, 0]) / 1e3, cells[:, 1] / 1e3


def _read_all(src, n: int = 25) -> list:
    out = []
    while batch := src.read(n):
        out += batch
    return out


def _joined(batches) -> PositionBatch:
    """The batches a pipe gave, as one (it may hand its lines over in several)."""
    assert batches, "nothing was read"
    t, y = _stream(batches)
    return dataclasses.replace(batches[0], t=t, y=y)


def _stream(batches) -> tuple[np.ndarray, np.ndarray]:
    assert [b.seq for b in batches] == np.cumsum([0] + [len(b) for b in batches[:-1]]).tolist()
    return np.concatenate([b.t for b in batches]), np.concatenate([b.y for b in batches])


def test_a_daq_log_replays_every_sample_at_its_own_time(tmp_path):
    text, t, y = daq_log()
    path = tmp_path / "pneumatic.tsv"
    path.write_text(text)
    logs: list[str] = []
    src = ReplaySource(path=path, layout=MS_MM, log=logs.append)
    got_t, got_y = _stream(_read_all(src))
    np.testing.assert_array_equal(got_t, t)  # exactly: (t - t_0) / 1000 of the cells
    np.testing.assert_array_equal(got_y, y)
    assert src.total == len(t) == 4183 and got_t[0] == 0.0
    assert np.sort(np.diff(got_t))[-2:] == pytest.approx(
        np.sort(list(PAUSES.values())) / 1e3, abs=1e-6
    )
    assert src.h == pytest.approx(np.median(np.diff(t)), rel=1e-8)
    assert all("refused" not in m and "skipped" not in m for m in logs)
    assert logs == [
        f"pneumatic.tsv: 4183 samples over {duration_text(t[-1])}, steps "
        f"{duration_text(np.diff(t).min())} .. 304 ms; nominal period h = "
        f"{duration_text(src.h)} (the median step); t = 0 s is the log's "
        "1712345678000.0 ms (its first sample)"
    ]


def test_a_daq_log_piped_in_keeps_every_sample_and_infers_h_from_its_first_steps():
    text, t, y = daq_log()
    logs: list[str] = []
    src = PipeSource(None, stream=io.StringIO(text), log=logs.append, layout=MS_MM)
    batches = _read_all(src, 10)
    got_t, got_y = _stream(batches)
    np.testing.assert_array_equal(got_t, t)
    np.testing.assert_array_equal(got_y, y)
    h = np.median(np.diff(t[: INFER_STEPS + 1]))
    assert src.h == pytest.approx(h, rel=1e-8) and {b.h for b in batches} == {src.h}
    assert (
        f"stdin: nominal period h = {duration_text(src.h)} (median of the first 50 steps)" in logs
    )
    assert src.summary().startswith("4183 line(s) read, 4183 sample(s); refused: none; steps ")


SOURCES = ("replay", "stdin")


def _through_a_rig(source: str, tmp_path) -> tuple[int, str, list[dict], list[Exception]]:
    """`derivscope rig --source SOURCE` of :func:`daq_log`, as the user runs it, on a port
    of its own to a subscriber of the test's: its exit status, its stderr, the position
    messages received (all of them: waited for once the rig has ended), the errors."""
    text, t, _ = daq_log()
    path = tmp_path / "log.csv"  # (tab-separated all the same: the delimiter is detected)
    path.write_text(text)
    port = free_port()
    col = Collector(port)
    try:
        args = ["--file", str(path)] if source == "replay" else []
        cmd = derivscope_cmd(
            *("rig", "--source", source, *args, "--units", "t=ms,y=mm"),
            *("--speed", "0", "--batch", "50", "--connect", f"tcp/127.0.0.1:{port}"),
        )
        with open(path) as stdin, running(cmd, stdin=stdin) as proc:
            _, err = proc.communicate(timeout=120)
        received = lambda: sum(len(m["t"]) for _, m in list(col.messages))  # noqa: E731
        wait_until(lambda: received() >= len(t), 10)  # (the last ones on their way)
    finally:
        col.close()
    return proc.returncode, err, [m for _, m in col.messages], list(col.errors)


@pytest.fixture(scope="module")
def through_rigs(tmp_path_factory) -> dict[str, tuple[int, str, list[dict], list[Exception]]]:
    """Each source's rig process (:func:`_through_a_rig`), the two side by side."""
    with ThreadPoolExecutor(len(SOURCES)) as pool:
        runs = {s: pool.submit(_through_a_rig, s, tmp_path_factory.mktemp(s)) for s in SOURCES}
        return {s: f.result() for s, f in runs.items()}


@pytest.mark.parametrize("source", SOURCES)
def test_a_daq_log_through_a_real_rig_process(through_rigs, source):
    """`derivscope rig` as the user runs it: every sample reaches a subscriber with its time."""
    _, t, y = daq_log()
    code, err, messages, errors = through_rigs[source]
    assert code == 0, err
    assert not errors
    got = [wire.decode_position(json.dumps(m).encode(), m["rig"]) for m in messages]
    assert {b.rig for b in got} == {"log" if source == "replay" else "stdin"}
    got_t, got_y = _stream(sorted(got, key=lambda b: b.seq))
    np.testing.assert_array_equal(got_t, t)
    np.testing.assert_array_equal(got_y, y)
    steps = np.diff(t) if source == "replay" else np.diff(t[: INFER_STEPS + 1])
    assert len({b.h for b in got}) == 1 and got[0].h == pytest.approx(np.median(steps), rel=1e-8)
    said = "the median step" if source == "replay" else "median of the first 50 steps"
    assert f"nominal period h = {duration_text(got[0].h)} ({said})" in err
    assert "t = 0 s is the log's 1712345678000.0 ms" in err


def test_a_replay_at_real_time_keeps_the_pauses(tmp_path, port):
    steps = np.r_[np.full(20, 0.02), 0.6, np.full(20, 0.02)]  # 0.4 s, a 0.6 s pause, 0.4 s
    t = np.concatenate([[0.0], np.cumsum(steps)])
    (tmp_path / "paused.csv").write_text("".join(f"{ti!r},0\n" for ti in t.tolist()))
    col = Collector(port)
    try:
        cmd = derivscope_cmd(
            *("rig", "--source", "replay", "--file", str(tmp_path / "paused.csv")),
            *("--batch", "1", "--connect", f"tcp/127.0.0.1:{port}"),
        )
        with running(cmd) as proc:
            _, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
    finally:
        col.close()
    arrival = {m["seq"]: at for at, m in col.messages}
    assert len(arrival) == len(t)
    pause = arrival[21] - arrival[20]  # sample 21 comes after the pause
    assert 0.5 < pause < 0.8, pause
    assert max(arrival[i + 1] - arrival[i] for i in range(20)) < 0.15


def test_a_given_h_far_from_the_logs_steps_is_said(tmp_path):
    """`--h 0.017` on a log in ms read as seconds: it runs, and says what is likely wrong."""
    text, t, _ = daq_log(200)
    (tmp_path / "log.csv").write_text(text)
    logs: list[str] = []
    src = ReplaySource(path=tmp_path / "log.csv", h=0.017, log=logs.append)
    assert src.h == 0.017
    assert logs[0].startswith("log.csv: its median step, 20.")
    assert logs[0].endswith(
        " s, is far from the nominal period --h 17 ms; is the time in ms? (--units t=ms)"
    )
    logs.clear()
    _read_all(PipeSource(0.017, stream=io.StringIO(text), log=logs.append))
    assert [m for m in logs if "far" in m] == [
        f"stdin: its first step, {duration_text(t[1] * 1e3)}, is far from the nominal period "
        "--h 17 ms; is the time in ms? (--units t=ms)"
    ]
    logs.clear()
    ReplaySource(path=tmp_path / "log.csv", h=0.017, layout=MS_MM, log=logs.append)
    assert not [m for m in logs if "far" in m]


@pytest.mark.parametrize(
    ("sep", "name"),
    [(",", "a.csv"), ("\t", "a.tsv"), (";", "a.csv"), ("   ", "a.txt"), (" \t ", "a.dat")],
)
@pytest.mark.parametrize("header", [True, False])
def test_each_delimiter_with_or_without_a_header(tmp_path, sep, name, header):
    rows = [(0.0, 0.5), (0.01, 0.25), (0.025, -1.5)]
    lines = [f"t{sep}y"] * header + [f"{a}{sep}{b}" for a, b in rows]
    (tmp_path / name).write_text("\n".join(lines) + "\n")
    (b,) = ReplaySource(path=tmp_path / name, log=lambda m: None).read(10)
    assert b.t.tolist() == [0.0, 0.01, 0.025] and b.y.tolist() == [0.5, 0.25, -1.5]
    piped = PipeSource(None, stream=io.StringIO("\n".join(lines)), log=lambda m: None)
    assert np.concatenate([p.t for p in _read_all(piped)]).tolist() == b.t.tolist()


def test_a_given_delimiter_is_used():
    """A header ``t;ms,y;mm`` would make auto-detection split on semicolons."""
    text = "t;ms,y;mm\n0,1\n2,3\n"
    layout = LogLayout(Columns("t;ms", "y;mm"), Delimiter.COMMA, Units(TimeUnit.MS))
    b = _joined(_read_all(PipeSource(None, stream=io.StringIO(text), log=print, layout=layout)))
    assert b.t.tolist() == [0.0, 0.002] and b.y.tolist() == [1.0, 3.0]
    with pytest.raises(LayoutError, match="header: missing column"):
        LogReader(LogLayout(delimiter=Delimiter.TAB)).line("t,y")


def test_columns_by_name_and_by_index(tmp_path):
    by_name = "Time (ms)\tValve (V)\tPosition (mm)\n5\t1.0\t20\n21\t2.0\t21.5\n"
    layout = LogLayout(Columns("Time (ms)", "Position (mm)"), units=MS_MM.units)
    b = _joined(_read_all(PipeSource(None, stream=io.StringIO(by_name), log=print, layout=layout)))
    assert b.t.tolist() == [0.0, 0.016] and b.y.tolist() == [0.02, 0.0215]
    # indices: headerless, and under a header whose names hold spaces between
    # whitespace-separated values (the header is passed over, not counted)
    for text in ("7 5 20\n8 21 21.5\n", "n  Time [ms]  Position [mm]\n7  5  20\n8  21  21.5\n"):
        (tmp_path / "i.txt").write_text(text)
        layout = LogLayout(Columns(1, 2), units=MS_MM.units)
        (b,) = ReplaySource(path=tmp_path / "i.txt", layout=layout, log=print).read(10)
        assert b.t.tolist() == [0.0, 0.016] and b.y.tolist() == [0.02, 0.0215]
    # a table's columns by name or by their order
    import pandas as pd

    pd.DataFrame({"y_mm": [20.0, 21.5], "t_ms": [5.0, 21.0]}).to_parquet(tmp_path / "p.parquet")
    for cols in (Columns("t_ms", "y_mm"), Columns(1, 0)):
        layout = LogLayout(cols, units=MS_MM.units)
        (b,) = ReplaySource(path=tmp_path / "p.parquet", layout=layout, log=print).read(10)
        assert b.t.tolist() == [0.0, 0.016] and b.y.tolist() == [0.02, 0.0215]


@pytest.mark.parametrize(
    ("spec", "per_s", "per_m"),
    [("t=s,y=m", 1.0, 1.0), ("t=ms,y=mm", 1e3, 1e3), ("t=us,y=um", 1e6, 1e6), ("y=µm", 1, 1e6)],
)
def test_units_are_converted_to_si(spec, per_s, per_m):
    cells = [(1234.5, 7.25), (1250.125, -3.5), (1300.0, 0.125)]
    text = "".join(f"{a},{b}\n" for a, b in cells)
    src = PipeSource(
        1e-3, stream=io.StringIO(text), log=print, layout=LogLayout(units=parse_units(spec))
    )
    b = _joined(_read_all(src))
    assert b.t.tolist() == [(a - 1234.5) / per_s for a, _ in cells]
    assert b.y.tolist() == [y / per_m for _, y in cells]


def test_the_references_take_the_units_per_time_unit(tmp_path):
    """In mm and ms, a velocity in mm/ms (m/s), an acceleration in mm/ms^2 (1000 m/s^2)."""
    head = "t,y,truth_y,truth_v,truth_a,analytic_y,analytic_v,analytic_a\n"
    (tmp_path / "r.csv").write_text(head + "0,1,2,3,4,5,6,7\n10,1,2,3,4,5,6,7\n")
    (b,) = ReplaySource(path=tmp_path / "r.csv", layout=MS_MM, log=print).read(2)
    assert (b.truth.y[0], b.truth.v[0], b.truth.a[0]) == (0.002, 3.0, 4000.0)
    assert (b.analytic.y[0], b.analytic.v[0], b.analytic.a[0]) == (0.005, 6.0, 7000.0)
    assert b.t.tolist() == [0.0, 0.01]


BAD_LINES = "0\t1\n16\t2\n16\t3\n12\t4\nnan\t5\n40\tinf\n50\t6\t7\n\n# a note\n60\t8\n"
REFUSED = [
    "line 3: time: t = 16.0 ms repeats the previous sample's time; skipped",
    "line 4: time: t = 12.0 ms goes back from the previous sample's 16.0 ms; skipped",
    "line 5: values: t is not finite ('nan'); skipped",
    "line 6: values: y is not finite ('inf'); skipped",
    "line 7: columns: 3 values, the first line has 2; skipped",
]


def test_both_sources_refuse_the_same_lines_with_their_numbers(tmp_path):
    (tmp_path / "bad.tsv").write_text(BAD_LINES)
    logs: list[str] = []
    (b,) = ReplaySource(path=tmp_path / "bad.tsv", layout=MS_MM, log=logs.append).read(10)
    assert b.t.tolist() == [0.0, 0.016, 0.06] and b.y.tolist() == [0.001, 0.002, 0.008]
    assert logs[:6] == [f"bad.tsv: {m}" for m in REFUSED] + [
        "bad.tsv: refused 5 line(s): 1 columns, 2 time, 2 values"
    ]
    logs.clear()
    src = PipeSource(None, stream=io.StringIO(BAD_LINES), log=logs.append, layout=MS_MM)
    p = _joined(_read_all(src))
    assert p.t.tolist() == b.t.tolist() and p.y.tolist() == b.y.tolist() and p.seq == 0
    assert [m for m in logs if "skipped" in m] == [f"stdin: {m}" for m in REFUSED]


@pytest.mark.parametrize(
    ("text", "layout", "message"),
    [
        ("1,2,3\n", None, "no header and 3 columns: say which"),
        ("a,b\n1,2\n", None, r"header: missing column\(s\) \['t', 'y'\].* has \['a', 'b'\]"),
        ("1,2\n", LogLayout(Columns("time", "y")), "--columns t=time: the log has no header"),
        ("time,pos\n1,2\n", LogLayout(Columns("time", "y")), "--columns y=y: no such column"),
        ("1,2\n", LogLayout(Columns(0, 2)), r"--columns y=2: the log has 2 column\(s\)"),
        ("t,y,truth_y\n1,2,3\n", None, r"header: truth needs all of"),
    ],
)
def test_a_layout_that_cannot_read_the_log_is_named(tmp_path, text, layout, message):
    (tmp_path / "x.csv").write_text(text)
    with pytest.raises(ValueError, match=f"x.csv: line 1: {message}"):
        ReplaySource(path=tmp_path / "x.csv", layout=layout, log=print)
    src = PipeSource(1e-3, stream=io.StringIO(text), log=print, layout=layout)
    with pytest.raises(ValueError, match=f"stdin: line 1: {message}"):
        src.read(10)


def test_options_that_do_not_fit_the_format(tmp_path):
    with pytest.raises(LayoutError, match="jsonl objects have no column order"):
        PipeSource(None, "jsonl", stream=io.StringIO(""), layout=LogLayout(Columns(0, 1)))
    import pandas as pd

    pd.DataFrame({"t": [0.0, 1.0], "y": [0.0, 1.0]}).to_parquet(tmp_path / "p.parquet")
    with pytest.raises(ValueError, match="a delimiter is for text tables, not parquet"):
        ReplaySource(path=tmp_path / "p.parquet", layout=LogLayout(delimiter=Delimiter.TAB))
    obj = '{"time_ms": 5, "pos": 2}\n{"time_ms": 7, "pos": 3}\n'
    layout = LogLayout(Columns("time_ms", "pos"), units=MS_MM.units)
    b = _joined(
        _read_all(PipeSource(None, "jsonl", stream=io.StringIO(obj), log=print, layout=layout))
    )
    assert b.t.tolist() == [0.0, 0.002] and b.y.tolist() == [0.002, 0.003]


def test_the_log_options_reach_the_source(tmp_path):
    text, t, _ = daq_log(200)
    (tmp_path / "log.txt").write_text(text.replace("\t", ";"))
    argv = ["rig", "--source", "replay", "--file", str(tmp_path / "log.txt")]
    argv += ["--columns", "t=0,y=1", "--units", "t=ms,y=mm", "--delimiter", "semicolon"]
    src = make_source(build_parser().parse_args(argv))
    assert src.h == pytest.approx(np.median(np.diff(t)), rel=1e-8)  # not the rig's 1 ms
    np.testing.assert_array_equal(src.read(200)[0].t, t)
    src = make_source(build_parser().parse_args([*argv, "--h", "0.0167"]))
    assert src.h == 0.0167


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--columns", "t=0"], "argument --columns: needs both t and y: t=COL,y=COL"),
        (["--columns", "t=0,z=1"], "argument --columns: unknown key 'z' in 't=0,z=1'"),
        (["--columns", "t=0,y=0"], "argument --columns: t and y are the same column"),
        (["--columns", "t0,y1"], "argument --columns: expected t=COL,y=COL"),
        (["--columns", "t=0,t=1"], "argument --columns: t given twice"),
        (["--units", "t=min"], "argument --units: t takes one of s, ms, us, got 'min'"),
        (["--units", "y=in"], "argument --units: y takes one of m, mm, um, got 'in'"),
        (["--units", "t="], "argument --units: expected t=s|ms|us,y=m|mm|um, got 't='"),
        (["--delimiter", "pipe"], "argument --delimiter: invalid choice: 'pipe'"),
        (["--h", "2"], "--h must be in [1e-06, 1] s, got 2.0"),
    ],
)
def test_bad_log_options_exit_2_with_a_named_error(tmp_path, argv, message, capsys):
    (tmp_path / "a.csv").write_text("t,y\n0,0\n1e-3,0\n")
    assert main(["rig", "--source", "replay", "--file", str(tmp_path / "a.csv"), *argv]) == 2
    assert message in capsys.readouterr().err


def test_a_bad_header_on_stdin_ends_the_rig_with_the_error(port):
    cmd = derivscope_cmd(
        *("rig", "--source", "stdin", "--columns", "t=time,y=pos", "--wait", "0"),
        *("--connect", f"tcp/127.0.0.1:{port}"),
    )
    with running(cmd, stdin=subprocess.PIPE) as proc:
        _, err = proc.communicate("a,b\n1,2\n", timeout=60)
    assert proc.returncode == 2, err
    assert "stdin: line 1: --columns t=time: no such column; the header has ['a', 'b']" in err


def test_tune_refuses_a_free_running_log_saying_what_to_do(tmp_path, capsys):
    text, _, _ = daq_log(600)
    (tmp_path / "log.tsv").write_text(text)
    argv = ["tune", "--file", str(tmp_path / "log.tsv"), "--columns", "t=0,y=1"]
    argv += ["--units", "t=ms,y=mm", "--methods", "backward", "--out", str(tmp_path / "x.toml")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "is not uniformly sampled" in err and "rig --source replay" in err
    assert not (tmp_path / "x.toml").exists()


def test_a_rig_starts_without_pandas_or_scipy_signal():
    """A rig's import chain leaves out pandas (most of 0.4 s at every start; only a
    Parquet replay loads it, when it reads its table) and scipy.signal."""
    imports = ("service.commands.rig", "plant.sources", "plant.publisher")
    assert loaded_by(imports, ("pandas", "scipy.signal")) == set()
