"""`dfpipe synth` → `dfpipe run` end to end, against the generator's truth."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from dfpipe.calibration.align import apply_similarity, similarity_transform
from dfpipe.calibration.triangulate import triangulate
from dfpipe.pipeline.cli import main
from dfpipe.pipeline.pointfiles import read_xypts

VOLUME_MM = 150.0  # size of the small-arena flight volume


def _errors(trial, truth):
    got = pd.read_parquet(trial / "dfpipe" / "points3d.parquet")
    ref = pd.read_parquet(truth / "points3d.parquet")
    m = got.merge(ref, on=["frame", "point"], suffixes=("", "_true"))
    assert len(m) == len(got) == len(ref)
    d = m[["x", "y", "z"]].to_numpy() - m[["x_true", "y_true", "z_true"]].to_numpy()
    return got, np.linalg.norm(d, axis=1)


@pytest.fixture(scope="module")
def noise_free(tmp_path_factory):
    out = tmp_path_factory.mktemp("nf") / "trial"
    assert main(["synth", str(out), "--noise", "0", "--seed", "3", "--frames", "200"]) == 0
    assert main(["run", str(out), "--quiet"]) == 0
    return out, out.parent / "trial-truth"


def test_noise_free_wand_calibration_recovers_truth(noise_free):
    trial, truth = noise_free
    got, err = _errors(trial, truth)
    seen = got["n_cams"] >= 2
    # The lab frame comes from the axis points and plumb line, so no alignment is needed:
    # the whole chain is exact to rounding (the issue asks for 1e-6 of the volume).
    assert np.nanmax(err[seen]) < 1e-6 * VOLUME_MM
    assert np.isnan(err[~seen]).all()
    cal = pd.read_parquet(trial / "dfpipe" / "calibration.parquet")
    np.testing.assert_allclose(cal["wand_length_mean"], 20.0, rtol=1e-9)
    assert cal["reproj_rms_px"].max() < 1e-6


def test_default_noise_matches_true_cameras(tmp_path):
    trial = tmp_path / "trial"
    assert main(["synth", str(trial), "--seed", "5", "--frames", "240"]) == 0
    assert main(["run", str(trial), "--quiet"]) == 0
    truth = tmp_path / "trial-truth"
    got, err = _errors(trial, truth)
    ours_lab = np.sqrt(np.nanmean(err**2))
    # The same noisy 2D points through the true cameras: the floor set by the noise.
    cams = pd.read_parquet(truth / "cameras.parquet")
    L = cams[[f"L{i}" for i in range(1, 12)]].to_numpy()
    uv = read_xypts(trial / "tracks_xypts.csv", 3).data
    tri = triangulate(L, uv, outlier_px=3.0)
    ref = pd.read_parquet(truth / "points3d.parquet")
    X = ref[["x", "y", "z"]].to_numpy().reshape(tri.xyz.shape)
    floor = np.sqrt(np.nanmean(np.sum((tri.xyz - X) ** 2, axis=-1)))
    # Shape of the reconstruction (after the similarity alignment, as the issue states it).
    est = got[["x", "y", "z"]].to_numpy()
    s, R, t = similarity_transform(est, X.reshape(-1, 3))
    aligned = apply_similarity(est, s, R, t) - X.reshape(-1, 3)
    ours = np.sqrt(np.nanmean(np.sum(aligned**2, axis=1)))
    assert 0 < ours <= 1.25 * floor, (ours, floor)
    # In the lab frame itself, the noise on the single row of axis points adds a small
    # rotation and offset of the whole frame: bounded, not negligible.
    assert ours_lab <= 2.0 * floor, (ours_lab, floor)


def test_large_arena_3d_tracks_bypass_calibration(tmp_path):
    trial = tmp_path / "big"
    assert main(["synth", str(trial), "--preset", "large-arena", "--frames", "50"]) == 0
    assert main(["run", str(trial), "--quiet"]) == 0
    out = trial / "dfpipe"
    assert not (out / "calibration.parquet").exists()
    pts = pd.read_parquet(out / "points3d.parquet")
    assert (pts["n_cams"] == 0).all() and pts["residual_px"].isna().all()
    assert set(pts["name"]) >= {"yframe1", "LF_span1", "RH_span2"}
    import json

    man = json.loads((out / "manifest.json").read_text())
    assert man["stages"][0]["status"] == "skipped"
    assert "3D tracks" in man["stages"][0]["reason"]


def test_synth_is_deterministic_and_refuses_to_overwrite(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["synth", str(a), "--frames", "30", "--seed", "9"]) == 0
    assert main(["synth", str(b), "--frames", "30", "--seed", "9"]) == 0
    for name in ("tracks_xypts.csv", "calibration/wand_xypts.csv", "trial.toml"):
        ta = (a / name).read_text().replace("seed9", "")
        assert ta == (b / name).read_text().replace("seed9", "")
    assert main(["synth", str(a), "--frames", "30"]) == 2
    assert "not empty" in capsys.readouterr().err


def test_wand_file_with_no_usable_frames(tmp_path, capsys):
    trial = tmp_path / "t"
    assert main(["synth", str(trial), "--frames", "30"]) == 0
    wand = trial / "calibration" / "wand_xypts.csv"
    lines = wand.read_text().splitlines()
    n_cols = len(lines[0].split(","))
    wand.write_text("\n".join([lines[0]] + [",".join(["NaN"] * n_cols)] * 5) + "\n")
    assert main(["run", str(trial)]) == 2
    err = capsys.readouterr().err
    assert "wand_xypts.csv" in err and "frame" in err
    assert not (trial / "dfpipe").exists()


def _rms(a) -> float:
    return float(np.sqrt(np.nanmean(np.square(a))))


@pytest.mark.parametrize("seed", [1, 4])  # the two hardest of seeds 0–5
def test_body_with_every_default(tmp_path, seed):
    """The issue's default-noise bounds on the plain preset: wand calibration, 0.4 px."""
    trial = tmp_path / "t"
    assert main(["synth", str(trial), "--seed", str(seed), "--frames", "600"]) == 0
    assert main(["run", str(trial), "--quiet"]) == 0
    got = pd.read_parquet(trial / "dfpipe" / "body.parquet")
    ref = pd.read_parquet(tmp_path / "t-truth" / "body.parquet")
    mid = slice(30, 570)  # the central 90 % of frames
    for col in ("yaw_deg", "pitch_deg", "roll_deg"):
        # Measured 0.10–0.34° over seeds 0–5 (lab-frame error of the wand calibration and
        # the landmark template included).
        assert _rms((got[col] - ref[col]).to_numpy()[mid]) <= 0.5, col
    com = ["com_x", "com_y", "com_z"]
    d = (got[com].to_numpy() - ref[com].to_numpy())[mid]
    assert _rms(np.linalg.norm(d, axis=1)) <= 0.1  # measured 0.045–0.080 mm
    for col in ("omega_x", "omega_y", "omega_z"):
        e = (got[col] - ref[col]).to_numpy()[mid]
        # Issue 13's 10 % per axis with the default wingbeat smoother (the thesis's LOWESS
        # measured ≤ 13 % here).
        assert _rms(e) <= 0.10 * _rms(ref[col].to_numpy()[mid]), col


