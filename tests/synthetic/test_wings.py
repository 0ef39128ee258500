"""The wings stage end to end on synthetic trials, against the generator's truth.

Two ways in. ``_run_truth_body``: calibration and triangulation run as usual, the body
stage is replaced by the truth's body.parquet, so every error is the wings stage's own (the
math must invert the generator to rounding when there is no noise). With noise these
trials use the true DLT (``calibration="dlt"``), whose lab frame is the truth's, so that
the truth body pose and the triangulated markers share one frame. ``_dfpipe`` (last
section): `dfpipe run` with the registered stages, the body pose from the body stage.

Truth for γ, β, η: with no deviation, the generating planes; with deviation, the issue's
"same minimisation done on the true wing frames" (``_truth_planes``), and the true angles
are then the true frames seen through those planes.

Tolerances and where they come from:
- noise-free: float64 rounding through triangulation, the body transform, the SVDs and
  two least-squares fits (~1e-12 relative); the issue's 1e-6 (mm, deg) leaves room.
- default noise (0.4 px ≈ 0.06 mm of 3D noise on markers 3–30 mm apart): the issue's
  0.3 mm, 1° and 2°; measured with the true pose over seeds 0.01–0.05 mm, ≤ 0.55°, and
  at the mid station 0.34–0.64° (stroke), 0.27–0.39° (deviation), 0.58–0.82° (pitch).
- two-marker layout (0.2 mm per coordinate, chord lever 3 mm): see that test.
"""

from __future__ import annotations

import json
import re
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from dfpipe.pipeline.cli import main
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.runner import Stage, StageResult, Table, run_trial
from dfpipe.pipeline.smoothing import lowess, window_samples
from dfpipe.pipeline.stages import REGISTRY
from dfpipe.pipeline.stages import wings as wings_stage
from dfpipe.pipeline.strokeplane import fit_stroke_plane
from dfpipe.pipeline.synth import make_trial, write_trial
from dfpipe.pipeline.synth.writer import dumps_toml
from dfpipe.pipeline.wings import MIRROR, wing_angles

WINGS = ("LF", "RF", "LH", "RH")
PAIRS = {"fore": ("LF", "RF"), "hind": ("LH", "RH")}


# -- helpers -------------------------------------------------------------------------------
def _truth_body_stage(truth_dir) -> Stage:
    def compute(ctx):
        df = pd.read_parquet(truth_dir / "body.parquet").drop(columns="trial")
        return StageResult({"body.parquet": Table(df, {})})

    return Stage(
        name="body",
        outputs=("body.parquet",),
        compute=compute,
        inputs=lambda cfg: [],
        params=lambda cfg: {"truth": str(truth_dir)},
        skip=lambda cfg: None,
        requires=("triangulation",),
    )


def _run_truth_body(trial_dir, truth_dir):
    registry = {
        "calibration": REGISTRY["calibration"],
        "triangulation": REGISTRY["triangulation"],
        "body": _truth_body_stage(truth_dir),
        "wings": wings_stage.STAGE,
    }
    manifest = run_trial(load_trial(trial_dir), registry, log=lambda m: None)
    return manifest, {
        n: pd.read_parquet(trial_dir / "dfpipe" / f"{n}.parquet")
        for n in ("hinges", "stroke_planes", "wings")
    }


def _write(tmp_path_factory, name, **kw):
    synth = make_trial(kw.pop("preset", "small-arena"), **kw)
    trial, truth = write_trial(synth, tmp_path_factory.mktemp(name) / "trial")
    return synth, trial, truth


def _true_frames_left(synth, w):
    """The truth's first wing frames of wing w in left-wing (mirrored) coordinates."""
    R = synth.wings[w].R_BW1
    return R if w[0] == "L" else MIRROR @ R


