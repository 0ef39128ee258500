"""`dfpipe synth` → `dfpipe run` → body.parquet, against the generator's truth (issues 3, 13).

Central 90 % of frames throughout (the smoothing windows are asymmetric, so noisier, at the
two ends). Errors of angles are RMS over frames; ω per axis is RMS(ω − ω_true) / RMS(ω_true).

Two smoothers: the default ``[smoothing] body_method = "wingbeat"`` (issue 13: a cubic plus
wingbeat harmonics, settings by GCV) and the thesis's ``"lowess"``, which the noise-free
fixture pins. The wingbeat smoother's candidates and the gimbal gate were chosen on seeds
100–105 (``workflows/bench_accuracy.py``); the seeds here (0–5) were not used for that.
"""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from dfpipe.pipeline.angular import continuous_euler
from dfpipe.pipeline.body import (
    WingbeatSmoothing,
    body_axes,
    body_kinematics,
    fit_rigid,
    to_yframe,
)
from dfpipe.pipeline.cli import main
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.euler import matrix_to_zyx
from dfpipe.pipeline.io import read_metadata
from dfpipe.pipeline.pointfiles import read_xypts, write_xypts
from dfpipe.pipeline.runner import Context
from dfpipe.pipeline.smoothing import window_samples
from dfpipe.pipeline.stages.body import COLUMNS, measure
from dfpipe.pipeline.synth import make_trial, write_trial

ANGLES = ["yaw_deg", "pitch_deg", "roll_deg"]
COM = ["com_x", "com_y", "com_z"]
OMEGA = ["omega_x", "omega_y", "omega_z"]
POSE_COLS = [c for c in COLUMNS if c not in ("frame", "time_s", "euler_branch", "omega_source")]


def _set_method(trial, method: str | None) -> None:
    """Write ``[smoothing] body_method`` into the trial's toml (None: the default)."""
    path = trial / "trial.toml"
    toml = re.sub(r'\nbody_method = "\w+"', "", path.read_text())
    if method is not None:
        toml = toml.replace("[smoothing]\n", f'[smoothing]\nbody_method = "{method}"\n')
    path.write_text(toml)


def _trial(base, name: str, seed: int, body_method: str | None = None, **overrides):
    trial, truth = write_trial(make_trial("small-arena", seed=seed, **overrides), base / name)
    _set_method(trial, body_method)
    # Only the body and what it needs: later stages are other tests' business.
    assert main(["run", str(trial), "--quiet", "--stages", "body"]) == 0
    return trial, truth


def _read(trial, truth):
    got = pd.read_parquet(trial / "dfpipe" / "body.parquet")
    ref = pd.read_parquet(truth / "body.parquet")
    assert list(got["frame"]) == list(ref["frame"])
    return got, ref


def _central(n: int) -> slice:
    return slice(int(0.05 * n), int(0.95 * n))


def _rms(a: np.ndarray) -> np.ndarray:
    return np.sqrt(np.nanmean(np.asarray(a) ** 2, axis=0))


