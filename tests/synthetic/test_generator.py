"""The synthetic trial generator against its own truth, read back from the files it writes.

Tolerances: noise-free files are written at full (round-trip) precision, so anything
rebuilt from them is exact up to rounding in float64 (~1e-13 relative); 1e-9 leaves room.
Measured noise σ is checked to a few % because ~10⁵ samples give a ~0.3 % standard error.
"""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from dfpipe.calibration.camera import Camera, Rig
from dfpipe.calibration.distortion import Radial2
from dfpipe.calibration.dlt import flip_v, project
from dfpipe.calibration.triangulate import triangulate
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.euler import matrix_to_zyx, zyx_to_matrix
from dfpipe.pipeline.pointfiles import read_dlt, read_xypts, read_xyz
from dfpipe.pipeline.strokeplane import fit_stroke_plane
from dfpipe.pipeline.synth import PRESETS, make_trial, write_trial
from dfpipe.pipeline.synth.body import body_motion
from dfpipe.pipeline.synth.presets import apply_overrides
from dfpipe.pipeline.synth.wings import spec_stroke_planes
from dfpipe.pipeline.synth.writer import dumps_toml, truth_tables

VOLUME = 150.0  # mm, the small arena's filming volume
WINGS = ("LF", "RF", "LH", "RH")
H = 1024


# -- fixtures: each trial written once per module -------------------------------------------
@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """Noise-free small-arena trial (occlusion on), 300 frames."""
    out = tmp_path_factory.mktemp("clean") / "trial"
    return write_trial(make_trial("small-arena", seed=1, n_frames=300, noise_px=0.0), out)


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    out = tmp_path_factory.mktemp("noisy") / "trial"
    return write_trial(make_trial("small-arena", seed=2), out)


@pytest.fixture(scope="module")
def large(tmp_path_factory):
    out = tmp_path_factory.mktemp("large") / "trial"
    return write_trial(make_trial("large-arena", seed=3), out)


def _toml(trial_dir):
    return tomllib.loads((trial_dir / "trial.toml").read_text())


def _truth(truth_dir, name):
    if name == "truth.json":
        return json.loads((truth_dir / name).read_text())
    return pd.read_parquet(truth_dir / f"{name}.parquet")


def _points(truth_dir):
    """Truth points3d as (F, M, 3) and n_cams (F, M)."""
    df = _truth(truth_dir, "points3d")
    F, M = df.frame.nunique(), df.point.nunique()
    return df[["x", "y", "z"]].to_numpy().reshape(F, M, 3), df, (F, M)


def _body(truth_dir):
    b = _truth(truth_dir, "body")
    R = b[[f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]].to_numpy().reshape(-1, 3, 3)
    return b, R, b[["com_x", "com_y", "com_z"]].to_numpy()


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# -- reference implementations of conventions.md, written independently of dfpipe ----------
def body_axes(FL, FR, R):
    """R_LB (..., 3, 3) from the landmarks by the conventions.md construction."""
    y = _unit(FL - FR)
    foot = FR + np.sum((R - FR) * y, axis=-1, keepdims=True) * y
    x = _unit(foot - R)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def yframe_axes(p1, p2, p3):
    """The y-frame's own frame: origin p1, x to p2, z = unit((p2−p1)×(p3−p1))."""
    x = _unit(p2 - p1)
    z = _unit(np.cross(p2 - p1, p3 - p1))
    return np.stack([x, np.cross(z, x), z], axis=-1)


def stroke_frame(gamma, beta):
    c, s = np.cos(gamma), np.sin(gamma)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    z = Rz @ [np.sin(beta), 0, np.cos(beta)]
    x = Rz @ [0, 1, 0]
    return np.column_stack([x, np.cross(z, x), z])


def _line(P):
    """Principal direction of points P (F, K, 3) by SVD (thesis eq. 4.12)."""
    _, _, vt = np.linalg.svd(P - P.mean(axis=1, keepdims=True))
    return vt[:, 0]