def _truth_planes(synth):
    """The issue's truth for γ, β, η: the same minimisation on the true wing frames."""
    out = {}
    for pair, ws in PAIRS.items():
        fit = fit_stroke_plane(np.concatenate([_true_frames_left(synth, w) for w in ws]))
        out[pair] = (fit.gamma, fit.beta, fit.eta)
    return out


def _merged(got, truth_dir):
    ref = pd.read_parquet(truth_dir / "wings.parquet")
    m = got.merge(ref, on=["frame", "wing", "station"], suffixes=("", "_true"))
    assert len(m) == len(got)
    return m


def _rms(x):
    return float(np.sqrt(np.nanmean(np.asarray(x) ** 2)))


# -- noise-free ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    synth, trial, truth = _write(
        tmp_path_factory, "clean", seed=4, n_frames=400, noise_px=0.0, deviation_deg=0.0
    )
    manifest, out = _run_truth_body(trial, truth)
    return synth, truth, manifest, out


def test_noise_free_hinges(clean):
    _, truth, _, out = clean
    h = out["hinges"].set_index("wing")
    assert list(h.index) == list(WINGS)
    ref = pd.read_parquet(truth / "hinges.parquet").set_index("wing")
    err = np.linalg.norm(h[["x", "y", "z"]] - ref.loc[h.index, ["x", "y", "z"]], axis=1)
    assert err.max() < 1e-6, err  # mm
    assert (h.loc[["RF", "RH"], "y"] < 0).all()  # reported in the real, unreflected body frame
    assert h["rms"].max() < 1e-9 and not h["planar"].any()


def test_noise_free_stroke_planes_are_the_generators(clean):
    _, truth, _, out = clean
    p = out["stroke_planes"].set_index("pair")
    ref = pd.read_parquet(truth / "stroke_planes.parquet").set_index("pair")
    cols = ["gamma_deg", "beta_deg", "eta_deg"]
    np.testing.assert_allclose(
        p.loc[["fore", "hind"], cols], ref.loc[["fore", "hind"], cols], atol=1e-6
    )
    assert p["rms_deviation_deg"].max() < 1e-6


def test_noise_free_wing_angles_every_wing_and_station(clean):
    _, truth, _, out = clean
    m = _merged(out["wings"], truth)
    assert set(m["wing"]) == set(WINGS) and set(m["station"]) == {"inner", "mid", "outer"}
    for col in ("stroke_deg", "deviation_deg", "pitch_deg"):
        err = (m[col] - m[f"{col}_true"]).abs()
        assert err.max() < 1e-6, (col, err.max())  # deg, NaN frames are skipped by max()
    # Right wings are mirrored: symmetric flapping gives the left wing's angles.
    w = out["wings"].set_index(["frame", "station", "wing"])["pitch_deg"].unstack("wing")
    ok = w[["LF", "RF"]].notna().all(axis=1)
    np.testing.assert_allclose(w.loc[ok, "LF"], w.loc[ok, "RF"], atol=1e-6)


def test_noise_free_nan_only_where_markers_are_missing(clean):
    _, truth, _, out = clean
    pts = pd.read_parquet(truth / "points3d.parquet")
    seen = pts.pivot(index="frame", columns="name", values="seen")
    got = out["wings"].set_index(["frame", "wing", "station"])["stroke_deg"]
    n_nan = 0
    for w in WINGS:
        le = seen[[f"{w}_{st}_LE" for st in ("inner", "mid", "outer")]].sum(axis=1) >= 2
        for st in ("inner", "mid", "outer"):
            chord = seen[[f"{w}_{st}_{r}" for r in ("LE", "C", "TE")]].sum(axis=1) >= 2
            expected_nan = ~(le & chord)
            nan = got.xs((w, st), level=("wing", "station")).isna()
            assert (nan.to_numpy() == expected_nan.loc[nan.index].to_numpy()).all(), (w, st)
            n_nan += int(nan.sum())
    assert n_nan > 0  # the occlusion does leave some frames without a line


