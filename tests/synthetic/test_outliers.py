"""The default ("auto") outlier rule against the generator's truth, and the DLTdv CSV copies.

Synthetic flights through the generator's true cameras (small arena, 3 cameras, given DLT):
Gaussian pixel noise of 3 px (DLTdv residuals ≈ 3 px, as on real wand-calibrated rigs), or
3 / 8 / 20 px per camera; then one view displaced by 40 px, or one cell at 1e7 px.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from dfpipe.calibration.triangulate import triangulate
from dfpipe.pipeline.cli import main
from dfpipe.pipeline.pointfiles import write_xypts
from dfpipe.pipeline.synth import make_trial, write_trial
from dfpipe.pipeline.synth.presets import SMALL_CAMERAS, CameraSpec


def _noisy(seed: int, sigma_px, cameras=None) -> tuple:
    """(synth, uv) with Gaussian noise of sigma_px per coordinate (one value per camera)."""
    s = make_trial(seed=seed, n_frames=300, calibration="dlt", noise_px=0.0, cameras=cameras)
    rng = np.random.default_rng(seed + 100)
    clean = s.tracks.clean
    uv = clean + rng.normal(0.0, 1.0, clean.shape) * np.asarray(sigma_px)[:, None]
    return s, uv


def _full_view(s, uv, rng) -> tuple[int, int, int]:
    """A random (frame, point, camera) whose point every camera sees."""
    seen = np.isfinite(uv).all(axis=-1).all(axis=-1)
    f, p = np.argwhere(seen)[rng.integers(seen.sum())]
    return int(f), int(p), int(rng.integers(uv.shape[2]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_population_of_residuals_drops_no_view(seed):
    s, uv = _noisy(seed, [3.0, 3.0, 3.0])
    tri = triangulate(s.dlt, uv, outlier_px="auto")
    n_views = int(np.isfinite(uv).all(axis=-1).sum())
    assert n_views > 25_000
    assert 2.5 < np.nanmedian(tri.residual_px) < 3.5  # DLTdv residuals of ≈ 3 px
    assert tri.n_dropped == 0
    np.testing.assert_allclose(tri.thresholds_px, 3.0, rtol=0.05)  # σ per camera, estimated
    # The absolute rule of old (3 px) drops views by the thousand on the same points.
    assert triangulate(s.dlt, uv, outlier_px=3.0).n_dropped > 1000
    # Cameras of unequal quality (3, 8, 20 px): still one population per camera.
    _, uv = _noisy(seed, [3.0, 8.0, 20.0])
    tri = triangulate(s.dlt, uv, outlier_px="auto")
    assert tri.n_dropped == 0
    assert tri.thresholds_px[2] > tri.thresholds_px[1] > tri.thresholds_px[0]
    np.testing.assert_allclose(tri.thresholds_px[2], 20.0, rtol=0.1)


FOUR = (*SMALL_CAMERAS, CameraSpec("cam4", 320.0, 20.0, 640.0, 3100.0, (512.0, 512.0), (0, 0, 0)))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_view_displaced_by_40px_is_the_one_dropped(seed):
    """3 cameras (the flight's frames settle which pair is right) and 4 cameras."""
    for cams in (None, FOUR):
        s, uv = _noisy(seed, [3.0] * (3 if cams is None else 4), cameras=cams)
        rng = np.random.default_rng(seed)
        f, p, c = _full_view(s, uv, rng)
        phi = rng.uniform(0, 2 * np.pi)
        uv[f, p, c] += 40.0 * np.array([np.cos(phi), np.sin(phi)])
        tri = triangulate(s.dlt, uv, outlier_px="auto", time_axis=0)
        assert tri.n_dropped == 1
        assert tri.dropped[f, p] == c and tri.n_cams[f, p] == uv.shape[2] - 1
        # The point is the one the good views give, within their noise of the truth.
        good = uv[f, p].copy()
        good[c] = np.nan
        np.testing.assert_allclose(tri.xyz[f, p], triangulate(s.dlt, good).xyz, atol=1e-9)
        assert np.linalg.norm(tri.xyz[f, p] - s.tracks.xyz[f, p]) < 3.0  # mm; ≈ 0.2 mm/px


def test_many_displaced_views_three_cameras():
    """300 views displaced by 40 px in random directions (3 cameras, 3 px noise).

    Alone, a point cannot tell a view displaced along another camera's epipolar line from
    that camera being off (both leave a consistent pair): 89 % right. The neighbouring
    frames of the track settle it (time_axis=0).
    """
    s, uv = _noisy(0, [3.0, 3.0, 3.0])
    rng = np.random.default_rng(10)
    seen = np.argwhere(np.isfinite(uv).all(axis=-1).all(axis=-1))
    pick = seen[rng.choice(len(seen), 300, replace=False)]
    cam = rng.integers(0, 3, 300)
    phi = rng.uniform(0, 2 * np.pi, 300)
    uv[pick[:, 0], pick[:, 1], cam] += 40.0 * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    alone = triangulate(s.dlt, uv, outlier_px="auto")
    tri = triangulate(s.dlt, uv, outlier_px="auto", time_axis=0)
    right = tri.dropped[pick[:, 0], pick[:, 1]] == cam
    assert right.mean() >= 0.98
    assert (alone.dropped[pick[:, 0], pick[:, 1]] == cam).mean() < 0.93
    others = tri.dropped >= 0
    others[pick[:, 0], pick[:, 1]] = False
    assert not others.any()  # no point without a displaced view loses one


@pytest.mark.parametrize("bad_cam", [0, 1, 2])
def test_a_wild_cell_drops_its_camera_not_a_good_one(bad_cam):
    s, uv = _noisy(4, [3.0, 3.0, 3.0])
    f, p, _ = _full_view(s, uv, np.random.default_rng(4))
    uv[f, p, bad_cam, 0] = 1e7
    for rule in ("auto", 3.0):
        tri = triangulate(s.dlt, uv, outlier_px=rule)
        assert tri.dropped[f, p] == bad_cam and tri.n_cams[f, p] == 2
        assert np.isfinite(tri.residual_px[f, p]) and tri.residual_px[f, p] < 20
        good = uv[f, p].copy()
        good[bad_cam] = np.nan
        np.testing.assert_allclose(tri.xyz[f, p], triangulate(s.dlt, good).xyz, atol=1e-9)


def _run(trial, *extra) -> dict:
    assert main(["run", str(trial), "--quiet", "--stages", "triangulation", *extra]) == 0
    return json.loads((trial / "dfpipe" / "manifest.json").read_text())


@pytest.mark.slow
def test_stage_default_and_dltdv_copies(tmp_path):
    """`dfpipe run`: the default drops only the displaced view; xyzpts/xyzres = points3d."""
    s, uv = _noisy(0, [3.0, 3.0, 3.0])
    trial, _ = write_trial(make_trial(seed=0, n_frames=300, calibration="dlt"), tmp_path / "t")
    f, p, c = _full_view(s, uv, np.random.default_rng(7))
    uv[f, p, c, 1] += 40.0
    write_xypts(trial / "tracks_xypts.csv", uv)
    man = _run(trial)
    tri = next(st for st in man["stages"] if st["name"] == "triangulation")
    assert tri["summary"]["outlier_drops"] == 1
    pts = pd.read_parquet(trial / "dfpipe" / "points3d.parquet")
    dropped = pts[pts["dropped_cam"].notna()]
    assert len(dropped) == 1
    assert (dropped["frame"].iloc[0], dropped["point"].iloc[0]) == (f + 1, p + 1)
    assert dropped["dropped_cam"].iloc[0] == f"cam{c + 1}"

    P = pts["point"].max()
    xyz = pd.read_csv(trial / "dfpipe" / "xyzpts.csv")
    res = pd.read_csv(trial / "dfpipe" / "xyzres.csv")
    assert list(xyz.columns[:4]) == ["pt1_X", "pt1_Y", "pt1_Z", "pt2_X"]
    assert list(res.columns) == [f"pt{k}_dltres" for k in range(1, P + 1)]
    assert len(xyz) == len(res) == 300
    np.testing.assert_allclose(
        xyz.to_numpy().reshape(300, P, 3),
        pts[["x", "y", "z"]].to_numpy().reshape(300, P, 3),
        rtol=1e-15,
        atol=0,
    )
    np.testing.assert_allclose(
        res.to_numpy(), pts["residual_px"].to_numpy().reshape(300, P), rtol=1e-15, atol=0
    )
    assert np.isnan(xyz.to_numpy()).any()  # occlusions: NaN where a point has no 3D position

    # The runner treats the CSVs as outputs: a damaged copy reruns the stage.
    (trial / "dfpipe" / "xyzres.csv").write_text("garbage\n")
    man = _run(trial)
    status = {st["name"]: st["status"] for st in man["stages"]}
    assert status["triangulation"] == "run"
    assert len(pd.read_csv(trial / "dfpipe" / "xyzres.csv")) == 300
    # An absolute threshold is kept when given, `false` disables the check.
    toml = trial / "trial.toml"
    toml.write_text(toml.read_text() + "\n[triangulation]\noutlier_px = false\n")
    man = _run(trial)
    tri = next(st for st in man["stages"] if st["name"] == "triangulation")
    assert tri["summary"]["outlier_drops"] == 0
