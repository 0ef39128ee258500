"""`dfpipe report DATASET`: a page over many trials, one of them failed."""

from __future__ import annotations

import json
import os
import shutil
import urllib.parse
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline.cli import main
from dfpipe.pipeline.synth import make_trial, write_trial

pytest.importorskip("matplotlib")

TABLES = ("calibration", "points3d", "body", "hinges", "stroke_planes", "wings", "wingbeats")


def _dataset_of(trials: list[Path], failed: str, dataset: Path) -> None:
    """The spec's layout ("Many trials: one dataset"), as `dfpipe batch` writes it: each
    trial's tables under <table>/trial=<name>/part-0.parquet (the trial column is the
    partition key), and trials.parquet with one row per trial."""
    rows = []
    for trial in trials:
        out = trial / "dfpipe"
        m = json.loads((out / "manifest.json").read_text())
        for t in TABLES:
            src = out / f"{t}.parquet"
            if src.is_file():
                part = dataset / t / f"trial={urllib.parse.quote(m['trial'], safe='')}"
                part.mkdir(parents=True)
                pd.read_parquet(src).drop(columns="trial").to_parquet(part / "part-0.parquet")
        body = m["stages"][2]["summary"]
        rows.append(
            {"trial": m["trial"], "path": str(trial), "status": "ok", "error": None,
             "dfpipe_version": m["versions"]["dfpipe"], "fps": 4000.0,
             "n_frames": m["stages"][1]["summary"]["frames"],
             "wingbeat_hz": body["wingbeat_hz"], "seconds": m["seconds"]}
        )  # fmt: skip
    rows.append(
        {"trial": failed, "path": str(dataset.parent / failed), "status": "failed",
         "error": "tracks_xypts.csv: line 7 (row 6): pt3_cam2_Y: not a number: 'x'",
         "dfpipe_version": "0.1.0", "fps": 4000.0, "n_frames": None, "wingbeat_hz": None,
         "seconds": 0.1}
    )  # fmt: skip
    pd.DataFrame(rows).to_parquet(dataset / "trials.parquet")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    trials = []
    for seed in (1, 2):
        t = root / f"flight-{seed}"
        write_trial(make_trial(seed=seed, n_frames=120, calibration="dlt"), t)
        assert main(["run", str(t), "--quiet", "--report"]) == 0
        trials.append(t)
    ds = root / "DS"
    ds.mkdir()
    _dataset_of(trials, "flight-bad", ds)
    assert main(["report", str(ds)]) == 0
    return ds, trials


@pytest.mark.slow
def test_dataset_page_renders_and_shows_the_failure(dataset, tmp_path):
    from tests.chromium import open_page

    ds, trials = dataset
    page = ds / "report.html"
    d = Path(os.environ.get("DFPIPE_SCREENSHOTS", tmp_path))
    d.mkdir(parents=True, exist_ok=True)
    seen = open_page(page, d / "dataset-report.png")
    assert seen.errors == []
    assert seen.images and all(w > 0 for _, w in seen.images), seen.images
    assert "1 trial(s) failed" in seen.text
    assert "flight-bad" in seen.text
    assert "pt3_cam2_Y: not a number" in seen.text
    html = page.read_text()
    assert html.count('<tr class="failed">') == 2  # its row and its error line
    # Each finished trial links to its own page, which exists (a relative link).
    for t in trials:
        rel = os.path.relpath(t / "dfpipe" / "report.html", ds)
        assert f'href="{urllib.parse.quote(rel)}"' in html
        assert (ds / rel).is_file()


@pytest.mark.slow
def test_dataset_numbers_equal_the_partitions(dataset):
    ds, trials = dataset
    from tests.synthetic.test_report import page_data

    data = page_data(ds / "report.html")
    assert data["trials"] == {
        "trial": ["synth-small-arena-seed1", "synth-small-arena-seed2", "flight-bad"],
        "status": ["ok", "ok", "failed"],
    }
    dist = data["distributions"]
    assert dist["trial"] == ["synth-small-arena-seed1", "synth-small-arena-seed2"]
    for k, t in enumerate(trials):
        p3 = pd.read_parquet(t / "dfpipe" / "points3d.parquet")
        assert dist["residual_px_median"][k] == pytest.approx(p3["residual_px"].median(), 1e-6)
        cal = pd.read_parquet(t / "dfpipe" / "calibration.parquet")
        assert dist["reproj_rms_px_max"][k] == pytest.approx(cal["reproj_rms_px"].max(), 1e-6)
    html = (ds / "report.html").read_text()
    if not (ds / "wingbeats").is_dir():  # no wingbeats stage in this run: a note, no figure
        assert "no wingbeats tables in the dataset: skipped" in html
        assert "asymmetry" not in data
    assert np.isfinite(dist["wingbeat_hz"]).all()