def test_noise_free_rates_are_the_smoother_derivative(clean):
    _, truth, manifest, out = clean
    m = _merged(out["wings"], truth)
    n = window_samples(0.4, 4000.0, 35.0)
    for col in ("stroke", "pitch"):
        for w in ("LF", "RH"):
            s = m[(m.wing == w) & (m.station == "mid")].sort_values("frame")
            # Identical to LOWESS of the true angles (ours equal them to 1e-12°).
            ref = lowess(
                s[f"{col}_deg_true"].where(s[f"{col}_deg"].notna()).to_numpy(), 1 / 4000, n
            ).d1
            np.testing.assert_allclose(s[f"{col}_rate"], ref, atol=1e-6, rtol=1e-9)
    # Against the analytic stroke rate: away from the ends (asymmetric windows there), the
    # local cubic over 0.4 wingbeat of a sinusoid is off by 0.2 % of its amplitude
    # (38° × 2π × 35 Hz ≈ 8400 °/s); beside the occlusion gaps, where fewer samples are
    # fitted, up to 1.2 %.
    s = m[(m.station == "mid") & m.frame.between(1 + n, 400 - n)]
    err = (s["stroke_rate"] - s["stroke_rate_true"]).abs()
    assert err.max() < 0.02 * 38 * 2 * np.pi * 35
    entry = next(e for e in manifest["stages"] if e["name"] == "wings")
    assert entry["status"] == "run" and entry["summary"]["wingbeat_source"] == "trial.toml"
    assert any("NaN in" in w for w in entry["warnings"])


def test_noise_free_with_deviation_the_planes_are_the_minimisation(tmp_path_factory):
    synth, trial, truth = _write(
        tmp_path_factory, "dev", seed=7, n_frames=300, noise_px=0.0, occlusion=False
    )
    _, out = _run_truth_body(trial, truth)
    ref = _truth_planes(synth)
    p = out["stroke_planes"].set_index("pair")
    for pair in PAIRS:
        np.testing.assert_allclose(
            p.loc[pair, ["gamma_deg", "beta_deg", "eta_deg"]].to_numpy(float),
            np.degrees(ref[pair]),
            atol=1e-6,
        )
    # Angles against the true frames seen through the same planes, every station.
    w = out["wings"]
    for name in WINGS:
        pair = "fore" if name[1] == "F" else "hind"
        expect = np.degrees(wing_angles(_true_frames_left(synth, name), *ref[pair]))
        for st in ("inner", "mid", "outer"):
            got = w[(w.wing == name) & (w.station == st)].sort_values("frame")
            got = got[["stroke_deg", "deviation_deg", "pitch_deg"]].to_numpy()
            np.testing.assert_allclose(got, expect, atol=1e-6)


# -- default noise -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    synth, trial, truth = _write(tmp_path_factory, "noisy", seed=5, n_frames=400, calibration="dlt")
    _, out = _run_truth_body(trial, truth)
    return synth, truth, out


def test_default_noise_hinges_and_planes(noisy):
    synth, truth, out = noisy
    h = out["hinges"].set_index("wing")
    ref = pd.read_parquet(truth / "hinges.parquet").set_index("wing")
    err = np.linalg.norm(h[["x", "y", "z"]] - ref.loc[h.index, ["x", "y", "z"]], axis=1)
    assert err.max() <= 0.3, err  # mm (issue); measured ≤ 0.08
    p = out["stroke_planes"].set_index("pair")
    for pair, plane in _truth_planes(synth).items():
        got = p.loc[pair, ["gamma_deg", "beta_deg", "eta_deg"]].to_numpy(float)
        np.testing.assert_allclose(got, np.degrees(plane), atol=1.0)  # deg (issue)