def reference_wing_angles(truth_dir, two_marker):
    """(stroke, deviation, pitch) in deg, {(wing, station): (F, 3)}, from the truth markers."""
    xyz, _, _ = _points(truth_dir)
    _, R, com = _body(truth_dir)
    info = _truth(truth_dir, "truth.json")
    hinges = _truth(truth_dir, "hinges").set_index("wing")
    planes = _truth(truth_dir, "stroke_planes").set_index("pair")
    mB = np.einsum("fji,fmj->fmi", R, xyz - com[:, None])  # R_LB^T (m − com)
    out = {}
    for w in WINGS:
        flip = np.array([1.0, -1.0 if w[0] == "R" else 1.0, 1.0])
        hinge = hinges.loc[w, ["x", "y", "z"]].to_numpy(dtype=float) * flip
        pts = {k: mB[:, np.array(v) - 1] * flip for k, v in info["wing_points"][w].items()}
        pl = planes.loc["fore" if w[1] == "F" else "hind"]
        eta = np.radians(pl.eta_deg)
        R_BS = stroke_frame(np.radians(pl.gamma_deg), np.radians(pl.beta_deg))
        if two_marker:
            inner, outer = pts["span"][:, 0], pts["span"][:, 1]
            span = _unit(outer - hinge)
            rel = inner - hinge
            chords = {"span": _unit(rel - np.sum(rel * span, -1, keepdims=True) * span)}
        else:
            le = np.stack([pts[st][:, 0] for st in ("inner", "mid", "outer")], axis=1)
            span = _line(le)
            span *= np.sign(np.sum((le[:, 2] - hinge) * span, -1, keepdims=True))
            chords = {}
            for st, p in pts.items():
                c = _line(p)
                chords[st] = c * np.sign(np.sum((p[:, 2] - p[:, 0]) * c, -1, keepdims=True))
        for st, chord in chords.items():
            z = _unit(np.cross(span, chord))
            y = np.cross(z, span)
            x_w = np.cos(eta) * span + np.sin(eta) * y
            R_BW = np.stack([x_w, np.cross(z, x_w), z], axis=-1)
            M = np.einsum("ji,fjk->fik", R_BS, R_BW)  # R_SW
            out[w, st] = np.degrees(
                np.stack(
                    [
                        np.arctan2(M[:, 1, 0], M[:, 0, 0]),
                        np.arcsin(M[:, 2, 0]),
                        np.arctan2(-M[:, 2, 1], M[:, 2, 2]),
                    ],
                    -1,
                )
            )
    return out


# -- the trial folder ------------------------------------------------------------------------
def test_trial_toml_has_the_spec_keys_and_loads(clean):
    trial_dir, truth_dir = clean
    doc = _toml(trial_dir)
    assert doc["trial"] == {
        "name": "synth-small-arena-seed1",
        "fps": 4000.0,
        "first_frame": 1,
        "wingbeat_hz": 35.0,
        "units": "mm",
    }
    assert doc["cameras"]["names"] == ["cam1", "cam2", "cam3"]
    assert doc["cameras"]["origin"] == "bottom-left"
    assert doc["cameras"]["image_size"] == [[1024, 1024]] * 3
    assert doc["calibration"]["wand_length"] == 20.0
    assert set(doc["calibration"]) == {"wand", "wand_length", "axes", "gravity", "distortion"}
    assert doc["tracks"] == {"file": "tracks_xypts.csv"}
    assert doc["markers"]["yframe"] == [1, 2, 3]
    assert doc["wings"]["LF"] == {"inner": [4, 5, 6], "mid": [7, 8, 9], "outer": [10, 11, 12]}
    assert doc["wings"]["RH"]["outer"] == [37, 38, 39]
    assert doc["anatomy"] == {
        "file": "anatomy_xypts.csv",
        "yframe": [1, 2, 3],
        "front_left": 4,
        "front_right": 5,
        "rear": 6,
    }
    assert doc["center_of_mass"]["hangs"] == [
        {"frames": [1, 20], "hang_from": 1},
        {"frames": [21, 40], "hang_from": 2},
        {"frames": [41, 60], "hang_from": 3},
    ]
    assert doc["smoothing"] == {"body_window": 0.8, "wing_window": 0.4}
    for rel in (
        "tracks_xypts.csv",
        "anatomy_xypts.csv",
        "com_xypts.csv",
        "calibration/wand_xypts.csv",
        "calibration/axes_xypts.csv",
        "calibration/plumb_xypts.csv",
    ):
        assert (trial_dir / rel).is_file(), rel
    # The truth lives beside the trial, never in it.
    assert truth_dir == trial_dir.with_name("trial-truth")
    assert not any(p.suffix == ".parquet" or p.name == "truth.json" for p in trial_dir.rglob("*"))
    cfg = load_trial(trial_dir)  # dfpipe's own validator accepts it
    assert cfg.marker_names()[39] == "RH_outer_TE" and cfg.calibration.source == "wand"


