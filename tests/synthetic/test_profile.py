"""``[calibration] profile``: the easyWand / DLTdv 8 / Argus camera profile, against truth.

Distorted pixels are made here with OpenCV (``cv2.projectPoints``) from the generator's
true cameras and a realistic lens (k1 = −0.2 with k2, t1, t2, k3), independently of
dfpipe's distortion code; the profile file is written from the spec's 12-column layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd
import pytest

from dfpipe.calibration.camera import Camera, Rig
from dfpipe.calibration.distortion import Radial2
from dfpipe.pipeline.camfiles import read_profile
from dfpipe.pipeline.cli import main
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.errors import TrialError
from dfpipe.pipeline.pointfiles import write_dlt, write_xypts
from dfpipe.pipeline.synth import make_trial
from dfpipe.pipeline.synth.writer import dumps_toml, trial_toml
from tests.conftest import write_dlt_trial

# OpenCV's (k1, k2, p1, p2, k3) of each camera, top-left pixels.
LENSES = np.array(
    [
        [-0.20, 0.09, 6e-4, -4e-4, -0.04],
        [-0.22, 0.12, -5e-4, 3e-4, 0.02],
        [-0.18, 0.05, 3e-4, 7e-4, -0.01],
    ]
)
NOISE_PX = 0.3


def _opencv_pixels(s, X: np.ndarray) -> np.ndarray:
    """Distorted pixels (..., C, 2) of lab points X (..., 3) in the trial's origin."""
    out = []
    for cam, dist in zip(s.cameras, LENSES, strict=True):
        rvec = cv2.Rodrigues(cam.R)[0]
        uv = cv2.projectPoints(X.reshape(-1, 3), rvec, cam.t, cam.K, dist)[0].reshape(-1, 2)
        if s.preset.origin == "bottom-left":
            uv[:, 1] = cam.height - uv[:, 1]
        out.append(uv.reshape(X.shape[:-1] + (2,)))
    return np.stack(out, axis=-2)


def _true_lenses(s) -> tuple[Radial2, ...]:
    """The lenses in the trial's pixel origin (cy and t1 change with a bottom-left one)."""
    out = []
    for cam, (k1, k2, p1, p2, k3) in zip(s.cameras, LENSES, strict=True):
        lens = Radial2(cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2], k1, k2, p1, p2, k3)
        out.append(lens.flipped(cam.height) if s.preset.origin == "bottom-left" else lens)
    return tuple(out)


def _profile_text(s) -> str:
    """The profile as easyWand writes it: width, height = 2·cx, 2·cy (not the image size)."""
    lines = []
    for c, d in enumerate(_true_lenses(s), start=1):
        vals = [c, d.fx, 2 * d.cx, 2 * d.cy, d.cx, d.cy, d.fy / d.fx, d.k1, d.k2, d.t1, d.t2, d.k3]
        lines.append(" ".join(repr(float(v)) if i else str(v) for i, v in enumerate(vals)))
    return "\n".join(lines) + "\n"


def _measured(s, pf, rng) -> np.ndarray:
    """Distorted, noisy pixels of a point file, NaN where the generator's camera misses it."""
    uv = _opencv_pixels(s, pf.xyz)
    uv += rng.normal(0.0, NOISE_PX, uv.shape)
    return np.where(pf.seen[..., None], uv, np.nan)


def test_undistortion_is_opencvs_exact_inverse():
    s = make_trial(seed=0, n_frames=2, calibration="dlt")
    lenses = _true_lenses(s)
    # A grid over the whole image, corners included, as undistorted pixels.
    for c, cam in enumerate(s.cameras):
        u, v = np.meshgrid(np.linspace(0, cam.width, 41), np.linspace(0, cam.height, 41))
        und = np.stack([u.ravel(), v.ravel()], axis=-1)
        # distort = OpenCV's model: project the rays of those pixels with cv2.projectPoints.
        flip = s.preset.origin == "bottom-left"
        top = und.copy()
        if flip:
            top[:, 1] = cam.height - top[:, 1]
        rays = np.column_stack([(top - cam.K[:2, 2]) / np.diag(cam.K)[:2], np.ones(len(top))])
        cv = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), cam.K, LENSES[c])[0].reshape(-1, 2)
        if flip:
            cv[:, 1] = cam.height - cv[:, 1]
        dist = lenses[c].distort(und)
        np.testing.assert_allclose(dist, cv, rtol=0, atol=1e-9)
        back = lenses[c].undistort(cv)
        np.testing.assert_allclose(back, und, rtol=0, atol=1e-6)  # the exact inverse
        assert np.abs(back - und).max() < 1e-6
        assert np.linalg.norm(cv - und, axis=1).max() > 5.0  # a real lens: several px off


@dataclass(frozen=True)
class Points:
    """Lab points (N, P, 3) and which cameras see them (N, P, C)."""

    xyz: np.ndarray
    seen: np.ndarray