def test_default_noise_wing_angles(noisy):
    synth, _, out = noisy
    planes = _truth_planes(synth)
    w = out["wings"]
    for name in WINGS:
        # The truth: the true wing frames seen through the truth's planes (the same
        # minimisation on the true frames; with 3° of deviation these differ from the
        # generating planes by up to ~0.6°, and so does the truth table's stroke).
        pair = "fore" if name[1] == "F" else "hind"
        expect = np.degrees(wing_angles(_true_frames_left(synth, name), *planes[pair]))
        got = w[(w.wing == name) & (w.station == "mid")].sort_values("frame")
        err = got[["stroke_deg", "deviation_deg", "pitch_deg"]].to_numpy() - expect
        rms = np.sqrt(np.nanmean(err**2, axis=0))
        # Issue: stroke and deviation RMS ≤ 1°, pitch ≤ 2° at the mid station; measured
        # over seeds 0.34–0.64°, 0.27–0.39°, 0.58–0.82°.
        assert rms[0] <= 1.0 and rms[1] <= 1.0 and rms[2] <= 2.0, (name, rms)
        assert np.isnan(err[:, 0]).mean() < 0.02  # two markers of three draw a line


def test_pitch_asymmetry_shows_with_its_sign_and_size(tmp_path_factory):
    asym = 6.0  # left minus right mean pitch, deg (the roll recovery of thesis ch. 5)
    _, trial, truth = _write(
        tmp_path_factory, "asym", seed=6, n_frames=400, calibration="dlt", pitch_asymmetry_deg=asym
    )
    _, out = _run_truth_body(trial, truth)
    w = out["wings"].set_index(["frame", "station", "wing"])["pitch_deg"].unstack("wing")
    for left, right in PAIRS.values():
        diff = (w[left] - w[right]).groupby(level="station").mean()
        np.testing.assert_allclose(diff, asym, atol=1.0)


# -- the two-marker layout (large arena, 3D tracks at 200 fps) ------------------------------
def test_two_marker_layout(tmp_path_factory):
    synth, trial, truth = _write(
        tmp_path_factory, "large", preset="large-arena", seed=5, n_frames=400, noise_mm=0.2
    )
    _, out = _run_truth_body(trial, truth)
    m = _merged(out["wings"], truth)
    assert set(m.station) == {"span"}
    e_stroke = m.stroke_deg - m.stroke_deg_true
    e_pitch = m.pitch_deg - m.pitch_deg_true
    # Stroke: within 3° RMS (issue); measured 1.1–1.9° per wing over seeds.
    for name in WINGS:
        assert _rms(e_stroke[m.wing == name]) <= 3.0
    # Pitch rests on the inner bead's 3 mm offset from the span line: 0.2 mm of noise per
    # coordinate gives any per-frame estimate a floor of σ·√(1 + 0.6²)/3 mm ≈ 4.5° RMS (the
    # outer bead's noise tilts the span, by 0.6 × as much at the inner bead). So "within
    # 3°" is asked of what is recovered beyond that noise: the mean pitch of every
    # downstroke and upstroke, per wing (measured ≤ 2.1°; a 0.1–0.2 mm hinge error moves
    # the chord of a 3 mm lever by up to ~3° at some stroke phases). The per-frame RMS
    # must sit at the floor (measured 4.3–4.9°).
    floor = np.degrees(0.2 * np.sqrt(1 + 0.6**2) / 3.0)
    for name in WINGS:
        down = synth.wings[name].rates[:, 0] < 0  # stroke decreasing
        e = e_pitch[m.wing == name].to_numpy()  # rows are frame-ordered per wing
        assert abs(np.nanmean(e[down])) <= 3.0 and abs(np.nanmean(e[~down])) <= 3.0, name
        assert _rms(e) <= 1.15 * floor, name
    assert out["hinges"]["rms"].max() < 0.3