def test_point_file_shapes(clean):
    trial_dir, _ = clean
    assert read_xypts(trial_dir / "tracks_xypts.csv", 3).data.shape == (300, 39, 3, 2)
    assert read_xypts(trial_dir / "anatomy_xypts.csv", 3).data.shape == (100, 6, 3, 2)
    assert read_xypts(trial_dir / "com_xypts.csv", 3).data.shape == (60, 3, 3, 2)
    assert read_xypts(trial_dir / "calibration/axes_xypts.csv", 3).data.shape == (10, 3, 3, 2)
    assert read_xypts(trial_dir / "calibration/plumb_xypts.csv", 3).data.shape == (1, 5, 3, 2)
    assert read_xypts(trial_dir / "calibration/wand_xypts.csv", 3).data.shape == (300, 2, 3, 2)


# -- 2D files are the projections of the truth ----------------------------------------------
def test_noise_free_tracks_triangulate_to_the_truth(clean):
    trial_dir, truth_dir = clean
    uv = read_xypts(trial_dir / "tracks_xypts.csv", 3).data
    L = read_dlt(truth_dir / "dlt_coefs.csv", 3)
    cams = _truth(truth_dir, "cameras")
    np.testing.assert_array_equal(cams[[f"L{i}" for i in range(1, 12)]].to_numpy(), L)
    xyz, df, shape = _points(truth_dir)
    tri = triangulate(L, uv)
    n_cams = df.n_cams.to_numpy().reshape(shape)
    np.testing.assert_array_equal(tri.n_cams, n_cams)
    ok = n_cams >= 2
    assert ok.mean() > 0.85  # most markers are in 2+ cameras most of the time
    err = np.abs(tri.xyz[ok] - xyz[ok]).max()
    assert err / VOLUME < 1e-9, err


def test_calibration_files_are_projections_of_known_points(clean):
    trial_dir, truth_dir = clean
    L = read_dlt(truth_dir / "dlt_coefs.csv", 3)
    info = _truth(truth_dir, "truth.json")
    axes = triangulate(L, read_xypts(trial_dir / "calibration/axes_xypts.csv", 3).data).xyz[0]
    np.testing.assert_allclose(axes, [[0, 0, 0], [40, 0, 0], [0, 40, 0]], atol=1e-9)
    np.testing.assert_allclose(info["axis_points"], [[0, 0, 0], [40, 0, 0], [0, 40, 0]])
    plumb = triangulate(L, read_xypts(trial_dir / "calibration/plumb_xypts.csv", 3).data).xyz[0]
    np.testing.assert_allclose(plumb, info["plumb"], atol=1e-9)
    assert np.all(np.diff(plumb[:, 2]) < 0)  # top first
    np.testing.assert_allclose(plumb[:, :2] - plumb[0, :2], 0, atol=1e-9)  # vertical
    wand = _truth(truth_dir, "wand")
    wand_uv = read_xypts(trial_dir / "calibration/wand_xypts.csv", 3).data
    ends = wand[["x", "y", "z"]].to_numpy().reshape(-1, 2, 3)
    np.testing.assert_allclose(np.linalg.norm(ends[:, 0] - ends[:, 1], axis=-1), 20.0, atol=1e-12)
    seen = wand[["seen_cam1", "seen_cam2", "seen_cam3"]].to_numpy().reshape(-1, 2, 3)
    np.testing.assert_array_equal(np.isfinite(wand_uv).all(-1), seen)
    np.testing.assert_allclose(wand_uv[seen], project(L, ends)[seen], atol=1e-9)


def test_top_left_origin_is_the_flip_of_bottom_left():
    kw = dict(seed=4, n_frames=50, noise_px=0.0, n_wand_frames=60)
    bl, tl = make_trial(origin="bottom-left", **kw), make_trial(origin="top-left", **kw)
    np.testing.assert_allclose(bl.dlt, flip_v(tl.dlt, H), atol=1e-12)
    both = np.isfinite(bl.tracks.data[..., 1])
    np.testing.assert_array_equal(both, np.isfinite(tl.tracks.data[..., 1]))
    np.testing.assert_allclose(
        bl.tracks.data[..., 1][both], H - tl.tracks.data[..., 1][both], atol=1e-9
    )
    np.testing.assert_array_equal(bl.tracks.data[..., 0], tl.tracks.data[..., 0])