def test_two_marker_wings_at_the_preset_noise(tmp_path):
    """Large arena (200 fps, two beads per wing, 0.1 mm): stroke and pitch within 3° RMS."""
    trial = tmp_path / "big"
    assert main(["synth", str(trial), "--preset", "large-arena", "--seed", "0"]) == 0
    assert main(["run", str(trial), "--quiet"]) == 0
    got = pd.read_parquet(trial / "dfpipe" / "wings.parquet")
    ref = pd.read_parquet(tmp_path / "big-truth" / "wings.parquet")
    m = got.merge(ref, on=["frame", "wing", "station"], suffixes=("", "_true"))
    # With the thesis's LOWESS body pose: stroke 1.3–1.5°, pitch 2.65–2.81° over seeds
    # 0–2 (the per-frame floor of the inner bead's 3 mm lever is 0.1 mm·√1.36 / 3 mm =
    # 2.2°). Issue 13: better than that with the default wingbeat smoother (its body pose
    # over many wingbeats).
    assert _rms(m.stroke_deg - m.stroke_deg_true) <= 1.25
    assert _rms(m.pitch_deg - m.pitch_deg_true) <= 2.6

    # The manifest counts the table's NaN frames. The default (wingbeat) smoother's window
    # spans many wingbeats here, so a measured gap costs no frames beside it; the thesis's
    # LOWESS at its 7-sample minimum loses frames next to the gaps, and says how many.
    def nan_frames():
        body = pd.read_parquet(trial / "dfpipe" / "body.parquet")
        man = json.loads((trial / "dfpipe" / "manifest.json").read_text())
        entry = next(e for e in man["stages"] if e["name"] == "body")
        n_nan = int(body["yaw_deg"].isna().sum())
        assert entry["summary"]["frames_without_pose"] == n_nan
        return n_nan - entry["summary"]["frames_without_measured_pose"], man["warnings"]

    extra, warnings = nan_frames()
    assert extra == 0 and not any("more frames next to gaps" in w for w in warnings)
    toml = trial / "trial.toml"
    lowess = '[smoothing]\nbody_method = "lowess"\n'
    toml.write_text(toml.read_text().replace("[smoothing]\n", lowess))
    assert main(["run", str(trial), "--quiet", "--stages", "body"]) == 0
    extra, warnings = nan_frames()
    assert extra > 0
    assert any(f"pose NaN in {extra} more frames next to gaps" in w for w in warnings)