def test_hinge_symmetry_fits_each_pair_as_mirror_images(tmp_path_factory):
    """[wings] hinge_symmetry = true: one centre per pair, mirrored about the body x–z plane.

    With the true body pose (large arena, 0.2 mm) both wings' markers then fix one centre:
    over seeds 0–5 the RMS hinge error over the four wings falls from 0.06–0.19 mm to
    0.04–0.15 mm and deviation from 1.14–1.32° to 1.12–1.15° (seed 5: 0.078 → 0.051 mm).
    """
    _, trial, truth = _write(
        tmp_path_factory, "sym", preset="large-arena", seed=5, n_frames=400, noise_mm=0.2
    )
    sym = trial.parent / "sym"
    shutil.copytree(trial, sym)
    toml = sym / "trial.toml"
    toml.write_text(
        toml.read_text().replace("[wings.LF]", "[wings]\nhinge_symmetry = true\n\n[wings.LF]", 1)
    )
    ref = pd.read_parquet(truth / "hinges.parquet").set_index("wing")
    err = {}
    for name, folder in (("own", trial), ("sym", sym)):
        _, out = _run_truth_body(folder, truth)
        h = out["hinges"].set_index("wing")
        err[name] = np.linalg.norm(h[list("xyz")] - ref.loc[h.index, list("xyz")], axis=1)
        if name == "sym":
            for left, right in PAIRS.values():
                np.testing.assert_allclose(
                    h.loc[right, list("xz")], h.loc[left, list("xz")], atol=1e-12
                )
                assert h.loc[right, "y"] == pytest.approx(-h.loc[left, "y"], abs=1e-12)
            dev = _merged(out["wings"], truth)
            assert _rms(dev.deviation_deg - dev.deviation_deg_true) <= 1.2  # measured 1.15°
    rms = {k: float(np.sqrt(np.mean(e**2))) for k, e in err.items()}
    assert rms["sym"] <= 0.8 * rms["own"], rms  # measured 0.051 vs 0.078 mm
    assert err["sym"].max() <= 0.15  # measured 0.064 mm (the 0.6 mm)


# -- wings, stations and markers absent -----------------------------------------------------
def test_absent_wings_and_stations_are_absent_and_gaps_are_nan(tmp_path_factory):
    synth = make_trial(
        "small-arena", seed=8, n_frames=300, noise_px=0.0, occlusion=False, deviation_deg=0.0
    )
    lf = [i for i, n in enumerate(synth.marker_names) if n.startswith("LF_")]
    synth.tracks.data[100:130, lf] = np.nan  # LF unseen for 30 frames
    synth.tracks.clean[100:130, lf] = np.nan
    trial, truth = write_trial(synth, tmp_path_factory.mktemp("partial") / "trial")
    doc = tomllib.loads((trial / "trial.toml").read_text())
    del doc["wings"]["RH"]
    del doc["wings"]["LF"]["outer"]
    (trial / "trial.toml").write_text(dumps_toml(doc))
    manifest, out = _run_truth_body(trial, truth)

    w = out["wings"]
    assert sorted(out["hinges"]["wing"]) == ["LF", "LH", "RF"]
    assert set(w["wing"]) == {"LF", "RF", "LH"}
    assert set(w.loc[w.wing == "LF", "station"]) == {"inner", "mid"}
    assert set(out["stroke_planes"]["pair"]) == {"fore", "hind"}  # hind from LH alone
    m = _merged(w, truth)
    lf_gap = (m.wing == "LF") & m.frame.between(synth.frames[100], synth.frames[129])
    assert m.loc[lf_gap, ["stroke_deg", "pitch_deg", "stroke_rate"]].isna().all().all()
    rest = m[~lf_gap]
    assert rest[["stroke_deg", "deviation_deg", "pitch_deg"]].notna().all().all()
    assert (rest.stroke_deg - rest.stroke_deg_true).abs().max() < 1e-6
    warnings = next(e for e in manifest["stages"] if e["name"] == "wings")["warnings"]
    assert any(w.startswith("LF inner: NaN in 30 of 300 frames") for w in warnings), warnings