def _truth_pose(ref: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    R = ref[[f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]].to_numpy().reshape(-1, 3, 3)
    return R, ref[COM].to_numpy()


def _settled(trial) -> dict:
    man = json.loads((trial / "dfpipe" / "manifest.json").read_text())
    return next(e for e in man["stages"] if e["name"] == "body")["settled"]


def _smoothed_truth(trial, ref: pd.DataFrame):
    """The truth through the same smoothing (the method and settings the run settled on):
    what the stage gives with perfect markers."""
    cfg = load_trial(trial)
    R, com = _truth_pose(ref)
    n = window_samples(cfg.body_window, cfg.fps, cfg.wingbeat_hz)
    s = _settled(trial)
    ws = None
    if s["body_method"] == "wingbeat":
        ws = WingbeatSmoothing(
            s["wingbeat_hz"],
            s["body_window_samples"],
            s["body_harmonics"],
            s["com_window_samples"],
            s["com_harmonics"],
        )
    return body_kinematics(R, com, 1.0 / cfg.fps, n, wingbeat=ws)


def _template_offset(trial, truth) -> Rotation:
    """The constant body-frame rotation the landmark template puts on every pose: R_LB of
    the pipeline = R_LB,true · offset (from the template's landmarks against the truth's).
    The smoother cannot remove it; the anatomy frames' noise sets it (~0.1–0.35° here).
    Both parts: the landmarks' axes, and the y-frame template's own error, through the
    rigid fit of the template to exact y-frame points (as every flight frame is fitted)."""
    cfg = load_trial(trial)
    m = measure(Context(cfg, trial / "dfpipe", log=lambda msg: None))
    tj = json.loads((truth / "truth.json").read_text())
    Y_B = np.array(tj["body_frame"]["yframe"])
    lm = to_yframe(np.array([tj["body_frame"][k] for k in ("FL", "FR", "R")]), Y_B)
    R_YB_true = body_axes(*lm)
    R_fit, _, _ = fit_rigid(m.template.yframe, to_yframe(Y_B, Y_B)[None])
    return Rotation.from_matrix(R_YB_true.T @ R_fit[0] @ body_axes(*m.template.landmarks[:3]))


def _copy(trial, dest):
    """A copy of a trial beside its truth, with its outputs (so upstream stages are reused)."""
    shutil.copytree(trial, dest)
    shutil.copytree(trial.with_name(trial.name + "-truth"), dest.with_name(dest.name + "-truth"))
    return dest


@pytest.fixture(scope="module")
def noise_free(tmp_path_factory):
    # The thesis's LOWESS: these tests pin its behaviour (body_method = "lowess").
    return _trial(
        tmp_path_factory.mktemp("nf"),
        "trial",
        seed=3,
        body_method="lowess",
        n_frames=400,
        noise_px=0.0,
    )


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    # Default noise (0.4 px). Two overrides, so that what is measured is this stage:
    # - calibration="dlt" (the true coefficients): with a wand the noise on the single row
    #   of axis points moves the whole lab frame by ~0.1 mm and ~0.1° (test_run_synthetic),
    #   which is the calibration's error, not the body's;
    # - 100 anatomy frames instead of 15: the landmarks' template is a mean over the
    #   anatomy frames, and with 15 its own error (~0.055 mm per coordinate per frame /√15
    #   on a 3.6 mm FL–FR base, plus each frame's y-frame fit) is a constant rotation of
    #   0.3–0.75° that alone breaks the 0.5° bound in about one seed in three.
    return _trial(
        tmp_path_factory.mktemp("noisy"),
        "trial",
        seed=5,
        n_frames=600,
        calibration="dlt",
        n_anatomy_frames=100,
    )


@pytest.fixture(scope="module")
def immelmann(tmp_path_factory):
    return _trial(
        tmp_path_factory.mktemp("imm"),
        "trial",
        seed=1,
        n_frames=600,
        motion="immelmann",
        calibration="dlt",
        n_anatomy_frames=100,
    )


# -- noise-free ---------------------------------------------------------------------------
def test_noise_free_pose_template_and_com_are_exact(noise_free):
    trial, truth = noise_free
    cfg = load_trial(trial)
    m = measure(Context(cfg, trial / "dfpipe", log=lambda msg: None))
    tj = json.loads((truth / "truth.json").read_text())
    # y-frame → anatomy: the landmarks in the y-frame's own frame, as the truth has them.
    Y_B = np.array(tj["body_frame"]["yframe"])
    lm_B = np.array([tj["body_frame"][k] for k in ("FL", "FR", "R")])
    np.testing.assert_allclose(m.template.landmarks, to_yframe(lm_B, Y_B), atol=1e-9)
    np.testing.assert_allclose(m.template.yframe, to_yframe(Y_B, Y_B), atol=1e-9)
    np.testing.assert_allclose(m.com_yframe, tj["com_in_yframe"], atol=1e-9)
    assert max(m.com_fit.distances) < 1e-9
    # The raw pose (before smoothing) of every frame with the y-frame in view. The noise-free
    # wand calibration is exact to rounding, so the whole chain is: the 0.01° and
    # 1e-6 mm hold with orders of magnitude to spare.
    _, ref = _read(trial, truth)
    R_true, com_true = _truth_pose(ref)
    ok = np.isfinite(m.R_LB).all(axis=(1, 2))
    assert ok.mean() > 0.9
    err = Rotation.from_matrix(np.einsum("fji,fjk->fik", R_true[ok], m.R_LB[ok])).magnitude()
    assert np.degrees(err).max() < 1e-8
    angles, _ = continuous_euler(m.R_LB)
    np.testing.assert_allclose(np.degrees(angles[ok]), ref[ANGLES].to_numpy()[ok], atol=0.01)
    assert np.abs(m.com[ok] - com_true[ok]).max() < 1e-6


def test_noise_free_table_is_the_truth_smoothed(noise_free):
    trial, truth = noise_free
    got, ref = _read(trial, truth)
    assert list(got.columns) == ["trial", *COLUMNS]
    units = read_metadata(trial / "dfpipe" / "body.parquet")["units"]
    assert units["com_vx"] == "mm/s" and units["alpha_z"] == "rad/s^2"
    assert units["yaw_deg"] == "deg" and units["omega_y"] == "rad/s" and units["com_az"] == "mm/s^2"
    # With exact markers the table is the truth through the same LOWESS (to rounding).
    k = _smoothed_truth(trial, ref)
    ok = got["yaw_deg"].notna().to_numpy()
    np.testing.assert_allclose(got[ANGLES].to_numpy()[ok], np.degrees(k.euler)[ok], atol=1e-7)
    np.testing.assert_allclose(got[COM].to_numpy()[ok], k.com[ok], atol=1e-8)
    np.testing.assert_allclose(got[OMEGA].to_numpy()[ok], k.omega[ok], atol=1e-6)
    # What the 0.8-wingbeat window does to the truth: the body's wingbeat oscillation (pitch
    # ±2°, heave ±0.3 mm at 35 Hz) keeps 95.8 % of its amplitude (LOWESS gain at 35 Hz with
    # 91 samples), its rate 97.2 %: pitch ~0.06° RMS, ω a few %, CoM ~0.01 mm.
    c = _central(len(got))
    bias = _rms((got[ANGLES].to_numpy() - ref[ANGLES].to_numpy())[c])
    assert bias.max() < 0.1, bias
    assert _rms(np.linalg.norm(got[COM].to_numpy() - ref[COM].to_numpy(), axis=1)[c]) < 0.02
    w, wt = got[OMEGA].to_numpy()[c], ref[OMEGA].to_numpy()[c]
    assert (_rms(w - wt) / _rms(wt)).max() < 0.05
    assert set(got["omega_source"].dropna()) == {"euler"}
    assert (got["euler_branch"].dropna() == "natural").all()
    man = json.loads((trial / "dfpipe" / "manifest.json").read_text())
    body = next(e for e in man["stages"] if e["name"] == "body")
    assert body["settled"]["wingbeat_hz"] == 35.0 and body["settled"]["body_window_samples"] == 91
    assert body["summary"]["com_source"] == "hangs"


def test_noise_free_wingbeat_default_is_the_truth_smoothed_the_same_way(noise_free, tmp_path):
    # The default smoother on the same exact markers: the table is the truth through the
    # wingbeat smoother at the settings the run recorded, and its bias is smaller than the
    # LOWESS's (it models the body's 35 Hz oscillation instead of rounding it off).
    trial, truth = noise_free
    t = _copy(trial, tmp_path / "wb")
    _set_method(t, None)
    assert main(["run", str(t), "--quiet", "--stages", "body"]) == 0
    got, ref = _read(t, t.with_name("wb-truth"))
    s = _settled(t)
    assert s["body_method"] == "wingbeat" and s["body_harmonics"] >= 1
    k = _smoothed_truth(t, ref)
    ok = got["yaw_deg"].notna().to_numpy()
    np.testing.assert_allclose(got[ANGLES].to_numpy()[ok], np.degrees(k.euler)[ok], atol=1e-7)
    np.testing.assert_allclose(got[COM].to_numpy()[ok], k.com[ok], atol=1e-8)
    np.testing.assert_allclose(got[OMEGA].to_numpy()[ok], k.omega[ok], atol=1e-6)
    c = _central(len(got))
    lw, _ = _read(trial, truth)
    w_true = ref[OMEGA].to_numpy()[c]
    bias = {
        name: _rms(df[OMEGA].to_numpy()[c] - w_true) / _rms(w_true)
        for name, df in (("wingbeat", got), ("lowess", lw))
    }
    # The generator's body motion is a smooth manoeuvre plus a 35 Hz oscillation, inside
    # the wingbeat smoother's model: measured ≤ 1.5e-6 (LOWESS: 0.8/4.4/0.2 %).
    assert bias["wingbeat"].max() < 1e-4 and bias["lowess"].max() > 0.02, bias
    man = json.loads((t / "dfpipe" / "manifest.json").read_text())
    summ = next(e for e in man["stages"] if e["name"] == "body")["summary"]
    assert summ["pose_noise_deg_estimated"] < 0.05  # exact markers: no noise to find
    assert summ["marker_noise_estimated"] < 1e-6


def test_missing_yframe_marker_gives_nan_pose_and_leaves_the_rest(noise_free, tmp_path):
    trial, truth = noise_free
    gap = _copy(trial, tmp_path / "gap")
    path = gap / "tracks_xypts.csv"
    lines = path.read_text().splitlines()
    cols = [j for j, c in enumerate(lines[0].split(",")) if re.match(r"pt2_cam\d_[XY]$", c)]
    rows = range(150, 170)  # 0-based rows = frames 151–170: y-frame point 2 unseen
    for r in rows:
        cells = lines[r + 1].split(",")
        for j in cols:
            cells[j] = "NaN"
        lines[r + 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    assert main(["run", str(gap), "--quiet", "--stages", "body"]) == 0
    before, ref = _read(trial, truth)
    after, _ = _read(gap, gap.with_name("gap-truth"))
    was_nan = before["yaw_deg"].isna().to_numpy()
    blank = np.zeros(len(after), bool)
    blank[list(rows)] = True
    for col in POSE_COLS:
        np.testing.assert_array_equal(after[col].isna().to_numpy(), was_nan | blank, err_msg=col)
    assert after.loc[blank, "omega_source"].isna().all()
    assert after.loc[blank, "euler_branch"].isna().all()
    # The manifest counts what the table holds
    man = json.loads((gap / "dfpipe" / "manifest.json").read_text())
    summ = next(e for e in man["stages"] if e["name"] == "body")["summary"]
    assert summ["frames_without_pose"] == int(after["yaw_deg"].isna().sum())
    assert summ["frames_without_measured_pose"] == int((was_nan | blank).sum())
    # Frames whose windows do not reach the gap are untouched; those beside it are fitted
    # without it (asymmetric windows), still within the smoothing's bias of the truth.
    half = 45
    far = np.ones(len(after), bool)
    far[150 - half : 170 + half] = False
    for col in POSE_COLS:
        np.testing.assert_allclose(after.loc[far, col], before.loc[far, col], atol=1e-9)
    near = ~far & ~blank & ~was_nan
    err = np.abs(after.loc[near, ANGLES].to_numpy() - ref.loc[near, ANGLES].to_numpy())
    assert err.max() < 0.3, err.max(axis=0)


def test_skipped_without_anatomy(noise_free, tmp_path):
    trial, _ = noise_free
    t = _copy(trial, tmp_path / "no-anatomy")
    toml = (t / "trial.toml").read_text()
    toml = re.sub(r"(?m)^\[anatomy\]\n(?:[^\[\n].*\n|\n)*", "", toml)
    (t / "trial.toml").write_text(toml)
    assert main(["run", str(t), "--quiet", "--stages", "body"]) == 0
    man = json.loads((t / "dfpipe" / "manifest.json").read_text())
    body = next(e for e in man["stages"] if e["name"] == "body")
    assert body["status"] == "skipped" and "[anatomy]" in body["reason"]


def test_centre_of_mass_given_or_absent(noise_free, tmp_path):
    trial, truth = noise_free
    tj = json.loads((truth / "truth.json").read_text())
    before, _ = _read(trial, truth)
    t = _copy(trial, tmp_path / "civ")
    toml = (t / "trial.toml").read_text()
    com_block = re.compile(r"(?m)^\[center_of_mass\]\n(?:[^\[\n].*\n|\n)*")
    given = "[center_of_mass]\ncom_in_yframe = [{}]\n\n".format(
        ", ".join(repr(x) for x in tj["com_in_yframe"])
    )
    (t / "trial.toml").write_text(com_block.sub(given, toml))
    assert main(["run", str(t), "--quiet", "--stages", "body"]) == 0
    got, _ = _read(t, t.with_name("civ-truth"))
    np.testing.assert_allclose(got[COM], before[COM], atol=1e-9)
    # No centre of mass at all: the orientation is still there, the position is NaN.
    (t / "trial.toml").write_text(com_block.sub("", toml))
    assert main(["run", str(t), "--quiet", "--stages", "body"]) == 0
    got, _ = _read(t, t.with_name("civ-truth"))
    assert got[COM + ["com_vx", "com_az"]].isna().all().all()
    np.testing.assert_allclose(got[ANGLES], before[ANGLES], atol=1e-12)
    man = json.loads((t / "dfpipe" / "manifest.json").read_text())
    body = next(e for e in man["stages"] if e["name"] == "body")
    assert any("no [center_of_mass]" in w for w in body["warnings"])


def test_large_arena_3d_files(tmp_path):
    # Motion capture: 3D tracks, anatomy and hang files at 200 fps, 0.2 mm noise. The
    # window is the smoother's minimum (7 samples, 1.2 wingbeats), so only a smoke test of
    # the 3D path with loose bounds: the template from 15 anatomy frames at 0.2 mm on a
    # 3.6 mm base is good to ~2°, the centre of mass to ~0.3 mm.
    trial, truth = write_trial(
        make_trial("large-arena", seed=2, n_frames=200, occlusion=0.0), tmp_path / "big"
    )
    assert main(["run", str(trial), "--quiet", "--stages", "body"]) == 0
    got, ref = _read(trial, truth)
    c = _central(len(got))
    assert got[POSE_COLS].notna().all().all()
    err = _rms((got[ANGLES].to_numpy() - ref[ANGLES].to_numpy())[c])
    assert err.max() < 3.0, err
    com_err = np.linalg.norm(got[COM].to_numpy() - ref[COM].to_numpy(), axis=1)
    assert _rms(com_err[c]) < 0.5


# -- default noise ------------------------------------------------------------------------
def test_default_noise_against_truth(noisy):
    trial, truth = noisy
    got, ref = _read(trial, truth)
    c = _central(len(got))
    err = _rms((got[ANGLES].to_numpy() - ref[ANGLES].to_numpy())[c])
    # Where the bounds come from: 0.4 px at ~620 mm with f ≈ 3150 px is ~0.055 mm per
    # coordinate; on the 6-8-10 mm y-frame that is ~1° of raw pose noise per frame, which
    # the wingbeat smoother (2–3 wingbeats, GCV) takes to ~0.1°. The landmark template
    # (100 anatomy frames, FL–FR 3.6 mm apart) adds a constant rotation of 0.1–0.35° that
    # no smoother removes: the 0.3° holds for what the smoother leaves, i.e. against
    # the truth seen through the template; the total is within the old 0.5°.
    assert err.max() <= 0.5, err
    R_true, _ = _truth_pose(ref)
    seen = Rotation.from_matrix(R_true) * _template_offset(trial, truth)
    ref_seen, _ = continuous_euler(seen.as_matrix())
    err_seen = _rms((got[ANGLES].to_numpy() - np.degrees(ref_seen))[c])
    assert err_seen.max() <= 0.3, err_seen  # issue 13; measured 0.07–0.17° on seeds 0–4
    com_err = np.linalg.norm(got[COM].to_numpy() - ref[COM].to_numpy(), axis=1)
    assert _rms(com_err[c]) <= 0.1  # as before (LOWESS 0.027–0.044 mm on seeds 0–5)
    w, wt = got[OMEGA].to_numpy()[c], ref[OMEGA].to_numpy()[c]
    rel = _rms(w - wt) / _rms(wt)
    # Issue 13's 10 % per axis (LOWESS at 0.8 wingbeat: 8–13 % on seeds 0–5).
    assert rel.max() <= 0.10, rel
    # The smoothing's own bias, reported apart: the truth through the same smoother.
    k = _smoothed_truth(trial, ref)
    bias_angles = _rms((np.degrees(k.euler) - ref[ANGLES].to_numpy())[c])
    bias_rel = _rms(k.omega[c] - wt) / _rms(wt)
    # Measured 0.067° (yaw, the turn is not a cubic over 3 wingbeats) and ≤ 1.6 %.
    assert bias_angles.max() < 0.1 and bias_rel.max() < 0.03, (bias_angles, bias_rel)
    # The manifest says what the smoother chose and the noise it found: the y-frame fits'
    # residuals give the marker noise (~0.055 mm, see above; within 25 %), GCV's residual
    # the per-frame pose noise (~1°).
    man = json.loads((trial / "dfpipe" / "manifest.json").read_text())
    summ = next(e for e in man["stages"] if e["name"] == "body")["summary"]
    assert summ["body_method"] == "wingbeat" and summ["body_harmonics"] >= 1
    assert summ["body_window_samples"] > 2 * window_samples(0.8, 4000, 35)
    assert 0.04 <= summ["marker_noise_estimated"] <= 0.07
    assert 0.5 <= summ["pose_noise_deg_estimated"] <= 1.5
    # The template's noise floor from the anatomy frames' scatter: the standard error of
    # the orientation every frame shares, about x_B, y_B, z_B (Monte Carlo over the anatomy
    # noise of this trial, 150 draws: 0.137, 0.089, 0.178°; one trial's estimate scatters
    # by ~7 %), and the actual offset is within it.
    se = np.array(summ["template_rotation_se_deg"])
    np.testing.assert_allclose(se, [0.137, 0.089, 0.178], rtol=0.25)
    assert summ["template_orientation_se_deg"] == pytest.approx(np.hypot.reduce(se), abs=2e-4)
    offset = np.degrees(_template_offset(trial, truth).as_rotvec())
    assert (np.abs(offset) <= 3 * se).all(), (offset, se)


def test_euler_angles_within_0_3_deg_given_enough_anatomy_frames(tmp_path):
    """Issue 13's 0.3° on the Euler angles is limited by the anatomy template (see
    docs/body-smoothing.md): seed 4 misses it with the generator's 100 still frames (roll
    0.36°, the template alone 0.31°) and meets it with 400, whose template error is half.
    The manifest's standard error says so beforehand: 0.21° (100 frames) → 0.11° (400)."""
    trial, truth = _trial(
        tmp_path, "anat400", seed=4, n_frames=600, calibration="dlt", n_anatomy_frames=400
    )
    got, ref = _read(trial, truth)
    c = _central(len(got))
    err = _rms((got[ANGLES].to_numpy() - ref[ANGLES].to_numpy())[c])
    assert err.max() <= 0.3, err  # measured 0.165 / 0.093 / 0.157°
    man = json.loads((trial / "dfpipe" / "manifest.json").read_text())
    summ = next(e for e in man["stages"] if e["name"] == "body")["summary"]
    assert 0.08 <= summ["template_orientation_se_deg"] <= 0.14  # measured 0.109°
    offset = np.degrees(_template_offset(trial, truth).magnitude())
    assert offset <= 2.5 * summ["template_orientation_se_deg"]  # measured 0.098°


def test_wingbeat_estimated_when_absent(noisy, tmp_path):
    trial, _ = noisy
    t = _copy(trial, tmp_path / "no-hz")
    toml = (t / "trial.toml").read_text()
    (t / "trial.toml").write_text(re.sub(r"\nwingbeat_hz = .*\n", "\n", toml))
    assert main(["run", str(t), "--quiet", "--stages", "body"]) == 0
    man = json.loads((t / "dfpipe" / "manifest.json").read_text())
    assert [e["status"] for e in man["stages"][:2]] == ["reused", "reused"]
    body = next(e for e in man["stages"] if e["name"] == "body")
    # From the wing markers in the y-frame: 5 wingbeats of large flapping, the estimate is
    # good to ~0.01 Hz (0.5 % is the margin); the window is then the one chosen with the
    # given frequency.
    assert body["settled"]["wingbeat_hz"] == pytest.approx(35.0, rel=5e-3)
    assert body["summary"]["wingbeat_source"] == "estimated from wing markers relative to the body"
    given = _settled(trial)
    assert body["settled"]["body_window_samples"] == given["body_window_samples"]
    assert body["settled"]["body_harmonics"] == given["body_harmonics"]
    meta = read_metadata(t / "dfpipe" / "body.parquet")
    assert meta["params"]["wingbeat_hz"] == body["settled"]["wingbeat_hz"]

    # Without wings: from the body's own oscillation (its angular velocity), coarser: the
    # record holds only five wingbeats under the turn, so within 3 %.
    toml = (t / "trial.toml").read_text()
    (t / "trial.toml").write_text(re.sub(r"(?m)^\[wings\.\w+\]\n(?:[^\[\n].*\n|\n)*", "", toml))
    assert main(["run", str(t), "--quiet", "--stages", "body"]) == 0
    man = json.loads((t / "dfpipe" / "manifest.json").read_text())
    body = next(e for e in man["stages"] if e["name"] == "body")
    assert body["summary"]["wingbeat_source"] == "estimated from the body's angular velocity"
    assert body["settled"]["wingbeat_hz"] == pytest.approx(35.0, rel=0.03)


def _without_wingbeat_and_wing_markers(trial, dest, frames: int | None = None):
    """A copy of ``trial`` with no wingbeat_hz, every wing marker NaN, the first ``frames``."""
    t = _copy(trial, dest)
    toml = (t / "trial.toml").read_text()
    (t / "trial.toml").write_text(re.sub(r"\nwingbeat_hz = .*\n", "\n", toml))
    cfg = load_trial(t)
    tab = read_xypts(cfg.tracks, cfg.cameras.n)
    data = tab.data[:frames].copy()
    wing = sorted(p for w in cfg.wings.values() for p in w.marker_names())
    data[:, np.array(wing) - 1] = np.nan
    write_xypts(cfg.tracks, data, names=list(tab.names))
    return t


def test_wingbeat_falls_back_to_the_body_when_the_wing_markers_give_none(noisy, tmp_path, capsys):
    # The audit's case: no wingbeat_hz, every wing marker NaN (e.g. wings not digitised yet).
    trial, _ = noisy
    t = _without_wingbeat_and_wing_markers(trial, tmp_path / "nan-wings")
    capsys.readouterr()
    assert main(["run", str(t), "--stages", "body"]) == 0
    err = capsys.readouterr().err
    reason = "no series with at least half its samples"  # estimate_wingbeat's, for all NaN
    assert (
        f"wingbeat: no estimate from the wing markers relative to the body ({reason}); "
        "estimating it from the body's angular velocity instead"
    ) in err
    assert "estimated from the body's angular velocity (the wing markers gave none)" in err
    man = json.loads((t / "dfpipe" / "manifest.json").read_text())
    body = next(e for e in man["stages"] if e["name"] == "body")
    assert body["status"] == "run"
    assert body["summary"]["wingbeat_source"] == (
        "estimated from the body's angular velocity (the wing markers gave none)"
    )
    assert body["summary"]["wingbeat_wing_markers_failed"] == reason
    # the same estimate as a trial without wings (test_wingbeat_estimated_when_absent)
    assert body["settled"]["wingbeat_hz"] == pytest.approx(35.0, rel=0.03)


def test_wingbeat_error_names_both_sources_when_neither_gives_one(noisy, tmp_path, capsys):
    trial, _ = noisy
    t = _without_wingbeat_and_wing_markers(trial, tmp_path / "short", frames=100)  # 25 ms
    capsys.readouterr()
    assert main(["run", str(t), "--quiet", "--stages", "body"]) == 2
    err = capsys.readouterr().err
    assert re.search(
        r"trial\.toml: \[trial\] wingbeat_hz: absent, and it could not be estimated from the "
        r"wing markers relative to the body \(no series with at least half its samples\) nor "
        r"from the body's angular velocity: .*; give it",
        err,
    ), err


# -- Immelmann ------------------------------------------------------------------------------
def test_immelmann_is_continuous_through_pitch_90(immelmann):
    trial, truth = immelmann
    got, ref = _read(trial, truth)
    # What the generator's "immelmann" is: a half loop with a half roll. On the continuous
    # angles pitch goes from ~30° through 90° to ~160° while the body rolls 180° about its
    # own x axis; on the natural branch the end pose reads upright (roll ≈ 0) with the yaw
    # turned by 180°: the dragonfly comes out heading back.
    assert ref["pitch_deg"].min() < 35 and ref["pitch_deg"].max() > 155
    assert abs(abs(ref["roll_deg"].iloc[-1]) - 180) < 6
    R_true, _ = _truth_pose(ref)
    yaw_nat, _, roll_nat = matrix_to_zyx(R_true[[0, -1]])
    assert abs(np.degrees(roll_nat[1])) < 10
    assert abs(abs((np.degrees(yaw_nat[1] - yaw_nat[0]) + 180) % 360 - 180) - 180) < 20
    # No jump between consecutive frames in any reported angle (at 4000 fps the body turns
    # ≤ 0.6° per frame here; a branch flip would be ~180°).
    steps = np.abs(np.diff(got[ANGLES].to_numpy(), axis=0))
    assert np.nanmax(steps) < 3.0
    # The branch is the truth's (mirrored beyond 90°) except beside the pass.
    cross = int(np.argmin(np.abs(ref["pitch_deg"].to_numpy() - 90)))
    ok = got["euler_branch"].notna().to_numpy().copy()
    ok[cross - 10 : cross + 10] = False
    assert (got.loc[ok, "euler_branch"] == ref.loc[ok, "euler_branch"]).all()
    c = _central(len(got))
    err = _rms((got[ANGLES].to_numpy() - ref[ANGLES].to_numpy())[c])
    # Beside the pole yaw and roll are separately ill-determined (only their sum is): a few
    # degrees there, ~1° RMS over the flight; pitch stays as in level flight.
    assert err[1] <= 0.5 and err.max() <= 2.0, err


def test_immelmann_angular_velocity(immelmann):
    trial, truth = immelmann
    got, ref = _read(trial, truth)
    c = _central(len(got))
    w, wt = got[OMEGA].to_numpy()[c], ref[OMEGA].to_numpy()[c]
    err = _rms(w - wt)
    # Half loop and half roll: every axis carries the manoeuvre (RMS ~13–28 rad/s). Issue
    # 13's 12 % per axis (measured 1–4 %; LOWESS 2–7.5 % on seeds 0–5).
    assert (err / _rms(wt)).max() <= 0.12, err / _rms(wt)
    k = _smoothed_truth(trial, ref)
    assert (_rms(k.omega[c] - wt) / _rms(wt)).max() < 0.05  # the smoother's own bias
    # Next to the pole the Z-Y-X chart is ill-conditioned: ω there is the quaternion fit's.
    near = np.abs(np.cos(np.radians(ref["pitch_deg"].to_numpy()))) < 0.5
    near &= got["omega_source"].notna().to_numpy()
    assert near.sum() > 50 and (got.loc[near, "omega_source"] == "quaternion").all()
    # Orientation: issue 13's 0.4° geodesic RMS (measured 0.22–0.35° on seeds 0–5, most of
    # it the template's constant offset, see test_default_noise_against_truth).
    q = ["qw", "qx", "qy", "qz"]
    ok = got[q].notna().all(axis=1).to_numpy().copy()
    ok[: c.start] = ok[c.stop :] = False
    r = Rotation.from_quat(got.loc[ok, q].to_numpy(), scalar_first=True)
    r_true = Rotation.from_quat(ref.loc[ok, q].to_numpy(), scalar_first=True)
    assert np.degrees(_rms((r * r_true.inv()).magnitude())) <= 0.4