def test_distortion_is_applied_and_undistorts_back(tmp_path):
    trial_dir, truth_dir = write_trial(
        make_trial(seed=5, n_frames=60, noise_px=0.0, distortion_k1=-0.2), tmp_path / "t"
    )
    assert _toml(trial_dir)["calibration"]["distortion"] == "radial2"
    cams = _truth(truth_dir, "cameras")
    assert (cams.k1 == -0.2).all()
    rig = Rig(
        tuple(
            Camera(
                r.camera,
                np.array([getattr(r, f"L{i}") for i in range(1, 12)]),
                (1024, 1024),
                Radial2(r.fx, r.fy, r.cx, r.cy_trial, r.k1, r.k2),
            )
            for r in cams.itertuples()
        )
    )
    uv = read_xypts(trial_dir / "tracks_xypts.csv", 3).data
    xyz, _, _ = _points(truth_dir)
    ok = np.isfinite(uv).all(-1)
    # OpenCV's radial model written out: x_d = x_u (1 + k1 r²), x = (p − c) / f.
    c = cams[["cx", "cy_trial"]].to_numpy()
    f = cams[["fx", "fy"]].to_numpy()
    xu = (project(rig.dlt, xyz) - c) / f
    expected = c + f * xu * (1 - 0.2 * np.sum(xu**2, axis=-1, keepdims=True))
    np.testing.assert_allclose(uv[ok], expected[ok], atol=1e-9)
    assert np.linalg.norm(uv - project(rig.dlt, xyz), axis=-1)[ok].max() > 0.05
    tri = rig.triangulate(uv)
    good = tri.n_cams >= 2
    # OpenCV's iterative undistortion converges to ~1e-10 px here.
    assert np.abs(tri.xyz[good] - xyz[good]).max() / VOLUME < 1e-9


def test_noise_has_the_stated_sigma(noisy):
    trial_dir, truth_dir = noisy
    uv = read_xypts(trial_dir / "tracks_xypts.csv", 3).data
    xyz, _, _ = _points(truth_dir)
    res = (uv - project(read_dlt(truth_dir / "dlt_coefs.csv", 3), xyz))[np.isfinite(uv)]
    assert res.size > 80_000
    assert np.std(res) == pytest.approx(0.4, rel=0.03)
    assert abs(np.mean(res)) < 0.01
    assert _truth(truth_dir, "truth.json")["noise_px"] == 0.4


def test_occlusion_hides_wings_more_than_the_body(noisy):
    _, truth_dir = noisy
    _, df, shape = _points(truth_dir)
    n_cams = df.n_cams.to_numpy().reshape(shape)
    miss_body = 1 - n_cams[:, :3].mean() / 3
    miss_wing = 1 - n_cams[:, 3:].mean() / 3
    assert 0.01 < miss_body < 0.1 and 0.08 < miss_wing < 0.25
    assert miss_wing > 2 * miss_body
    assert (n_cams >= 2).mean() > 0.85
    # Gaps are runs of frames, not scattered frames: far fewer gap starts than missing frames.
    missing = n_cams[:, 3:] < 3
    starts = np.sum(missing[1:] & ~missing[:-1])
    assert starts < missing.sum() / 5


def test_wand_is_sparse_like_a_real_one(noisy):
    _, truth_dir = noisy
    wand = _truth(truth_dir, "wand")
    seen = wand[["seen_cam1", "seen_cam2", "seen_cam3"]].to_numpy().reshape(-1, 2, 3)
    assert len(seen) == 300
    both = seen[:, 0] & seen[:, 1]  # (N, C) cameras that see both ends
    useful = both.sum(axis=1) >= 2
    assert 0.25 < useful.mean() < 0.45, useful.mean()
    all3 = both.sum(axis=1) == 3
    assert 0.02 < all3.mean() < 0.15
    pair_only = both & ~all3[:, None]
    neighbours = np.sum(pair_only[:, [0, 2]].all(1)) + np.sum(pair_only[:, [1, 2]].all(1))
    opposite = np.sum(pair_only[:, [0, 1]].all(1))
    assert neighbours > 3 * opposite
    # Frames where the wand tumbles and moves through the volume, not in one place.
    ends = wand[["x", "y", "z"]].to_numpy().reshape(-1, 2, 3)
    mid = ends.mean(axis=1)
    assert np.ptp(mid, axis=0).min() > 60.0
    d = _unit(ends[:, 1] - ends[:, 0])
    assert np.abs(d).max(axis=0).min() > 0.9  # every lab axis is nearly reached


def test_wand_outliers_are_displaced_by_many_pixels():
    s = make_trial(seed=6, n_frames=20, noise_px=0.0, wand_outlier_frames=4)
    assert len(s.wand_outliers) == 4
    diff = np.linalg.norm(s.wand.data - s.wand.clean, axis=-1)
    bad = diff > 1e-9
    assert bad.sum() == 4
    assert np.all((diff[bad] > 25) & (diff[bad] < 60))
    for o in s.wand_outliers:
        assert bad[o["frame"] - 1, o["end"] - 1, o["camera"] - 1]
    wand = truth_tables(s)["wand"]
    marked = wand[wand.outlier_cam > 0]
    assert sorted(zip(marked.frame, marked.end, marked.outlier_cam, strict=True)) == sorted(
        (o["frame"], o["end"], o["camera"]) for o in s.wand_outliers
    )


