"""The shipped sample trial: current with its generator, and what the README says of it."""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline.cli import main
from dfpipe.pipeline.synth import make_trial, write_trial

DATA = Path(__file__).resolve().parents[2] / "data"


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def _assert_same_numbers(a, b, where: str) -> None:
    """Equal up to floating-point noise: the generator's numbers differ in the last digits
    between CPUs and OpenBLAS kernels, so files are compared by value, never by bytes."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), where
        for k in a:
            _assert_same_numbers(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_numbers(x, y, f"{where}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert b == pytest.approx(a, rel=1e-9, abs=1e-9, nan_ok=True), where
    else:
        assert a == b, where


def _assert_same_file(new: Path, old: Path, decimals: int) -> None:
    name = new.name
    if name.endswith(".parquet"):
        # Computed in double precision: agreement to ~1e-9 (relative) is what differs between
        # machines; a generator change moves these by far more.
        pd.testing.assert_frame_equal(
            pd.read_parquet(new), pd.read_parquet(old), check_exact=False, rtol=1e-9, atol=1e-9
        )
    elif name.endswith(".csv"):
        a = pd.read_csv(new, header=None if name == "dlt_coefs.csv" else 0)
        b = pd.read_csv(old, header=None if name == "dlt_coefs.csv" else 0)
        assert list(a.columns) == list(b.columns), name
        # Point files are rounded to `decimals`: a last-digit difference before rounding can
        # flip the rounded digit, so they agree to one unit of the last decimal.
        atol = 1.01 * 10.0**-decimals if name != "dlt_coefs.csv" else 1e-9
        np.testing.assert_allclose(
            a.to_numpy(float), b.to_numpy(float), rtol=1e-9, atol=atol, err_msg=name
        )
    elif name.endswith(".json"):
        _assert_same_numbers(json.loads(new.read_text()), json.loads(old.read_text()), name)
    elif name.endswith(".toml"):
        _assert_same_numbers(tomllib.loads(new.read_text()), tomllib.loads(old.read_text()), name)
    else:
        assert new.read_text() == old.read_text(), name


def test_shipped_sample_is_what_make_sample_writes(tmp_path):
    # data/make_sample.py: small-arena, seed 0, 480 frames, 4 decimals. A change to the
    # generator that is not followed by `python data/make_sample.py` fails here.
    trial, truth = write_trial(
        make_trial("small-arena", seed=0, n_frames=480), tmp_path / "sample_trial", decimals=4
    )
    for made, shipped in ((trial, DATA / "sample_trial"), (truth, DATA / "sample_trial-truth")):
        new = _files(made)
        old = [k for k in _files(shipped) if not k.startswith("dfpipe/")]
        assert new == old
        for name in new:
            _assert_same_file(made / name, shipped / name, decimals=4)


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
