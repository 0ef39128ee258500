"""`dfpipe batch` and the dataset: 20 small synthetic trials (two broken) into one dataset.

Trials are short (250 frames, about two wingbeats) and DLT-calibrated so each runs in
about a second. What is checked: 18 trials in the dataset and 2 failed with their causes; a
rerun runs no stage (every trial "reused"); `pd.read_parquet(DATASET/body)` returns every
trial with the trial tables' dtypes and values; a filter on one trial opens only its files
(the others are made unreadable); Dask (LocalCluster and an existing scheduler) gives the
same tables; duplicate names are refused before anything runs; partitions of failed and
dropped trials are removed. The time of the rerun against the first run is a benchmark
(workflows/bench_batch.py), not asserted here.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.dataset as pads
import pytest

import dfpipe
from dfpipe.pipeline.batch import TABLES, find_trials, run_batch
from dfpipe.pipeline.batch.dataset import partition_path
from dfpipe.pipeline.cli import main
from dfpipe.pipeline.errors import TrialError
from dfpipe.pipeline.synth import make_trial, write_trial

N_TRIALS = 20
BROKEN_TOML, BROKEN_TRACKS = 7, 13


def _season(root, seeds, frames=250):
    for k in seeds:
        synth = make_trial(seed=k, calibration="dlt", n_frames=frames, n_anatomy_frames=20)
        write_trial(synth, root / f"flight-{k:02d}")
    return root


def _break(root):
    toml = root / f"flight-{BROKEN_TOML:02d}" / "trial.toml"
    toml.write_text(toml.read_text().replace("fps = ", "fps_typo = ", 1))
    tracks = root / f"flight-{BROKEN_TRACKS:02d}" / "tracks_xypts.csv"
    lines = tracks.read_text().splitlines()
    lines[5] = "not-a-number" + lines[5][lines[5].index(",") :]
    tracks.write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def season(tmp_path_factory):
    root = tmp_path_factory.mktemp("season")
    trials = _season(root / "trials", range(N_TRIALS))
    _break(trials)
    ds = root / "ds"
    logs = []
    first = run_batch([trials], ds, jobs=2, log=logs.append)
    return trials, ds, first, logs


@pytest.mark.slow
def test_batch_of_20_two_broken(season):
    trials, ds, first, logs = season
    status = {r["trial"]: r["status"] for r in first.rows}
    assert len(status) == N_TRIALS
    assert sum(s == "ok" for s in status.values()) == 18
    failed = {r["path"]: r["error"] for r in first.failed}
    assert set(failed) == {
        str((trials / f"flight-{k:02d}").resolve()) for k in (BROKEN_TOML, BROKEN_TRACKS)
    }
    assert "fps" in failed[str((trials / f"flight-{BROKEN_TOML:02d}").resolve())]
    err = failed[str((trials / f"flight-{BROKEN_TRACKS:02d}").resolve())]
    assert "tracks_xypts.csv" in err and "line 6" in err
    tr = pd.read_parquet(ds / "trials.parquet")
    assert list(tr.columns) == ["trial", "path", "status", "error", "dfpipe_version", "fps",
                                "n_frames", "wingbeat_hz", "seconds"]  # fmt: skip
    ok = tr[tr["status"] == "ok"]
    assert (ok["n_frames"] == 250).all() and (ok["fps"] == 4000).all()
    assert np.allclose(ok["wingbeat_hz"], 35.0) and ok["error"].isna().all()
    assert tr[tr["status"] == "failed"]["error"].notna().all()
    for table in TABLES:
        parts = sorted(p.parent.name for p in (ds / table).glob("trial=*/part-0.parquet"))
        assert len(parts) == 18, table
    # progress: one line per trial with done / failed / left, the last one with none left
    assert any("[18 done, 2 failed, 0 left]" in m for m in logs)


@pytest.mark.slow
def test_rerun_reuses_everything(season):
    # The parent finds the 18 good trials up to date (runner.up_to_date) and makes their
    # rows itself: no worker, no trial folder or partition touched; the 2 broken ones go
    # to a worker and fail again.
    trials, ds, first, _ = season
    files = [*ds.glob("*/trial=*/part-0.parquet"), *trials.glob("*/dfpipe/*")]
    before = {p: p.stat().st_mtime_ns for p in files}
    again = run_batch([trials], ds, jobs=2, log=lambda m: None)
    assert sorted(r["status"] for r in again.rows) == ["failed"] * 2 + ["reused"] * 18
    assert {p: p.stat().st_mtime_ns for p in files} == before  # nothing rewritten
    first_rows = {r["trial"]: r for r in first.rows}
    for r in again.rows:
        old = first_rows[r["trial"]]
        if r["status"] == "reused":
            for k in ("path", "fps", "n_frames", "wingbeat_hz"):
                assert r[k] == old[k], k
        else:
            assert r["error"] == old["error"]
    # an edited trial is run again, the others still reused
    tracks = trials / "flight-03" / "tracks_xypts.csv"
    lines = tracks.read_text().splitlines()
    row = lines[40].split(",")
    j = next(j for j, c in enumerate(row) if c)
    row[j] = repr(float(row[j]) + 0.01)  # a hundredth of a pixel
    lines[40] = ",".join(row)
    tracks.write_text("\n".join(lines) + "\n")
    third = run_batch([trials], ds, jobs=1, log=lambda m: None)
    status = {Path(r["path"]).name: r["status"] for r in third.rows}
    assert status.pop("flight-03") == "ok"
    assert sorted(status.values()) == ["failed"] * 2 + ["reused"] * 17


@pytest.mark.slow
def test_read_parquet_of_the_dataset(season):
    _trials, ds, first, _ = season
    body = pd.read_parquet(ds / "body")
    names = {r["trial"] for r in first.rows if r["status"] == "ok"}
    assert set(body["trial"].astype(str)) == names
    one = next(iter(sorted(names)))
    path = next(r["path"] for r in first.rows if r["trial"] == one)
    own = pd.read_parquet(f"{path}/dfpipe/body.parquet")
    got = body[body["trial"] == one].drop(columns="trial").reset_index(drop=True)
    for col in own.columns.drop("trial"):
        assert got[col].dtype == own[col].dtype, col
    pd.testing.assert_frame_equal(got, own.drop(columns="trial"), check_dtype=True)


@pytest.mark.slow
def test_load_filters_on_trial_and_keeps_units(season, tmp_path):
    _, ds, first, _ = season
    names = sorted(r["trial"] for r in first.rows if r["status"] == "ok")
    one, other = names[0], names[1]
    copy = tmp_path / "ds"
    shutil.copytree(ds, copy)
    partition_path(copy, "wings", other).write_bytes(b"not parquet")  # unreadable
    df = dfpipe.load(copy, "wings", trials=[one], columns=["frame", "pitch_deg"])
    assert set(df["trial"]) == {one} and list(df.columns) == ["trial", "frame", "pitch_deg"]
    assert df.attrs["units"]["pitch_deg"] == "deg"
    assert len(df) == 250 * 12
    # the filter prunes partitions: only that trial's file is a fragment
    d = pads.dataset(copy / "wings", format="parquet", partitioning="hive")
    frags = list(d.get_fragments(filter=pads.field("trial") == one))
    assert [f.path for f in frags] == [str(partition_path(copy, "wings", one))]
    with pytest.raises(Exception, match=r"(?i)parquet|magic"):
        dfpipe.load(copy, "wings")  # every trial: the broken file is read
    with pytest.raises(TrialError, match="not in the dataset"):
        dfpipe.load(copy, "wings", trials=["nope"])


@pytest.mark.slow
def test_dask_gives_identical_tables(season, tmp_path):
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    trials, ds, _first, _ = season
    picked = [trials / "flight-00", trials / "flight-03", trials / f"flight-{BROKEN_TOML:02d}"]
    fresh = tmp_path / "trials"
    for p in picked:
        shutil.copytree(p, fresh / p.name, ignore=shutil.ignore_patterns("dfpipe"))
    out = tmp_path / "dsk"
    assert main(["batch", str(fresh), "--out", str(out), "--dask", "--jobs", "2"]) == 1
    tr = pd.read_parquet(out / "trials.parquet")
    assert sorted(tr["status"]) == ["failed", "ok", "ok"]
    for table in ("body", "wings", "wingbeats"):
        a = dfpipe.load(out, table)
        b = dfpipe.load(ds, table, trials=sorted(a["trial"].unique()))
        pd.testing.assert_frame_equal(
            a.sort_values(list(a.columns[:3])).reset_index(drop=True),
            b.sort_values(list(b.columns[:3])).reset_index(drop=True),
            check_exact=False,
            rtol=1e-9,
        )
    with LocalCluster(n_workers=1, processes=False, dashboard_address=None) as cluster:
        res = run_batch([fresh], out, scheduler=cluster.scheduler_address, log=lambda m: None)
    assert sorted(r["status"] for r in res.rows) == ["failed", "reused", "reused"]


def test_duplicate_names_are_refused_up_front(tmp_path):
    _season(tmp_path / "a", [1], frames=60)
    shutil.copytree(tmp_path / "a" / "flight-01", tmp_path / "b" / "flight-01")
    with pytest.raises(TrialError, match="unique") as exc:
        run_batch([tmp_path / "a", tmp_path / "b"], tmp_path / "ds", log=lambda m: None)
    assert "a/flight-01" in str(exc.value) and "b/flight-01" in str(exc.value)
    assert not (tmp_path / "ds").exists()
    assert not (tmp_path / "a" / "flight-01" / "dfpipe").exists()


def test_find_trials(tmp_path):
    _season(tmp_path / "s", [2, 1], frames=60)
    (tmp_path / "s" / "notes").mkdir()
    found = find_trials([tmp_path / "s"])
    assert [p.name for p in found] == ["flight-01", "flight-02"]
    assert find_trials([tmp_path / "s" / "flight-02" / "trial.toml"]) == found[1:]
    with pytest.raises(TrialError, match="no trial folder"):
        find_trials([tmp_path / "s" / "notes"])


@pytest.mark.slow
def test_failed_and_dropped_trials_lose_their_partitions(tmp_path):
    trials = _season(tmp_path / "t", [4, 5], frames=250)
    ds = tmp_path / "ds"
    run_batch([trials], ds, log=lambda m: None)
    names = sorted(pd.read_parquet(ds / "trials.parquet")["trial"])
    assert len(names) == 2 and partition_path(ds, "body", names[1]).is_file()
    toml = trials / "flight-05" / "trial.toml"
    toml.write_text(toml.read_text().replace("fps = ", "fps_typo = ", 1))
    res = run_batch([trials], ds, log=lambda m: None)
    assert [r["status"] for r in res.rows] == ["reused", "failed"]
    assert not any(ds.glob("*/trial=synth-small-arena-seed5"))
    res = run_batch([trials / "flight-05"], ds, log=lambda m: None)  # flight-04 dropped
    assert not any(ds.glob(f"*/trial={names[0]}"))
    assert list(pd.read_parquet(ds / "trials.parquet")["status"]) == ["failed"]


@pytest.mark.slow
def test_roll_rate_regression_recovers_the_generator_slope(tmp_path, capsys):
    """Twelve flights whose roll rate is 0.2 rad/s per degree of pitch asymmetry (drawn per
    trial in ± 12°; steady yaw and no bank, so the body's ω_x is that rate plus the
    pipeline's error): the fore and hind regressions' 95 % CIs hold 0.2."""
    slope = 0.2
    root = tmp_path / "trials"
    for k in range(12):
        synth = make_trial(
            seed=40 + k, calibration="dlt", n_frames=500, n_anatomy_frames=20,
            pitch_asymmetry_spread_deg=12.0, roll_rate_per_asymmetry=slope,
            yaw_turn_deg=0.0, bank_deg=0.0,
        )  # fmt: skip
        write_trial(synth, root / f"f{k}")
    ds = tmp_path / "ds"
    assert main(["batch", str(root), "--out", str(ds), "--jobs", "2"]) == 0
    assert main(["summarize", str(ds)]) == 0
    out = capsys.readouterr().out
    assert "fore: slope" in out and "hind: slope" in out
    regs = pd.read_parquet(ds / "regressions.parquet").set_index("pair")
    for pair in ("fore", "hind"):
        r = regs.loc[pair]
        assert r["slope_ci_low"] <= slope <= r["slope_ci_high"], r.to_dict()
        assert abs(r["slope"] - slope) < 0.02 and r["r"] > 0.95 and r["n_trials"] == 12
    # The dataset page's Fig. 5.6 section shows the same fit, and its interval holds 0.2.
    assert main(["report", str(ds)]) == 0
    from tests.synthetic.test_report import page_data

    shown = page_data(ds / "report.html")["asymmetry"]
    for pair in ("fore", "hind"):
        low, high = shown[pair]["slope_ci"]
        assert low <= slope <= high, (pair, shown[pair]["slope"], low, high)
        assert shown[pair]["slope"] == pytest.approx(regs.loc[pair, "slope"], rel=1e-9)
    summary = pd.read_parquet(ds / "summary.parquet")
    assert len(summary) == 12 and (summary["n_wingbeats"] >= 2).all()
    assert np.allclose(summary["frequency_hz_median"], 35.0, rtol=0.01)
