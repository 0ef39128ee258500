"""``[calibration] anipose``: an aniposelib calibration.toml of the synthetic cameras.

The file is written here from aniposelib's documented layout (``CameraGroup.dump``: one
``[cam_N]`` table per camera with name, size, matrix, distortions, rotation (Rodrigues),
translation, world → camera, top-left pixels; a ``[metadata]`` table), not from dfpipe's
reader; projections are checked against OpenCV's ``projectPoints``.
"""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from dfpipe.calibration.camera import Rig
from dfpipe.pipeline.camfiles import read_anipose
from dfpipe.pipeline.cli import main
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.errors import TrialError
from dfpipe.pipeline.pointfiles import write_xypts
from dfpipe.pipeline.synth import make_trial
from tests.conftest import write_dlt_trial
from tests.synthetic.test_profile import LENSES, _opencv_pixels, _volume_points


def _fmt(v) -> str:
    return "[ " + ", ".join(_fmt(x) if isinstance(x, list) else repr(float(x)) for x in v) + ",]"


def _anipose_toml(s, order=(2, 0, 1)) -> str:
    """calibration.toml of the true cameras, in another order than [cameras], plus a spare."""
    blocks = []
    cams = [s.cameras[c] for c in order]
    dists = [LENSES[c] for c in order]
    for i, (cam, dist) in enumerate(zip(cams, dists, strict=True)):
        rvec = cv2.Rodrigues(cam.R)[0].ravel()
        blocks.append(
            f'[cam_{i}]\nname = "{cam.name}"\nsize = [ {cam.width}, {cam.height},]\n'
            f"matrix = {_fmt(cam.K.tolist())}\ndistortions = {_fmt(dist.tolist())}\n"
            f"rotation = {_fmt(rvec.tolist())}\ntranslation = {_fmt(cam.t.tolist())}\n"
        )
    blocks.append(
        f'[cam_{len(cams)}]\nname = "spare"\nsize = [ 640, 480,]\n'
        "matrix = [ [ 500.0, 0.0, 320.0,], [ 0.0, 500.0, 240.0,], [ 0.0, 0.0, 1.0,],]\n"
        "distortions = [ 0.0, 0.0, 0.0, 0.0, 0.0,]\nrotation = [ 0.0, 0.0, 0.0,]\n"
        "translation = [ 0.0, 0.0, 1000.0,]\n"
    )
    blocks.append("[metadata]\nadjusted = true\nerror = 0.41\n")
    return "\n".join(blocks)


def _trial(tmp_path, s, origin: str) -> None:
    """The small DLT trial of conftest with the anipose file as its calibration."""
    write_dlt_trial(tmp_path, origin=origin)
    assert all((c.width, c.height) == (1024, 1024) for c in s.cameras)  # its image_size
    toml = tmp_path / "trial.toml"
    toml.write_text(
        toml.read_text().replace(
            'dlt = "calibration/dlt_coefs.csv"', 'anipose = "calibration/calibration.toml"'
        )
    )
    (tmp_path / "calibration" / "dlt_coefs.csv").unlink()
    (tmp_path / "calibration" / "calibration.toml").write_text(_anipose_toml(s))


@pytest.mark.parametrize("origin", ["top-left", "bottom-left"])
def test_anipose_calibration_reproduces_the_cameras(tmp_path, origin):
    s = make_trial(seed=3, n_frames=2, calibration="wand", origin=origin)
    X = _volume_points(s, 200, seed=3, half=110.0)
    uv = np.where(X.seen[..., None], _opencv_pixels(s, X.xyz), np.nan)  # noise-free
    _trial(tmp_path, s, origin)
    write_xypts(tmp_path / "tracks_xypts.csv", uv)
    assert main(["run", str(tmp_path), "--quiet"]) == 0

    cal = pd.read_parquet(tmp_path / "dfpipe" / "calibration.parquet")
    assert list(cal["camera"]) == ["cam1", "cam2", "cam3"]  # matched by name, spare ignored
    rig = Rig.from_frame(cal)
    proj = rig.project(X.xyz)  # DLT then lens: measured pixels in the trial's origin
    ref = _opencv_pixels(s, X.xyz)
    assert np.abs(proj - ref).max() < 1e-6  # px
    for c, (k1, _, p1, p2, k3) in enumerate(LENSES):
        assert cal["k1"].iloc[c] == k1 and cal["k3"].iloc[c] == k3
        assert cal["t1"].iloc[c] == (p1 if origin == "top-left" else -p1)
        assert cal["t2"].iloc[c] == p2

    pts = pd.read_parquet(tmp_path / "dfpipe" / "points3d.parquet")
    got = pts[["x", "y", "z"]].to_numpy().reshape(X.xyz.shape)
    ok = X.seen.sum(axis=-1) >= 2
    assert ok.mean() > 0.5
    assert np.nanmax(np.linalg.norm(got[ok] - X.xyz[ok], axis=-1)) < 1e-6  # mm
    assert cal["reproj_rms_px"].max() < 1e-6


def _write(tmp_path, text: str):
    path = tmp_path / "calibration.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda t: t.replace('name = "cam2"', 'name = "camX"'), r"no camera named 'cam2'"),
        (lambda t: t.replace("[cam_1]\n", "[cam_1]\nfisheye = true\n"), r"fisheye cameras"),
        (lambda t: t.replace("rotation", "rot", 1), r"\[cam_0\] rotation: required key"),
        (lambda t: t.replace("size = [ 1024, 1024,]", "size = [ 1024,]", 1), r"\[cam_0\] size"),
        (lambda t: t.replace("0.0, 0.0, 1.0,],]", "0.0, 0.1, 1.0,],]", 1), r"\[cam_0\] matrix"),
        (lambda t: t.replace('name = "cam1"', 'name = "cam3"'), r"camera 'cam3' also in"),
        (lambda t: t + "\n[oops\n", r"not valid TOML"),
    ],
)
def test_bad_anipose_files_name_the_camera_and_key(tmp_path, edit, match):
    s = make_trial(seed=3, n_frames=2, calibration="wand")
    path = _write(tmp_path, edit(_anipose_toml(s)))
    with pytest.raises(TrialError, match=match):
        read_anipose(path, ("cam1", "cam2", "cam3"), "top-left")


def test_anipose_excludes_other_sources_and_lenses(tmp_path):
    s = make_trial(seed=3, n_frames=2, calibration="wand")
    _trial(tmp_path, s, "top-left")
    toml = tmp_path / "trial.toml"
    base = toml.read_text()
    toml.write_text(base.replace("[calibration]\n", '[calibration]\ndlt = "d.csv"\n'))
    with pytest.raises(TrialError, match=r"exactly one of dlt, wand, control or anipose"):
        load_trial(tmp_path)
    toml.write_text(base.replace("[calibration]\n", '[calibration]\nprofile = "p.txt"\n'))
    with pytest.raises(TrialError, match=r"\[calibration\] profile: an anipose calibration"):
        load_trial(tmp_path)