def _volume_points(s, n: int, seed: int, half: float) -> Points:
    """Test points in a cube of half-size ``half`` (mm) about the volume centre, seen where
    they fall inside an image: the lens matters most away from the image centres."""
    rng = np.random.default_rng(seed)
    X = np.asarray(s.preset.volume_centre) + rng.uniform(-half, half, (n, 4, 3))
    uv = _opencv_pixels(s, X)
    size = np.array([(c.width, c.height) for c in s.cameras], dtype=float)
    return Points(X, np.all((uv >= 0) & (uv <= size), axis=-1))


def _trial(s, folder, tracks: Points, *, source: str, undistort: bool, profile: bool, seed: int):
    """A trial of the synthetic rig with distorted noisy points (or those points undistorted
    by the true lens, as a user would before calibrating without a profile)."""
    (folder / "calibration").mkdir(parents=True)
    doc = trial_toml(s)
    doc = {"trial": doc["trial"], "cameras": doc["cameras"], "calibration": doc["calibration"]}
    files = {"tracks_xypts.csv": tracks}
    if source == "dlt":
        doc["calibration"] = {"dlt": "calibration/dlt_coefs.csv"}
        write_dlt(folder / "calibration" / "dlt_coefs.csv", s.dlt)
    else:
        files.update(
            {
                "calibration/wand_xypts.csv": s.wand,
                "calibration/axes_xypts.csv": s.axes,
                "calibration/plumb_xypts.csv": s.plumb,
            }
        )
    if profile:
        doc["calibration"]["profile"] = "calibration/profile.txt"
        (folder / "calibration" / "profile.txt").write_text(_profile_text(s))
    doc["tracks"] = {"file": "tracks_xypts.csv"}
    (folder / "trial.toml").write_text(dumps_toml(doc))
    rng = np.random.default_rng(seed)
    for name, pf in files.items():
        uv = _measured(s, pf, rng)
        if undistort:
            uv = np.stack(
                [d.undistort(uv[..., c, :]) for c, d in enumerate(_true_lenses(s))], axis=-2
            )
        write_xypts(folder / name, uv)
    return folder


def _run(trial) -> pd.DataFrame:
    assert main(["run", str(trial), "--quiet", "--stages", "triangulation"]) == 0
    return pd.read_parquet(trial / "dfpipe" / "points3d.parquet")


def _rms_mm(pts: pd.DataFrame, X: np.ndarray, ok: np.ndarray | None = None) -> float:
    err = np.linalg.norm(pts[["x", "y", "z"]].to_numpy().reshape(X.shape) - X, axis=-1)
    return float(np.sqrt(np.nanmean(err[ok] ** 2 if ok is not None else err**2)))


@pytest.mark.slow
def test_dlt_with_profile_triangulates_as_well_as_the_true_cameras(tmp_path):
    s = make_trial(seed=1, n_frames=2, calibration="wand")
    X = _volume_points(s, 500, seed=1, half=110.0)  # out to the image corners
    kw = {"source": "dlt", "undistort": False, "seed": 3}
    pts = _run(_trial(s, tmp_path / "p", X, profile=True, **kw))
    without = _run(_trial(s, tmp_path / "n", X, profile=False, **kw))

    # The true cameras (DLT + lens), on the same measured points.
    true_rig = Rig(
        tuple(
            Camera(c.name, c.dlt(s.preset.origin), (c.width, c.height), lens)
            for c, lens in zip(s.cameras, _true_lenses(s), strict=True)
        )
    )
    uv = _measured(s, X, np.random.default_rng(3))
    ref = true_rig.triangulate(uv, outlier_px="auto")
    ok = np.isfinite(ref.xyz).all(axis=-1)
    assert ok.mean() > 0.5
    rms = _rms_mm(pts, X.xyz, ok)
    rms_ref = float(np.sqrt(np.mean(np.sum((ref.xyz - X.xyz) ** 2, axis=-1)[ok])))
    assert rms == pytest.approx(rms_ref, rel=1e-6)  # as well as the true cameras
    np.testing.assert_allclose(pts["x"].to_numpy().reshape(ok.shape)[ok], ref.xyz[ok][:, 0])
    assert rms < 0.1  # mm
    assert _rms_mm(without, X.xyz, ok) > 3 * rms  # ignoring the lens is markedly worse
    # Residuals are measured in undistorted pixels: the noise, not the lens.
    assert 0.2 < pts["residual_px"].median() < 0.4
    assert without["residual_px"].median() > 1.3 * pts["residual_px"].median()

    cal = pd.read_parquet(tmp_path / "p" / "dfpipe" / "calibration.parquet")
    for c, lens in enumerate(_true_lenses(s)):
        for key in ("fx", "fy", "cx", "cy", "k1", "k2", "t1", "t2", "k3"):
            assert cal[key].iloc[c] == pytest.approx(getattr(lens, key), rel=1e-12)
    assert cal["reproj_rms_px"].between(0.15, 0.45).all()


