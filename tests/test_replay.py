"""Replay of recorded rigs: good files stream each sample at its own time; a bad line is
named with its line (row) and skipped; a file that cannot be read is named."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from plant.sources import ReplaySource


def _frame(n=50, h=1e-3):
    t = np.arange(n) * h + 12.0  # a recording rarely starts at 0
    return pd.DataFrame({"t": t, "y": 0.01 * np.sin(t), "truth_y": t, "truth_v": t, "truth_a": t})


@pytest.mark.parametrize("ext", ["csv", "parquet"])
def test_replay_streams_the_file(tmp_path, ext):
    df = _frame()
    path = tmp_path / f"bench_a.{ext}"
    df.to_csv(path, index=False) if ext == "csv" else df.to_parquet(path)
    logs: list[str] = []
    src = ReplaySource(path=path, log=logs.append)
    assert src.rig_ids == ["bench_a"] and src.h == pytest.approx(1e-3)
    got = [b for bs in src.batches(7) for b in bs]
    np.testing.assert_array_equal(np.concatenate([b.y for b in got]), df["y"].to_numpy())
    assert [b.seq for b in got] == list(range(0, 50, 7))
    assert got[0].analytic is None and got[0].truth is not None
    # each sample at its own time, re-based to the first
    np.testing.assert_array_equal(np.concatenate([b.t for b in got]), df["t"].to_numpy() - 12.0)
    np.testing.assert_array_equal(np.concatenate([b.truth.v for b in got]), df["t"].to_numpy())
    assert logs[-1].startswith(f"bench_a.{ext}: 50 samples over 49 ms")
    assert "nominal period h = 1 ms (the median step); t = 0 s is the log's 12.0 s" in logs[-1]


def _write(tmp_path, df, name="rec.csv"):
    path = tmp_path / name
    df.to_csv(path, index=False)
    return path


def test_missing_column(tmp_path):
    path = _write(tmp_path, _frame().drop(columns=["y"]))
    with pytest.raises(ValueError, match=r"missing column\(s\) \['y'\]"):
        ReplaySource(path=path)


def test_partial_optional_group(tmp_path):
    path = _write(tmp_path, _frame().drop(columns=["truth_a"]))
    with pytest.raises(ValueError, match="truth needs all of"):
        ReplaySource(path=path)


@pytest.mark.parametrize("ext", ["csv", "parquet"])
def test_a_bad_value_is_named_with_its_line_or_row_and_skipped(tmp_path, ext):
    """Text logs name the line (from 1, the header being line 1), tables the row (from 0)."""
    df = _frame().astype({"y": str})  # (a table's column holds one type)
    df.loc[17, "y"] = "inf"
    df.loc[3, "y"] = "oops"
    path = tmp_path / f"rec.{ext}"
    df.to_csv(path, index=False) if ext == "csv" else df.to_parquet(path)
    logs: list[str] = []
    src = ReplaySource(path=path, log=logs.append)
    where = (lambda row: f"line {row + 2}") if ext == "csv" else (lambda row: f"row {row}")
    assert logs[:3] == [
        f"rec.{ext}: {where(3)}: values: y is not a number ('oops'); skipped",
        f"rec.{ext}: {where(17)}: values: y is not finite ('inf'); skipped",
        f"rec.{ext}: refused 2 line(s): 2 values",
    ]
    (b,) = src.read(100)
    keep = df.drop(index=[3, 17])
    np.testing.assert_array_equal(b.t, keep["t"].to_numpy(dtype=float) - 12.0)
    np.testing.assert_array_equal(b.y, keep["y"].to_numpy(dtype=float))
    assert b.seq == 0 and len(b) == 48  # seq counts the samples: no gap for a skipped line


def test_time_that_repeats_or_goes_back_is_named_and_skipped(tmp_path):
    df = _frame()
    df.loc[20, "t"] = df.loc[18, "t"]  # before row 19's time: goes back
    df.loc[31, "t"] = df.loc[30, "t"]  # repeats
    logs: list[str] = []
    src = ReplaySource(path=_write(tmp_path, df), log=logs.append)
    t18, t19, t30 = (float(df.loc[i, "t"]) for i in (18, 19, 30))
    assert logs[:2] == [
        f"rec.csv: line 22: time: t = {t18!r} s goes back from the previous sample's "
        f"{t19!r} s; skipped",
        f"rec.csv: line 33: time: t = {t30!r} s repeats the previous sample's time; skipped",
    ]
    (b,) = src.read(100)
    np.testing.assert_array_equal(b.t, df["t"].drop(index=[20, 31]).to_numpy() - 12.0)


def test_non_uniform_time_streams_as_it_is(tmp_path):
    df = _frame()
    df.loc[30:, "t"] += 0.5e-3  # one step of 1.5 ms
    df.loc[40:, "t"] += 0.3  # a pause
    src = ReplaySource(path=_write(tmp_path, df), log=lambda m: None)
    (b,) = src.read(100)
    np.testing.assert_array_equal(b.t, df["t"].to_numpy() - 12.0)
    assert src.h == pytest.approx(np.median(np.diff(b.t)), rel=1e-8) and len(b) == 50


def test_a_given_h_is_the_nominal_period(tmp_path):
    path = _write(tmp_path, _frame())
    src = ReplaySource(path=path, h=0.002, log=lambda m: None)
    assert src.h == 0.002 and src.read(5)[0].h == 0.002
    with pytest.raises(ValueError, match=r"--h must be in \[1e-06, 1\] s, got 2"):
        ReplaySource(path=path, h=2)


def test_a_log_in_ms_read_as_seconds_is_named(tmp_path):
    df = _frame()
    df["t"] *= 1e4  # steps of 10 "s": beyond any sampling period
    with pytest.raises(ValueError, match=r"the median step, 10 s, .*is the time in ms\?"):
        ReplaySource(path=_write(tmp_path, df))


def test_too_few_samples_and_jsonl(tmp_path):
    with pytest.raises(ValueError, match=r"1 sample\(s\) read, a replay needs at least 2"):
        ReplaySource(path=_write(tmp_path, _frame(n=1)))
    (tmp_path / "rec.jsonl").write_text('{"t": 0, "y": 0}\n')
    with pytest.raises(ValueError, match="--source stdin --format jsonl < rec.jsonl"):
        ReplaySource(path=tmp_path / "rec.jsonl")


def test_missing_file_and_bad_rig_id(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        ReplaySource(path=tmp_path / "nope.csv")
    with pytest.raises(ValueError, match="rig id"):
        ReplaySource(path=_write(tmp_path, _frame()), rig_id="a/b")