def test_wingbeat_from_the_stroke_angle_when_not_given(tmp_path_factory):
    _, trial, truth = _write(
        tmp_path_factory, "hz", seed=9, n_frames=800, noise_px=0.0, wingbeat_hz=31.0
    )
    doc = tomllib.loads((trial / "trial.toml").read_text())
    del doc["trial"]["wingbeat_hz"]
    (trial / "trial.toml").write_text(dumps_toml(doc))
    manifest, out = _run_truth_body(trial, truth)
    entry = next(e for e in manifest["stages"] if e["name"] == "wings")
    assert entry["summary"]["wingbeat_source"] == "stroke angle"
    # 6.2 wingbeats of a clean stroke: ``estimate_wingbeat`` on a pure 31 Hz cosine of this
    # length is within 0.2 % (within 4 % on 3 wingbeats: its detrending absorbs some).
    assert entry["summary"]["wingbeat_hz"] == pytest.approx(31.0, rel=5e-3)
    assert out["wings"]["stroke_rate"].notna().mean() > 0.95


def test_stage_is_reused_when_nothing_changed(tmp_path_factory):
    _, trial, truth = _write(
        tmp_path_factory, "reuse", seed=10, n_frames=120, noise_px=0.0, calibration="dlt"
    )
    _run_truth_body(trial, truth)
    manifest, _ = _run_truth_body(trial, truth)
    assert next(e for e in manifest["stages"] if e["name"] == "wings")["status"] == "reused"
    shutil.rmtree(trial / "dfpipe")


def test_a_pure_flap_warns_that_the_hinge_is_undetermined(tmp_path_factory):
    import dataclasses

    from dfpipe.pipeline.synth import PRESETS

    base = PRESETS["small-arena"]
    flat = dataclasses.replace(base.fore, pitch_down_deg=80.0, pitch_up_deg=80.0 + 1e-9)
    preset = dataclasses.replace(base, fore=flat, deviation_deg=0.0)
    synth = make_trial(preset, seed=11, n_frames=200, noise_px=0.0, calibration="dlt")
    trial, truth = write_trial(synth, tmp_path_factory.mktemp("flap") / "trial")
    manifest, out = _run_truth_body(trial, truth)
    h = out["hinges"].set_index("wing")
    assert h.loc[["LF", "RF"], "planar"].all() and not h.loc[["LH", "RH"], "planar"].any()
    warnings = next(e for e in manifest["stages"] if e["name"] == "wings")["warnings"]
    assert sum("too planar to fix the hinge" in w for w in warnings) == 2
    # Held in the plane the leading edge sweeps, which holds the hinge: still exact here.
    ref = pd.read_parquet(truth / "hinges.parquet").set_index("wing")
    err = np.linalg.norm(h[["x", "y", "z"]] - ref.loc[h.index, ["x", "y", "z"]], axis=1)
    assert err.max() < 1e-6


# -- end to end through `dfpipe run` (the registered body stage's pose) ---------------------
def _dfpipe(tmp_path_factory, name, **kw):
    """Write a synthetic trial and run it with `dfpipe run` (the registered stages)."""
    from dfpipe.pipeline.cli import main

    synth, trial, truth = _write(tmp_path_factory, name, **kw)
    assert main(["run", str(trial), "--quiet"]) == 0
    names = ("body", "hinges", "stroke_planes", "wings")
    return synth, truth, {n: pd.read_parquet(trial / "dfpipe" / f"{n}.parquet") for n in names}


def _body_pose_error(out, truth_dir):
    """Largest rotation (deg) and centre-of-mass (mm) error of body.parquet vs the truth."""
    from scipy.spatial.transform import Rotation

    ref = pd.read_parquet(truth_dir / "body.parquet").set_index("frame")
    got = out["body"].set_index("frame").loc[ref.index]
    q = ["qw", "qx", "qy", "qz"]
    ok = got[q].notna().all(axis=1)
    r_got = Rotation.from_quat(got.loc[ok, q].to_numpy(), scalar_first=True)
    r_ref = Rotation.from_quat(ref.loc[ok, q].to_numpy(), scalar_first=True)
    rot = np.degrees((r_got * r_ref.inv()).magnitude().max())
    c = ["com_x", "com_y", "com_z"]
    return rot, float(
        np.linalg.norm(got.loc[ok, c].to_numpy() - ref.loc[ok, c].to_numpy(), axis=1).max()
    )