@pytest.mark.slow
def test_wand_with_profile_is_as_good_as_without_on_undistorted_points(tmp_path):
    s = make_trial(seed=2, n_frames=2, calibration="wand")
    X = _volume_points(s, 300, seed=2, half=50.0)  # the wand's cube
    kw = {"source": "wand", "seed": 5}
    raw = _run(_trial(s, tmp_path / "raw", X, undistort=False, profile=True, **kw))
    und = _run(_trial(s, tmp_path / "und", X, undistort=True, profile=False, **kw))
    ok = np.isfinite(raw["x"].to_numpy()) & np.isfinite(und["x"].to_numpy())
    ok = ok.reshape(X.xyz.shape[:2])
    rms_raw, rms_und = _rms_mm(raw, X.xyz, ok), _rms_mm(und, X.xyz, ok)
    assert rms_raw == pytest.approx(rms_und, rel=0.02)
    assert rms_raw < 0.15  # mm, in the wand's lab frame (axes and plumb line)
    cal = pd.read_parquet(tmp_path / "raw" / "dfpipe" / "calibration.parquet")
    assert cal["k1"].tolist() == pytest.approx([d.k1 for d in _true_lenses(s)], rel=1e-12)
    # The same raw points without the profile: the lens is missed.
    none = _run(_trial(s, tmp_path / "none", X, undistort=False, profile=False, **kw))
    assert _rms_mm(none, X.xyz, ok) > 1.15 * rms_raw  # 0.13 vs 0.10 mm (seed 2)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 3000 1024 1024 512 512 1 0 0 0 0\n", r"line 1: expected 12 whitespace-separated"),
        ("1 3000 1024 1024 512 x 1 0 0 0 0 0\n", r"line 1, column 6 \(cy\): expected a number"),
        ("1 3000 1024 1024 512 512 1 nan 0 0 0 0\n", r"column 8 \(k1\): expected a number"),
        ("4 3000 1024 1024 512 512 1 0 0 0 0 0\n", r"column 1 \(camera\): expected a camera"),
        ("1 -30 1024 1024 512 512 1 0 0 0 0 0\n", r"column 2 \(f\): must be positive"),
        ("1 3000 1024 1024 512 512 0 0 0 0 0 0\n", r"column 7 \(aspect\): must be positive"),
        (
            "1 3000 1024 1024 512 512 1 0 0 0 0 0\n" * 2,
            r"line 2, column 1 \(camera\): camera 1 again",
        ),
        ("1 3000 1024 1024 512 512 1 0 0 0 0 0\n", r"missing camera 2, 3"),
    ],
)
def test_bad_profiles_name_line_and_column(tmp_path, text, match):
    path = tmp_path / "profile.txt"
    path.write_text(text)
    with pytest.raises(TrialError, match=match):
        read_profile(path, 3)


def test_profile_reads_fy_from_the_aspect_ratio_and_skips_comments(tmp_path):
    path = tmp_path / "profile.txt"
    path.write_text(
        "# easyWand profile\n\n2 2000 0 0 300 200 1.5 -0.1 0 0 0 0\n"
        "1 3000 1024 1024 512.5 511 1 -0.2 0.1 1e-3 -2e-3 0.05\n"
    )
    a, b = read_profile(path, 2)
    assert (a.fx, a.fy, a.cx, a.cy, a.k1, a.k2, a.t1, a.t2, a.k3) == (
        3000, 3000, 512.5, 511, -0.2, 0.1, 1e-3, -2e-3, 0.05
    )  # fmt: skip
    assert (b.fx, b.fy, b.cx, b.cy, b.k1) == (2000, 3000, 300, 200, -0.1)


def _dlt_trial_with(tmp_path, profile: str, extra: str = "") -> None:
    write_dlt_trial(tmp_path)
    toml = tmp_path / "trial.toml"
    toml.write_text(
        toml.read_text().replace(
            'dlt = "calibration/dlt_coefs.csv"\n',
            f'dlt = "calibration/dlt_coefs.csv"\nprofile = "calibration/profile.txt"\n{extra}',
        )
    )
    (tmp_path / "calibration" / "profile.txt").write_text(profile)


def test_validate_and_run_refuse_a_profile_of_the_wrong_cameras(tmp_path, capsys):
    _dlt_trial_with(tmp_path, "1 3000 1024 1024 512 512 1 0 0 0 0 0\n" * 1)
    assert main(["validate", str(tmp_path)]) == 2
    assert "profile.txt: 1 camera lines for the 3 cameras of [cameras]" in capsys.readouterr().err
    assert main(["run", str(tmp_path), "--quiet"]) == 2
    assert not (tmp_path / "dfpipe" / "points3d.parquet").exists()


def test_a_profile_and_a_fitted_distortion_exclude_each_other(tmp_path):
    line = "{} 3000 1024 1024 512 512 1 0 0 0 0 0\n"
    _dlt_trial_with(
        tmp_path, "".join(line.format(c) for c in (1, 2, 3)), 'distortion = "radial2"\n'
    )
    with pytest.raises(TrialError, match=r"\[calibration\] distortion: the camera profile"):
        load_trial(tmp_path)
