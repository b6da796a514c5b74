"""Replay of recorded rigs: good files stream, each kind of bad file is named with its row."""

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
    src = ReplaySource(path=path)
    assert src.rig_ids == ["bench_a"] and src.h == pytest.approx(1e-3)
    got = [b for bs in src.batches(7) for b in bs]
    np.testing.assert_array_equal(np.concatenate([b.y for b in got]), df["y"].to_numpy())
    assert [b.seq for b in got] == list(range(0, 50, 7))
    assert got[0].analytic is None and got[0].truth is not None
    np.testing.assert_allclose(got[1].t, (7 + np.arange(7)) * src.h)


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


def test_nan_row(tmp_path):
    df = _frame()
    df.loc[17, "y"] = np.nan
    with pytest.raises(ValueError, match="row 17: column y is not a finite number"):
        ReplaySource(path=_write(tmp_path, df))


def test_text_in_a_number_column(tmp_path):
    df = _frame().astype({"y": object})
    df.loc[3, "y"] = "oops"
    with pytest.raises(ValueError, match="row 3: column y"):
        ReplaySource(path=_write(tmp_path, df))


def test_non_monotonic_time(tmp_path):
    df = _frame()
    df.loc[20, "t"] = df.loc[18, "t"]
    with pytest.raises(ValueError, match="row 20: time .* does not increase"):
        ReplaySource(path=_write(tmp_path, df))


def test_non_uniform_time(tmp_path):
    df = _frame()
    df.loc[30:, "t"] += 0.5e-3
    with pytest.raises(ValueError, match="row 30: time step 0.0015 s .*non-uniform"):
        ReplaySource(path=_write(tmp_path, df))


def test_missing_file_and_bad_rig_id(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        ReplaySource(path=tmp_path / "nope.csv")
    with pytest.raises(ValueError, match="rig id"):
        ReplaySource(path=_write(tmp_path, _frame()), rig_id="a/b")
