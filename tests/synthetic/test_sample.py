"""The shipped sample trial: current with its generator, and what the README says of it."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline.cli import main
from dfpipe.pipeline.synth import make_trial, write_trial

DATA = Path(__file__).resolve().parents[2] / "data"


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_shipped_sample_is_what_make_sample_writes(tmp_path):
    # data/make_sample.py: small-arena, seed 0, 480 frames, 4 decimals. A change to the
    # generator that is not followed by `python data/make_sample.py` fails here.
    trial, truth = write_trial(
        make_trial("small-arena", seed=0, n_frames=480), tmp_path / "sample_trial", decimals=4
    )
    for made, shipped in ((trial, DATA / "sample_trial"), (truth, DATA / "sample_trial-truth")):
        new = _files(made)
        old = {k: v for k, v in _files(shipped).items() if not k.startswith("dfpipe/")}
        assert sorted(new) == sorted(old)
        stale = [name for name in new if new[name] != old[name]]
        assert not stale, f"rerun python data/make_sample.py: {stale} differ"


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory):
    trial = tmp_path_factory.mktemp("sample") / "sample_trial"
    shutil.copytree(DATA / "sample_trial", trial, ignore=shutil.ignore_patterns("dfpipe"))
    assert main(["run", str(trial), "--quiet"]) == 0
    return trial / "dfpipe", DATA / "sample_trial-truth"


def _rms(a) -> float:
    return float(np.sqrt(np.nanmean(np.square(a))))


def test_sample_run_matches_the_readme(sample_run):
    out, truth = sample_run
    cal = pd.read_parquet(out / "calibration.parquet")
    assert cal["reproj_rms_px"].between(0.3, 0.45).all()  # README ≈ 0.37; measured 0.36–0.37
    got = pd.read_parquet(out / "points3d.parquet")
    ref = pd.read_parquet(truth / "points3d.parquet")
    m = got.merge(ref, on=["frame", "point"], suffixes=("", "_t"))
    d = m[["x", "y", "z"]].to_numpy() - m[["x_t", "y_t", "z_t"]].to_numpy()
    assert _rms(np.linalg.norm(d, axis=1)) < 0.15  # README ≈ 0.12 mm; measured 0.123
    body = pd.read_parquet(out / "body.parquet").merge(
        pd.read_parquet(truth / "body.parquet"), on="frame", suffixes=("", "_t")
    )
    for col in ("yaw_deg", "pitch_deg", "roll_deg"):
        assert _rms(body[col] - body[f"{col}_t"]) < 0.5, col  # measured 0.17–0.22°
    keys = ["frame", "wing", "station"]
    wings = pd.read_parquet(out / "wings.parquet").merge(
        pd.read_parquet(truth / "wings.parquet"), on=keys, suffixes=("", "_t")
    )
    for col in ("stroke_deg", "deviation_deg", "pitch_deg"):
        assert _rms(wings[col] - wings[f"{col}_t"]) < 1.5, col  # measured 0.38–0.81°