def test_toml_emitter_round_trips_through_tomllib():
    doc = {
        "trial": {"name": 'odd "name" \\ ü', "fps": 4000.0, "n": 3, "ok": True, "tiny": 1e-05},
        "wings": {"LF": {"inner": [4, 5, 6]}, "odd key": {"x": [[1, 2], [3, 4]]}},
        "com": {"hangs": [{"frames": [1, 20], "hang_from": 1}]},
    }
    assert tomllib.loads(dumps_toml(doc, "a comment\nover two lines")) == doc


# -- body truth ------------------------------------------------------------------------------
def test_body_geometry_matches_the_thesis(clean):
    _, truth_dir = clean
    g = _truth(truth_dir, "truth.json")["body_frame"]
    Y = np.array(g["yframe"])
    sides = sorted(np.linalg.norm(Y[[0, 1, 0]] - Y[[1, 2, 2]], axis=1))
    np.testing.assert_allclose(sides, [6.0, 8.0, 10.0], atol=1e-12)  # the 6-8-10 triangle
    assert Y[:, 2].min() > 4.0  # above the thorax (8 mm tall)
    # The landmarks define B exactly: the construction gives the identity in body coordinates.
    np.testing.assert_allclose(
        body_axes(*(np.array(g[k]) for k in ("FL", "FR", "R"))), np.eye(3), atol=1e-15
    )
    hinges = g["hinges"]
    fore, hind = np.array(hinges["LF"]), np.array(hinges["LH"])
    assert 5.0 <= fore[0] - hind[0] <= 6.0
    assert 0 < np.linalg.norm(fore - g["FL"]) < 1.5  # near the landmark, not on it
    np.testing.assert_allclose(hinges["RF"], fore * [1, -1, 1])
    assert g["thorax_lwh"] == [11.0, 5.0, 8.0]


def test_body_axes_from_landmarks_equal_the_truth(clean):
    """Carry the anatomy frames' landmarks into the flight through the y-frame."""
    _, truth_dir = clean
    info = _truth(truth_dir, "truth.json")
    an = np.array(info["anatomy"]["points"])  # yframe1-3, FL, FR, R in the lab
    np.testing.assert_allclose(body_axes(an[3], an[4], an[5]), info["anatomy"]["R_LB"], atol=1e-12)
    xyz, _, _ = _points(truth_dir)
    _, R, com = _body(truth_dir)
    A = yframe_axes(*an[:3])
    Yf = yframe_axes(xyz[:, 0], xyz[:, 1], xyz[:, 2])  # (F, 3, 3)
    lm = xyz[:, :1] + np.einsum("fij,kj->fki", Yf, (an[3:] - an[0]) @ A)
    np.testing.assert_allclose(body_axes(lm[:, 0], lm[:, 1], lm[:, 2]), R, atol=1e-12)
    # com_in_yframe carries the centre of mass the same way.
    com_y = xyz[:, 0] + Yf @ np.array(info["com_in_yframe"])
    np.testing.assert_allclose(com_y, com, atol=1e-10)


def test_truth_euler_and_quaternions_reproduce_R(clean):
    _, truth_dir = clean
    b, R, _ = _body(truth_dir)
    ang = np.radians(b[["yaw_deg", "pitch_deg", "roll_deg"]].to_numpy())
    np.testing.assert_allclose(zyx_to_matrix(*ang.T), R, atol=1e-12)
    q = b[["qw", "qx", "qy", "qz"]].to_numpy()
    assert q[0, 0] >= 0 and np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)
    np.testing.assert_allclose(Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), R, atol=1e-12)
    phi, theta, psi = matrix_to_zyx(R[:1])
    np.testing.assert_allclose(ang[0], [phi[0], theta[0], psi[0]], atol=1e-12)  # natural start
    assert (b.euler_branch == "natural").all()
    # cruise-turn: a yaw turn, pitch ~20-40°, a little roll, ~0.5 m/s.
    assert abs(np.ptp(b.yaw_deg) - 60.0) < 1.0
    assert 20 < b.pitch_deg.min() and b.pitch_deg.max() < 40
    assert np.abs(b.roll_deg).max() < 20
    speed = np.linalg.norm(b[["com_vx", "com_vy", "com_vz"]].to_numpy(), axis=1)
    assert 400 < speed.mean() < 600


