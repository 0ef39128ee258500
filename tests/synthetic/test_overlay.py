"""`dfpipe overlay` on a synthetic video drawn from the true markers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline.cli import main
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.report.overlay import overlay_points, parse_frames
from dfpipe.pipeline.synth import make_trial, write_trial
from dfpipe.pipeline.synth.cameras import project

cv2 = pytest.importorskip("cv2")

N_FRAMES = 20
CAM = 1  # cam2


def _draw_truth(synth, truth: Path, folder: Path) -> np.ndarray:
    """PNG frames of camera CAM: every true marker as a bright anti-aliased disk.

    Returns the true (distorted) top-left pixels (F, M, 2) the disks are centred on.
    """
    ref = pd.read_parquet(truth / "points3d.parquet").sort_values(["frame", "point"])
    M = ref["point"].nunique()
    X = ref[["x", "y", "z"]].to_numpy().reshape(-1, M, 3)
    uv = project(synth.cameras, X, "top-left")[:, :, CAM]  # NaN outside the image
    cam = synth.cameras[CAM]
    folder.mkdir()
    k = 16  # 1/16 px
    for f in range(len(uv)):
        img = np.zeros((cam.height, cam.width, 3), np.uint8)
        for p in uv[f][np.isfinite(uv[f]).all(axis=1)]:
            centre = (round(p[0] * k), round(p[1] * k))
            cv2.circle(img, centre, 3 * k, (255, 255, 255), -1, cv2.LINE_AA, 4)
        cv2.imwrite(str(folder / f"frame{f + 1}.png"), img)
    return uv


def _centroid(img: np.ndarray, p: np.ndarray, r: int = 6) -> np.ndarray:
    """Intensity-weighted centroid of the image in a (2r+1)² window around p (x, y)."""
    x0, y0 = round(p[0]), round(p[1])
    win = img[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1, 0].astype(float)
    yy, xx = np.mgrid[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1]
    return np.array([np.sum(win * xx), np.sum(win * yy)]) / np.sum(win)


@pytest.fixture(scope="module", params=[0.0, -0.15], ids=["no-distortion", "radial-k1"])
def overlay_trial(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ov")
    synth = make_trial(seed=4, n_frames=N_FRAMES, noise_px=0.2, distortion_k1=request.param)
    trial, truth = write_trial(synth, tmp / "trial")
    assert main(["run", str(trial), "--quiet"]) == 0
    true_uv = _draw_truth(synth, truth, tmp / "video")
    return trial, tmp / "video", true_uv, request.param


@pytest.mark.slow
def test_reprojections_land_on_the_drawn_markers(overlay_trial):
    trial, frames_dir, true_uv, k1 = overlay_trial
    cal = pd.read_parquet(trial / "dfpipe" / "calibration.parquet")
    assert ("k1" in cal.columns) == (k1 != 0)  # the lens model is in the calibration
    cfg = load_trial(trial)
    pts = overlay_points(cfg, trial / "dfpipe", "cam2", 1024)
    got = pts.reprojected
    ok = np.isfinite(got).all(axis=-1) & np.isfinite(true_uv).all(axis=-1)
    assert ok.sum() > 0.7 * ok.size
    # Against the positions the disks were drawn at ...
    err = np.linalg.norm(got - true_uv, axis=-1)[ok]
    assert err.max() < 1.0, err.max()
    # ... and against the video itself: the disk's centroid around each reprojected point,
    # for markers with no other disk within 14 px (close disks would share a window).
    d = np.linalg.norm(true_uv[:, :, None] - true_uv[:, None], axis=-1)
    d[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = np.inf
    lone = ok & (np.nanmin(d, axis=2) > 14)
    assert lone.sum() > 100
    worst = 0.0
    for f in range(N_FRAMES):
        img = cv2.imread(str(frames_dir / f"frame{f + 1}.png"))
        for m in np.flatnonzero(lone[f]):
            worst = max(worst, float(np.linalg.norm(_centroid(img, got[f, m]) - got[f, m])))
    assert worst < 1.0, worst
    print(f"k1 {k1}: reprojected vs drawn ≤ {err.max():.3f} px, vs video centroid ≤ {worst:.3f}")
    if k1 != 0:
        # The marks are the DLT's undistorted pixels run through OpenCV's radial model: its
        # own inverse (cv2.undistortPoints, in the trial's bottom-left pixels) gives back the
        # plain DLT projection. (The small arena's dragonfly stays within 0.06 focal lengths
        # of the image centre, where a k1 of −0.15 moves points by < 0.1 px, so the marks
        # cannot tell the lens apart from its absence by position alone.)
        from dfpipe.calibration.dlt import project as dlt_project

        row = cal.iloc[CAM]
        p3 = pd.read_parquet(trial / "dfpipe" / "points3d.parquet")
        p3 = p3.sort_values(["frame", "point"])
        X = p3[["x", "y", "z"]].to_numpy().reshape(N_FRAMES, -1, 3)
        plain = dlt_project(row[[f"L{i}" for i in range(1, 12)]].to_numpy(dtype=float), X)
        bl = got.copy()
        bl[..., 1] = 1024 - bl[..., 1]
        K = np.array([[row.fx, 0, row.cx], [0, row.fy, row.cy], [0, 0, 1.0]])
        dist = np.array([row.k1, row.k2, 0, 0])
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
        src = bl[ok].reshape(-1, 1, 2)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
            und = cv2.undistortPointsIter(src, K, dist, None, K, crit)
        else:  # OpenCV 5 took the criteria into undistortPoints
            und = cv2.undistortPoints(src, K, dist, R=None, P=K, criteria=crit)
        np.testing.assert_allclose(und.reshape(-1, 2), plain[ok], atol=1e-6)
        assert np.max(np.linalg.norm(bl[ok] - plain[ok], axis=-1)) > 1e-3  # applied, small


@pytest.mark.slow
def test_overlay_writes_frames_with_the_marks(overlay_trial, tmp_path):
    trial, frames_dir, _, _ = overlay_trial
    out = tmp_path / "png"
    args = ["overlay", str(trial), "--camera", "cam2", "--video", str(frames_dir)]
    assert main([*args, "--frames", "5:12", "--out", str(out)]) == 0
    files = sorted(out.glob("*.png"))
    assert [f.name for f in files] == [f"cam2_{f:06d}.png" for f in range(5, 13)]
    pts = overlay_points(load_trial(trial), trial / "dfpipe", "cam2", 1024)
    img = cv2.imread(str(files[0]))  # frame 5
    r = pts.reprojected[4]
    r = r[np.isfinite(r).all(axis=1)]
    # A magenta cross arm 3 px right of each reprojected point (beyond the 3 px disk).
    arm = np.array([img[round(y), round(x) + 3] for x, y in r])
    assert np.mean((arm[:, 1] < 80) & (arm[:, 0] > 150) & (arm[:, 2] > 150)) > 0.8

    # A video in, a video out (lossless FFV1 so pixels can be checked).
    video = tmp_path / "cam2.mkv"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 25, (1024, 1024))
    for f in range(N_FRAMES):
        w.write(cv2.imread(str(frames_dir / f"frame{f + 1}.png")))
    w.release()
    for name in ("ov.mkv", "ov.avi"):
        assert main([*args[:4], "--video", str(video), "--out", str(tmp_path / name)]) == 0
        cap = cv2.VideoCapture(str(tmp_path / name))
        n, first = 0, None
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            first = frame if first is None else first
            n += 1
        assert n == N_FRAMES
    # The last video is MJPG (lossy): the marks are there, colours near magenta.
    r0 = pts.reprojected[0]
    r0 = r0[np.isfinite(r0).all(axis=1)]
    arm = np.array([first[round(y), round(x) + 4] for x, y in r0]).astype(int)
    assert np.mean(arm[:, 0] - arm[:, 1] > 60) > 0.7


def test_frames_argument():
    assert parse_frames(None, 1, 20) == (1, 20)
    assert parse_frames("5:12", 1, 20) == (5, 12)
    assert parse_frames(":7", 1, 20) == (1, 7)
    assert parse_frames("7:", 1, 20) == (7, 20)
    from dfpipe.pipeline.errors import TrialError

    with pytest.raises(TrialError, match="within the trial's frames 1–20"):
        parse_frames("0:30", 1, 20)
    with pytest.raises(TrialError, match="expected a:b"):
        parse_frames("5-12", 1, 20)