def test_dfpipe_run_noise_free(tmp_path_factory):
    """Through `dfpipe run` the wings see the body stage's pose, which is smoothed (the
    default wingbeat smoother; with the thesis's LOWESS over 0.8 wingbeat the body's 2°
    wingbeat oscillation of pitch comes out damped by ~0.2° even without noise). The wing
    results inherit that error, and the bounds here are derived from it, not from rounding
    (with the true pose the same chain is exact to 1e-6, tests above)."""
    _, truth, out = _dfpipe(
        tmp_path_factory, "e2e_clean", seed=4, n_frames=400, noise_px=0.0, deviation_deg=0.0
    )
    rot_deg, com_mm = _body_pose_error(out, truth)
    assert rot_deg < 0.5  # the body stage's own accuracy, as measured here (~0.23°)
    h = out["hinges"].set_index("wing")
    ref = pd.read_parquet(truth / "hinges.parquet").set_index("wing")
    err = np.linalg.norm(h[["x", "y", "z"]] - ref.loc[h.index, ["x", "y", "z"]], axis=1)
    reach = np.linalg.norm(ref[["x", "y", "z"]], axis=1).max()  # hinge distance from the CoM
    assert err.max() <= com_mm + np.radians(rot_deg) * reach  # measured 0.013 of 0.032 mm
    m = _merged(out["wings"], truth)
    for col in ("stroke_deg", "deviation_deg", "pitch_deg"):
        # A body rotation error δ turns every wing frame by δ; the stroke-plane fit adds
        # at most as much again.
        assert (m[col] - m[f"{col}_true"]).abs().max() <= 2 * rot_deg, col
    p = out["stroke_planes"].set_index("pair")
    ref_p = pd.read_parquet(truth / "stroke_planes.parquet").set_index("pair")
    cols = ["gamma_deg", "beta_deg", "eta_deg"]
    np.testing.assert_allclose(
        p.loc[["fore", "hind"], cols], ref_p.loc[["fore", "hind"], cols], atol=rot_deg
    )


def test_dfpipe_run_default_noise(tmp_path_factory):
    synth, truth, out = _dfpipe(tmp_path_factory, "e2e_noisy", seed=13, n_frames=400)
    h = out["hinges"].set_index("wing")
    ref = pd.read_parquet(truth / "hinges.parquet").set_index("wing")
    err = np.linalg.norm(h[["x", "y", "z"]] - ref.loc[h.index, ["x", "y", "z"]], axis=1)
    assert err.max() <= 0.3  # mm (issue); measured 0.06–0.13 over five seeds
    planes = _truth_planes(synth)
    p = out["stroke_planes"].set_index("pair")
    for pair, plane in planes.items():
        got = p.loc[pair, ["gamma_deg", "beta_deg", "eta_deg"]].to_numpy(float)
        np.testing.assert_allclose(got, np.degrees(plane), atol=1.0)  # deg (issue); ≤ 0.67
    errs = []
    for name in WINGS:
        pair = "fore" if name[1] == "F" else "hind"
        expect = np.degrees(wing_angles(_true_frames_left(synth, name), *planes[pair]))
        got = out["wings"].query("wing == @name and station == 'mid'").sort_values("frame")
        errs.append(got[["stroke_deg", "deviation_deg", "pitch_deg"]].to_numpy() - expect)
    rms = np.sqrt(np.nanmean(np.concatenate(errs) ** 2, axis=0))
    # Issue: stroke, deviation ≤ 1°, pitch ≤ 2° at the mid station, the four wings pooled.
    # Measured over five seeds 0.51–0.75°, 0.38–0.79°, 0.67–0.82°: the body pose's noise
    # (y-frame edges of 6–10 mm) now adds to the wing markers' own.
    assert rms[0] <= 1.0 and rms[1] <= 1.0 and rms[2] <= 2.0, rms