def test_truth_rates_are_the_derivatives():
    """ω, α, velocity and acceleration against central differences with h = 1e-6 s."""
    p = apply_overrides(PRESETS["small-arena"], {"n_frames": 200})
    t = np.arange(p.n_frames) / p.fps
    h = 1e-6

    def bm(tt):
        return body_motion(p, tt, np.random.default_rng(9))

    b0, bp, bm_ = bm(t), bm(t + h), bm(t - h)
    S = np.einsum("fji,fjk->fik", b0.R_LB, (bp.R_LB - bm_.R_LB) / (2 * h))
    omega_fd = np.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]], axis=-1)
    # Truncation h²/6·ω''' with ω''' ≲ (2π·35)³ rad/s: ~1e-6; rounding ε/h ~1e-10.
    np.testing.assert_allclose(b0.omega, omega_fd, atol=1e-5)
    np.testing.assert_allclose(b0.alpha, (bp.omega - bm_.omega) / (2 * h), atol=1e-3)
    np.testing.assert_allclose(b0.com_vel, (bp.com - bm_.com) / (2 * h), atol=1e-4)
    np.testing.assert_allclose(b0.com_acc, (bp.com_vel - bm_.com_vel) / (2 * h), atol=1e-2)
    assert np.abs(b0.alpha).max() > 500  # the wingbeat oscillation is there


def test_immelmann_half_loop_and_half_roll():
    s = make_trial(seed=7, n_frames=300, motion="immelmann")
    pitch = np.degrees(s.body.euler[:, 1])
    assert pitch[0] < 40 and pitch.max() > 150
    phi, _, psi = (np.degrees(a) for a in matrix_to_zyx(s.body.R_LB))
    # Continuous roll 180° by the end; on the natural branch that reads upright again.
    assert abs(abs(np.degrees(s.body.euler[-1, 2])) - 180) < 10
    assert abs(psi[-1]) < 20
    yaw_jump = (phi[-1] - phi[0] + 180) % 360 - 180
    assert abs(abs(yaw_jump) - 180) < 20
    np.testing.assert_allclose(zyx_to_matrix(*s.body.euler.T), s.body.R_LB, atol=1e-12)


def test_com_hangs_straight_below_the_vertex(clean):
    trial_dir, truth_dir = clean
    info = _truth(truth_dir, "truth.json")
    L = read_dlt(truth_dir / "dlt_coefs.csv", 3)
    com_xyz = triangulate(L, read_xypts(trial_dir / "com_xypts.csv", 3).data).xyz
    civ = np.array(info["com_in_yframe"])
    headings = []
    for h in info["hangs"]:
        a, b = h["frames"]
        pts = com_xyz[a - 1 : b]
        np.testing.assert_allclose(pts, np.broadcast_to(h["points"], pts.shape), atol=1e-9)
        P = np.array(h["points"])
        com = P[0] + yframe_axes(*P) @ civ
        vertex = P[h["hang_from"] - 1]
        np.testing.assert_allclose(com[:2], vertex[:2], atol=1e-9)
        assert com[2] < vertex[2] - 5
        np.testing.assert_allclose(com, h["com"], atol=1e-9)
        headings.append(np.arctan2(*np.array(h["R_LB"])[1::-1, 0]))
    assert np.ptp(np.unwrap(headings)) > 1.0  # each hang its own heading