def test_dataset_without_trials_table_is_bad_input(tmp_path, capsys):
    (tmp_path / "DS").mkdir()
    assert main(["report", str(tmp_path / "DS")]) == 2
    assert "neither a trial folder" in capsys.readouterr().err


def test_dataset_report_refuses_out(tmp_path, capsys):
    ds = tmp_path / "DS"
    ds.mkdir()
    pd.DataFrame({"trial": ["a"], "status": ["failed"]}).to_parquet(ds / "trials.parquet")
    assert main(["report", str(ds), "--out", str(tmp_path)]) == 2
    assert main(["report", str(ds)]) == 0
    assert "1 trial(s) failed" in (ds / "report.html").read_text()
    shutil.rmtree(ds)


ROLL_PER_DEG = 0.2  # rad/s of roll rate per degree of left − right pitch (the generator's)


@pytest.fixture(scope="module")
def asym_dataset(tmp_path_factory):
    """Three flights whose roll rate follows their pitch asymmetry (drawn per flight in ± 12°;
    no turn or bank, so the body's ω_x is that rate plus the pipeline's error), run by
    `dfpipe batch` into one dataset, and its page. (That the slope's interval holds the
    generator's slope is checked on twelve flights in test_batch.py.)"""
    root = tmp_path_factory.mktemp("asym")
    for k in range(3):
        synth = make_trial(
            seed=60 + k, calibration="dlt", n_frames=400, n_anatomy_frames=20,
            pitch_asymmetry_spread_deg=12.0, roll_rate_per_asymmetry=ROLL_PER_DEG,
            yaw_turn_deg=0.0, bank_deg=0.0,
        )  # fmt: skip
        write_trial(synth, root / "trials" / f"f{k}")
    ds = root / "ds"
    assert main(["batch", str(root / "trials"), "--out", str(ds), "--jobs", "2"]) == 0
    assert main(["report", str(ds)]) == 0
    return ds, root / "trials"


@pytest.mark.slow
def test_asymmetry_section_equals_regress_on_asymmetry(asym_dataset):
    """The points, line and numbers of the Fig. 5.6 section are analysis.asymmetry of the
    dataset's wingbeats and analysis.regress on it (cluster-robust by trial)."""
    import dfpipe
    from dfpipe.analysis import asymmetry, regress
    from tests.synthetic.test_report import page_data

    ds, _ = asym_dataset
    data = page_data(ds / "report.html")["asymmetry"]
    asym = asymmetry(dfpipe.load(ds, "wingbeats"))
    assert set(data) == {"fore", "hind"}
    html = (ds / "report.html").read_text()
    for pair, got in data.items():
        # One station per trial (the stations are repeated measures of one wing): mid.
        d = asym[(asym["pair"] == pair) & (asym["station"] == "mid")]
        fit = regress(d, "pitch_mean_diff_deg", "roll_rate_mean", groups="trial")
        assert got["n"] == fit.n == len(d) >= 3 * 2  # ≥ 2 wingbeats per flight
        assert len(set(got["trial"])) == 3
        # Against the generator: 0.2 rad/s per degree (pitch asymmetry within ~0.3° per
        # flight, so three flights spread over ± 12° pin the slope to a few per cent).
        assert abs(got["slope"] - ROLL_PER_DEG) < 0.03 and got["r"] > 0.95, got
        for k in ("slope", "intercept", "r", "p"):
            assert got[k] == pytest.approx(getattr(fit, k), rel=1e-9), k
        assert got["slope_ci"] == pytest.approx(list(fit.slope_ci), rel=1e-9)
        # The points drawn are the asymmetry rows, trial by trial.
        pts = pd.DataFrame({"trial": got["trial"], "station": got["station"],
                            "x": got["x"], "y": got["y"]})  # fmt: skip
        want = d.rename(columns={"pitch_mean_diff_deg": "x", "roll_rate_mean": "y"})
        key = ["trial", "station", "x"]
        pts = pts.sort_values(key, ignore_index=True)
        want = want[["trial", "station", "x", "y"]].sort_values(key, ignore_index=True)
        assert list(pts["trial"]) == list(want["trial"].astype(str))
        np.testing.assert_allclose(pts[["x", "y"]], want[["x", "y"]], rtol=1e-6, atol=1e-9)
        # The line spans the points and is intercept + slope · x.
        lx, ly = np.array(got["line"]["x"]), np.array(got["line"]["y"])
        assert lx == pytest.approx([d["pitch_mean_diff_deg"].min(), d["pitch_mean_diff_deg"].max()])
        np.testing.assert_allclose(ly, fit.intercept + fit.slope * lx, rtol=1e-9, atol=1e-12)
        # The table row shows the same numbers (4 decimals).
        row = f"<td>{pair}</td><td>{fit.n}</td><td>{fit.slope:.4f}</td>"
        assert row + f"<td>{fit.slope_ci[0]:.4f}</td><td>{fit.slope_ci[1]:.4f}</td>" in html