def test_dfpipe_run_two_marker_layout(tmp_path_factory):
    synth, truth, out = _dfpipe(
        tmp_path_factory, "e2e_large", preset="large-arena", seed=5, n_frames=400, noise_mm=0.2
    )
    m = _merged(out["wings"], truth)
    assert set(m.station) == {"span"}
    # Issue 13's large-arena bounds at 0.2 mm (seed 5 held out; the smoother's settings were
    # tuned on seeds 100–105). Body orientation ≤ 1.5° geodesic RMS: the wingbeat smoother
    # spans 24–32 wingbeats here (LOWESS's 7 samples: 2.3°; measured 0.7–1.5° on seeds 0–5).
    ref = pd.read_parquet(truth / "body.parquet")
    q = ["qw", "qx", "qy", "qz"]
    ok = out["body"][q].notna().all(axis=1).to_numpy()
    r = Rotation.from_quat(out["body"].loc[ok, q].to_numpy(), scalar_first=True)
    r_true = Rotation.from_quat(ref.loc[ok, q].to_numpy(), scalar_first=True)
    assert np.degrees(_rms((r * r_true.inv()).magnitude())) <= 1.5
    # Hinges ≤ 0.6 mm (LOWESS body pose: 0.32–0.82 mm; now 0.10–0.47 mm on seeds 0–5).
    h = out["hinges"].set_index("wing")
    hr = pd.read_parquet(truth / "hinges.parquet").set_index("wing")
    err = np.linalg.norm(h[["x", "y", "z"]] - hr.loc[h.index, ["x", "y", "z"]], axis=1)
    assert err.max() <= 0.6, err
    # Stroke within 3° RMS (issue), the four wings pooled; measured 1.25–1.95° on seeds 0–5
    # (2.0–3.2° with the LOWESS body pose).
    assert _rms(m.stroke_deg - m.stroke_deg_true) <= 3.0
    # Pitch: the per-frame floor of test_two_marker_layout (σ·√(1 + 0.6²)/3 mm = 4.45°),
    # and the body pose, whose error follows the stroke phase. Issue 13: ≤ 1.2 × the floor
    # (measured 4.49–4.72° pooled on seeds 0–5, LOWESS body pose 4.8–5.6°); the
    # half-stroke means within 3.3° over four seeds (2.1° with the true pose).
    floor = np.degrees(0.2 * np.sqrt(1 + 0.6**2) / 3.0)
    for name in WINGS:
        down = synth.wings[name].rates[:, 0] < 0
        e = (m.pitch_deg - m.pitch_deg_true)[m.wing == name].to_numpy()
        assert abs(np.nanmean(e[down])) <= 4.0 and abs(np.nanmean(e[~down])) <= 4.0, name
        assert _rms(e) <= 1.2 * floor, name


def test_without_a_centre_of_mass_the_wings_say_why_they_are_nan(tmp_path):
    trial = tmp_path / "t"
    shutil.copytree(Path(__file__).parents[2] / "data" / "sample_trial", trial)
    toml = trial / "trial.toml"
    # drop the [center_of_mass] table (up to the next table header)
    toml.write_text(
        re.sub(r"^\[center_of_mass\].*?(?=^\[)", "", toml.read_text(), flags=re.S | re.M)
    )
    assert main(["run", str(trial), "--quiet"]) == 0
    wings = pd.read_parquet(trial / "dfpipe" / "wings.parquet")
    assert wings["stroke_deg"].isna().all()
    man = json.loads((trial / "dfpipe" / "manifest.json").read_text())
    assert any("no centre of mass" in w for w in man["warnings"])