# -- wing truth ------------------------------------------------------------------------------
@pytest.mark.parametrize("deviation", [3.0, 0.0])
def test_wing_angles_rebuilt_from_markers_match_the_truth(tmp_path, deviation):
    synth = make_trial(
        seed=8, n_frames=160, noise_px=0.0, deviation_deg=deviation, pitch_asymmetry_deg=6.0
    )
    _, truth_dir = write_trial(synth, tmp_path / "t")
    # The truth's angles are those of the markers against the truth's planes, which are
    # conventions.md's least-squares planes of the true wing frames.
    ref = reference_wing_angles(truth_dir, two_marker=False)
    wings = _truth(truth_dir, "wings")
    assert len(wings) == 160 * 4 * 3
    for (w, st), angles in ref.items():
        sel = wings[(wings.wing == w) & (wings.station == st)].sort_values("frame")
        truth = sel[["stroke_deg", "deviation_deg", "pitch_deg"]].to_numpy()
        np.testing.assert_allclose(angles, truth, atol=1e-9, err_msg=f"{w} {st}")
    planes = _truth(truth_dir, "stroke_planes").set_index("pair")
    for pair in ("fore", "hind"):
        members = ("LF", "RF") if pair == "fore" else ("LH", "RH")
        R = np.concatenate(
            [synth.wings[w].R_BW1 * (np.array([1.0, -1.0, 1.0])[:, None] if w[0] == "R" else 1.0)
             for w in members]
        )  # fmt: skip
        fit = fit_stroke_plane(R)
        got = planes.loc[pair, ["gamma_deg", "beta_deg", "eta_deg"]].to_numpy(float)
        np.testing.assert_allclose(got, np.degrees([fit.gamma, fit.beta, fit.eta]), atol=1e-9)
        gen = _truth(truth_dir, "truth.json")["wing_pairs"][pair]
        gen_plane = [gen["gamma_deg"], gen["beta_deg"], gen["eta_deg"]]
        if deviation:  # the least-squares plane is not the one the generator flaps about
            assert 0.1 < np.abs(got - gen_plane).max() < 2.0
        else:  # without deviation it is, and the angles are the generator's
            np.testing.assert_allclose(got, gen_plane, atol=1e-9)
    if not deviation:
        assert wings.deviation_deg.abs().max() < 1e-9
    # The generator flaps as specified: stroke ±~38°, pitch 30° down / ~140° up, deviation
    # of the given amplitude, left − right pitch 6°, hind leading the fore.
    gen = {w: np.degrees(m.angles) for w, m in synth.wings.items()}
    assert np.abs(gen["LF"][:, 1]).max() == pytest.approx(deviation, abs=0.01)
    assert 70 < np.ptp(gen["LF"][:, 0]) < 80
    assert gen["LF"][:, 2].min() == pytest.approx(30 + 3, abs=1) and gen["LF"][:, 2].max() > 135
    np.testing.assert_allclose(gen["LF"][:, 2] - gen["RF"][:, 2], 6.0)
    pairs = _truth(truth_dir, "truth.json")["wing_pairs"]
    assert abs(pairs["hind"]["gamma_deg"] - pairs["fore"]["gamma_deg"]) == pytest.approx(20)
    assert (planes.beta_deg.between(40, 60)).all()


def test_wing_truth_rates_are_the_derivatives_of_its_angles():
    # The truth's rates against the least-squares plane are exact (turned from the
    # generator's analytic rates): a 4th-order central difference of the angles agrees to
    # its own truncation error, which falls 256-fold per 4× the frame rate (measured
    # 2.2e-4, 8.9e-7, 3.5e-9 at 4, 16 and 64 kHz over the same 50 ms).
    synth = make_trial(seed=3, n_frames=800, fps=16000, noise_px=0.0, deviation_deg=3.0)
    _, angles = spec_stroke_planes(synth.wings, synth.preset)
    dt = 1.0 / synth.preset.fps
    for w, (a, r) in angles.items():
        fd = (a[:-4] - 8 * a[1:-3] + 8 * a[3:-1] - a[4:]) / (12 * dt)
        rel = np.abs(fd - r[2:-2]).max(axis=0) / np.abs(r).max(axis=0)
        assert rel.max() < 2e-6, (w, rel)
        assert np.abs(r - synth.wings[w].rates).max() > 1e-3  # not the generator's rates


def test_large_arena_writes_3d_tracks_and_no_calibration(large):
    trial_dir, truth_dir = large
    doc = _toml(trial_dir)
    assert doc["trial"]["fps"] == 200.0
    assert "calibration" not in doc and "cameras" not in doc
    assert doc["tracks"] == {"file3d": "tracks_xyz.csv"}
    assert doc["anatomy"]["file3d"] == "anatomy_xyz.csv"
    assert doc["center_of_mass"]["file3d"] == "com_xyz.csv"
    assert doc["wings"]["LF"] == {"span": [4, 5]} and doc["wings"]["RH"] == {"span": [10, 11]}
    assert not (trial_dir / "calibration").exists()
    assert not (truth_dir / "cameras.parquet").exists()
    tracks = read_xyz(trial_dir / "tracks_xyz.csv")
    assert tracks.data.shape == (400, 11, 3)
    xyz, df, _ = _points(truth_dir)
    assert df.name.iloc[3] == "LF_span1" and df.name.iloc[10] == "RH_span2"
    res = (tracks.data - xyz)[np.isfinite(tracks.data)]
    assert np.std(res) == pytest.approx(0.1, rel=0.05)  # the preset's noise_mm
    assert read_xyz(trial_dir / "anatomy_xyz.csv").data.shape == (100, 6, 3)
    assert read_xyz(trial_dir / "com_xyz.csv").data.shape == (60, 3, 3)
    load_trial(trial_dir)


def test_large_arena_wing_angles_from_two_markers(large):
    _, truth_dir = large
    ref = reference_wing_angles(truth_dir, two_marker=True)
    wings = _truth(truth_dir, "wings")
    assert set(wings.station) == {"span"}
    for (w, st), angles in ref.items():
        sel = wings[(wings.wing == w) & (wings.station == st)].sort_values("frame")
        truth = sel[["stroke_deg", "deviation_deg", "pitch_deg"]].to_numpy()
        np.testing.assert_allclose(angles, truth, atol=1e-9, err_msg=w)