def test_wing_marker_smoothing_option(tmp_path):
    """[smoothing] wing_markers = true smooths the body-frame wing markers first."""
    trial = tmp_path / "t"
    assert main(["synth", str(trial), "--seed", "5", "--frames", "400"]) == 0
    ref = pd.read_parquet(tmp_path / "t-truth" / "wings.parquet")

    def mid_errors():
        got = pd.read_parquet(trial / "dfpipe" / "wings.parquet")
        m = got.merge(ref, on=["frame", "wing", "station"], suffixes=("", "_true"))
        m = m[m.station == "mid"]
        return [_rms(m[f"{a}_deg"] - m[f"{a}_deg_true"]) for a in ("stroke", "deviation", "pitch")]

    assert main(["run", str(trial), "--quiet"]) == 0
    raw = mid_errors()
    toml = trial / "trial.toml"
    toml.write_text(
        toml.read_text().replace("wing_window = 0.4", "wing_window = 0.15\nwing_markers = true")
    )
    assert main(["run", str(trial), "--quiet"]) == 0
    smooth = mid_errors()
    # At a 0.15-wingbeat window the noise drops without the pitch-flip bias that the
    # thesis's 0.4 brings on this wing (measured: raw 0.51/0.37/0.66°, 0.15 → 0.34/0.23/0.40°,
    # 0.4 → 0.50/0.24/2.8°).
    assert smooth[1] < 0.8 * raw[1] and smooth[2] < raw[2]


def test_radial2_from_a_narrow_wand_warns_that_k1_k2_are_not_the_lens(tmp_path):
    # The small arena's wand spans ≈ 0.12 focal lengths: k1 and k2 trade off there (the
    # generator's lens has none, the fit reports k2 ≈ 10), though the 3D points are as good
    # as without distortion (0.136 vs 0.137 mm RMS, seed 1).
    trial = tmp_path / "t"
    assert main(["synth", str(trial), "--seed", "1", "--frames", "60"]) == 0
    toml = trial / "trial.toml"
    toml.write_text(toml.read_text().replace('distortion = "none"', 'distortion = "radial2"'))
    assert main(["run", str(trial), "--quiet", "--stages", "calibration"]) == 0
    man = json.loads((trial / "dfpipe" / "manifest.json").read_text())
    narrow = [w for w in man["warnings"] if "focal lengths from the image centre" in w]
    assert len(narrow) == 3  # every camera


def test_swapped_axis_points_are_an_error_naming_the_axes_file(tmp_path, capsys):
    trial = tmp_path / "t"
    assert main(["synth", str(trial), "--seed", "2", "--frames", "40"]) == 0
    path = trial / "calibration" / "axes_xypts.csv"
    df = pd.read_csv(path)
    p2 = [c for c in df.columns if c.startswith("pt2_")]
    p3 = [c for c in df.columns if c.startswith("pt3_")]
    df[p2], df[p3] = df[p3].to_numpy(), df[p2].to_numpy()  # +x and +y points swapped
    df.to_csv(path, index=False, na_rep="NaN")
    assert main(["run", str(trial), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "axes_xypts.csv" in err and "+y point lies on the −y side" in err
    assert not (trial / "dfpipe").exists()