# -- determinism and overrides --------------------------------------------------------------
def _tree_bytes(*dirs):
    return {
        (d.name, p.relative_to(d).as_posix()): p.read_bytes()
        for d in dirs
        for p in sorted(d.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_files_different_seed_different(tmp_path):
    kw = dict(n_frames=40, n_wand_frames=60)
    a = _tree_bytes(*write_trial(make_trial(seed=11, **kw), tmp_path / "a" / "trial"))
    b = _tree_bytes(*write_trial(make_trial(seed=11, **kw), tmp_path / "b" / "trial"))
    c = _tree_bytes(*write_trial(make_trial(seed=12, **kw), tmp_path / "c" / "trial"))
    assert a.keys() == b.keys() and len(a) == 16
    assert all(a[k] == b[k] for k in a)
    for k in [
        ("trial", "tracks_xypts.csv"),
        ("trial", "calibration/wand_xypts.csv"),
        ("trial-truth", "points3d.parquet"),
        ("trial-truth", "body.parquet"),
    ]:
        assert a[k] != c[k], k


def test_make_trial_rejects_bad_overrides():
    with pytest.raises(TypeError, match=r"unknown synth override 'noise'.*did you mean"):
        make_trial(noise=0.3)
    with pytest.raises(ValueError, match=r"'noise_px' does not apply to the large-arena"):
        make_trial("large-arena", noise_px=0.3)
    with pytest.raises(ValueError, match=r"synth motion: must be one of"):
        make_trial(motion="loop")
    with pytest.raises(ValueError, match=r"unknown synth preset 'tiny'"):
        make_trial("tiny")


def test_occlusion_off_and_dlt_calibration(tmp_path):
    s = make_trial(seed=13, n_frames=30, occlusion=False, calibration="dlt")
    assert s.tracks.seen.all()  # every marker in every camera: nothing leaves the images
    trial_dir, truth_dir = write_trial(s, tmp_path / "t")
    assert _toml(trial_dir)["calibration"] == {"dlt": "calibration/dlt_coefs.csv"}
    np.testing.assert_array_equal(
        read_dlt(trial_dir / "calibration/dlt_coefs.csv"), read_dlt(truth_dir / "dlt_coefs.csv")
    )
    assert not (trial_dir / "calibration/wand_xypts.csv").exists()
    load_trial(trial_dir)


def test_write_trial_refuses_to_replace_a_foreign_folder(tmp_path):
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"not a synthetic trial folder"):
        write_trial(make_trial(n_frames=10, n_wand_frames=40), tmp_path / "t")
    assert (tmp_path / "t" / "notes.txt").read_text() == "mine"


def test_roll_rate_follows_the_pitch_asymmetry(tmp_path):
    """roll_rate_per_asymmetry: with a steady yaw, the body's ω_x gains exactly slope ×
    asymmetry (the Euler roll rate's new constant term); the wings carry the asymmetry."""
    base = dict(n_frames=200, yaw_turn_deg=0.0, occlusion=False, noise_px=0.0)
    flat = make_trial(seed=4, **base)
    s = make_trial(seed=4, pitch_asymmetry_deg=8.0, roll_rate_per_asymmetry=0.25, **base)
    np.testing.assert_allclose(s.body.omega[:, 0] - flat.body.omega[:, 0], 2.0, atol=1e-9)
    lf, rf = s.wings["LF"].angles[:, 2], s.wings["RF"].angles[:, 2]
    np.testing.assert_allclose(np.degrees(lf - rf), 8.0, atol=1e-9)
    _, truth = write_trial(s, tmp_path / "t")
    doc = json.loads((truth / "truth.json").read_text())
    assert doc["roll_rate_from_asymmetry_rad_s"] == pytest.approx(2.0)


def test_pitch_asymmetry_drawn_per_trial():
    """pitch_asymmetry_spread_deg draws the asymmetry per seed, within ± the spread; other
    random streams (and so the rest of the trial) do not change."""
    drawn = [
        make_trial(seed=k, n_frames=50, pitch_asymmetry_spread_deg=10.0).preset.pitch_asymmetry_deg
        for k in range(6)
    ]
    assert len(set(drawn)) == 6 and all(abs(a) <= 10.0 for a in drawn)
    a = make_trial(seed=2, n_frames=50, pitch_asymmetry_spread_deg=10.0)
    b = make_trial(seed=2, n_frames=50)
    np.testing.assert_array_equal(a.body.R_LB, b.body.R_LB)
