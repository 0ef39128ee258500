"""Wing frames and wing angles per conventions.md, built by hand (not by the generator)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dfpipe.pipeline.euler import wing_angles_to_matrix
from dfpipe.pipeline.strokeplane import stroke_frame
from dfpipe.pipeline.wings import (
    MIRROR,
    _top_eigenvectors,
    first_wing_frame,
    lab_to_body,
    line_directions,
    mirror,
    pitching_frame,
    pose_from_quaternion,
    two_marker_frame,
    unwrap,
    wing_angles,
    wing_frames,
)

D = np.radians
RNG = np.random.default_rng(11)
HINGE = np.array([2.8, 2.2, 3.3])
# Markers in the first wing frame W1 (x span, y toward the trailing edge), hinge at origin.
STATION_R = (8.0, 16.0, 24.0)
CHORD = (6.8, 8.0, 7.2)
LOCAL = np.array(
    [[r, f * c, 0.0] for r, c in zip(STATION_R, CHORD, strict=True) for f in (0.0, 0.5, 1.0)]
)
STATIONS = {"inner": (0, 1, 2), "mid": (3, 4, 5), "outer": (6, 7, 8)}


def _random_frames(n: int) -> np.ndarray:
    return Rotation.random(n, random_state=3).as_matrix()


def _place(W1: np.ndarray, local: np.ndarray = LOCAL) -> np.ndarray:
    return HINGE + np.einsum("fij,kj->fki", W1, local)


def _check_rotations(R: np.ndarray) -> None:
    np.testing.assert_allclose(
        R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_line_directions_by_svd_with_order_and_gaps():
    d = np.array([0.6, -0.48, 0.64])
    d /= np.linalg.norm(d)
    pts = np.array([1.0, 2.0, 3.0]) + np.array([0.0, 2.5, 7.0])[:, None] * d  # (3, 3)
    pts = np.broadcast_to(pts, (4, 3, 3)).copy()
    pts[1, 0] = np.nan  # two points left: still a line
    pts[2, :2] = np.nan  # one point: no line
    pts[3] = pts[3, ::-1]  # reversed order: the direction flips with it
    v = line_directions(pts, order=np.arange(3))
    np.testing.assert_allclose(v[0], d, atol=1e-12)
    np.testing.assert_allclose(v[1], d, atol=1e-12)
    assert np.isnan(v[2]).all()
    np.testing.assert_allclose(v[3], -d, atol=1e-12)


def test_first_wing_frame_axes():
    span = np.array([[2.0, 0.0, 0.0]])
    chord = np.array([[0.3, 1.0, 0.0]])  # not perpendicular: only its normal part counts
    R = first_wing_frame(span, chord)
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-15)
    assert np.isnan(first_wing_frame(span, span)).all()  # parallel: no wing plane


def test_wing_frames_recover_the_first_wing_frame():
    W1 = _random_frames(50)
    frames = wing_frames(_place(W1), HINGE, stations=STATIONS)
    assert list(frames) == ["inner", "mid", "outer"]
    for R in frames.values():
        _check_rotations(R)
        np.testing.assert_allclose(R, W1, atol=1e-12)


def test_span_is_oriented_hinge_to_tip_whatever_the_column_order():
    W1 = _random_frames(5)
    m = _place(W1)
    # The markers' order in the array must not matter for the span, only for the chord.
    frames = wing_frames(
        m[:, [6, 7, 8, 0, 1, 2, 3, 4, 5]], HINGE, stations={"mid": (6, 7, 8), "inner": (3, 4, 5)}
    )
    np.testing.assert_allclose(frames["mid"], W1, atol=1e-12)


def test_one_station_wing_spans_from_the_hinge():
    W1 = _random_frames(5)
    frames = wing_frames(_place(W1)[:, 3:6], HINGE, stations={"mid": (0, 1, 2)})
    np.testing.assert_allclose(frames["mid"], W1, atol=1e-12)


def test_missing_markers_give_nan_in_those_frames_only():
    W1 = _random_frames(6)
    m = _place(W1)
    m[1, 3] = np.nan  # mid LE: the span still has inner and outer LE, the chord C and TE
    m[2, [4, 5]] = np.nan  # mid C and TE: no mid chord
    m[3, [0, 3]] = np.nan  # two LE: no span
    frames = wing_frames(m, HINGE, stations=STATIONS)
    np.testing.assert_allclose(frames["mid"][[0, 1, 4, 5]], W1[[0, 1, 4, 5]], atol=1e-12)
    assert np.isnan(frames["mid"][[2, 3]]).all()
    assert np.isfinite(frames["inner"][2]).all() and np.isnan(frames["inner"][3]).all()


def test_two_marker_layout():
    W1 = _random_frames(20)
    local = np.array([[6.0, 3.0, 0.0], [10.0, 0.0, 0.0]])  # inner, outer (thesis §4.1.2)
    m = _place(W1, local)
    R = two_marker_frame(m[:, 0], m[:, 1], HINGE)
    _check_rotations(R)
    np.testing.assert_allclose(R, W1, atol=1e-12)
    np.testing.assert_allclose(wing_frames(m, HINGE, span=(0, 1))["span"], W1, atol=1e-12)
    with pytest.raises(ValueError, match="exactly one of stations"):
        wing_frames(m, HINGE)


def test_pitching_frame_turns_x_toward_the_trailing_edge_about_z():
    W = pitching_frame(np.eye(3), D(30))
    np.testing.assert_allclose(W[:, 0], [np.cos(D(30)), np.sin(D(30)), 0], atol=1e-15)
    np.testing.assert_allclose(W[:, 2], [0, 0, 1], atol=1e-15)


@pytest.mark.parametrize(
    ("gamma", "beta", "eta"), [(-8.0, 52.0, 4.0), (12.0, 46.0, -3.0), (30.0, -10.0, 20.0)]
)
def test_wing_angles_round_trip(gamma, beta, eta):
    n = 300
    true = np.stack(
        [
            RNG.uniform(-D(170), D(170), n),
            RNG.uniform(-D(60), D(60), n),
            RNG.uniform(-D(170), D(170), n),
        ],
        axis=1,
    )
    g, b, e = D(gamma), D(beta), D(eta)
    W1 = (
        stroke_frame(g, b)
        @ wing_angles_to_matrix(*true.T)
        @ Rotation.from_euler("z", -e).as_matrix()
    )
    np.testing.assert_allclose(wing_angles(W1, g, b, e), true, atol=1e-12)


def test_wing_angle_signs():
    """Signs from conventions.md, read off the geometry, not from the decomposition."""
    g, b, e = D(-8.0), D(52.0), D(4.0)
    S = stroke_frame(g, b)
    x_S, y_S, z_S = S.T

    def frame(stroke, dev, pitch):
        return (
            S @ wing_angles_to_matrix(stroke, dev, pitch) @ Rotation.from_euler("z", -e).as_matrix()
        )[None]

    # Stroke: tip (pitching axis) toward +y_S is positive.
    a = pitching_frame(frame(D(20), 0.0, 0.0), e)[0][:, 0]
    assert a @ y_S > 0 and wing_angles(frame(D(20), 0, 0), g, b, e)[0, 0] == pytest.approx(D(20))
    # Deviation: toward +z_S.
    a = pitching_frame(frame(0.0, D(10), 0.0), e)[0][:, 0]
    assert a @ z_S > 0
    # Pitch: positive turns the trailing edge (+y_W) toward −z_S; 30° is a downstroke
    # with a positive angle of attack.
    W = pitching_frame(frame(0.0, 0.0, D(30)), e)[0]
    assert W[:, 1] @ z_S < 0
    assert W[:, 1] @ z_S == pytest.approx(-np.sin(D(30)))
    assert x_S @ a == pytest.approx(np.cos(D(10)))


def test_right_wing_mirroring_gives_identical_angles():
    g, b, e = D(12.0), D(46.0), D(-3.0)
    W1 = (
        stroke_frame(g, b)
        @ wing_angles_to_matrix(D(25), D(3), D(120))
        @ Rotation.from_euler("z", -e).as_matrix()
    )
    left = _place(W1[None])
    right = mirror(left)  # the symmetric right wing in the real body frame
    assert (right[..., 1] < 0).all()
    frames = wing_frames(mirror(right), mirror(mirror(HINGE)), stations=STATIONS)
    np.testing.assert_allclose(
        wing_angles(frames["mid"], g, b, e)[0], [D(25), D(3), D(120)], atol=1e-12
    )
    np.testing.assert_allclose(MIRROR @ HINGE, mirror(HINGE))


def test_unwrap_across_gaps():
    true = np.linspace(0, 6 * np.pi, 200)
    wrapped = np.angle(np.exp(1j * true))
    wrapped[:5] = np.nan  # leading gap
    wrapped[50:57] = np.nan  # a gap shorter than half a turn
    got = unwrap(np.stack([wrapped, np.full(200, np.nan)], axis=1))
    ok = np.isfinite(wrapped)
    np.testing.assert_allclose(got[ok, 0], true[ok] - 2 * np.pi * 0, atol=1e-12)
    assert np.isnan(got[~ok, 0]).all() and np.isnan(got[:, 1]).all()


def test_pose_from_quaternion_is_scalar_first_and_lab_to_body_inverts_it():
    half = D(90) / 2
    q = np.array([[np.cos(half), 0.0, 0.0, np.sin(half)], [np.nan] * 4])  # 90° about z
    R = pose_from_quaternion(q)
    np.testing.assert_allclose(R[0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    assert np.isnan(R[1]).all()
    R_LB = _random_frames(7)
    com = RNG.normal(0, 100, (7, 3))
    body = RNG.normal(0, 10, (7, 4, 3))
    lab = com[:, None] + np.einsum("fij,fmj->fmi", R_LB, body)
    np.testing.assert_allclose(lab_to_body(lab, com, R_LB), body, atol=1e-12)
    with pytest.raises(ValueError, match=r"shape \(F, 4\)"):
        pose_from_quaternion(np.zeros((3, 3)))


def test_line_directions_equal_the_svd_line_on_noisy_points():
    # The scatter's top eigenvector is the SVD line (the method before): 2-5 points, gaps.
    rng = np.random.default_rng(8)
    F = 500
    d = rng.normal(size=(F, 1, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    pts = rng.uniform(-20, 20, (F, 5, 1)) * d + rng.normal(0, 0.3, (F, 5, 3))
    pts[rng.random((F, 5)) < 0.3] = np.nan
    v = line_directions(pts)
    for f in range(F):
        p = pts[f][np.isfinite(pts[f]).all(axis=1)]
        if len(p) < 2:
            assert np.isnan(v[f]).all()
            continue
        ref = np.linalg.svd(p - p.mean(axis=0))[2][0]
        assert abs(abs(ref @ v[f]) - 1) < 1e-12


def test_top_eigenvectors_equal_eigh_on_lines_and_on_shapeless_scatters():
    # Power iterations where they converge, eigh where they do not (points not on a line,
    # λ1 ≈ λ2): either way the result is eigh's top eigenvector to rounding.
    rng = np.random.default_rng(21)
    line = rng.normal(size=(300, 1, 3)) * rng.uniform(-10, 10, (300, 4, 1))
    line += rng.normal(0, 0.05, line.shape)
    blob = rng.normal(size=(300, 4, 3))  # no preferred direction
    flat = blob * np.array([1.0, 1.0, 0.0])  # λ1 ≈ λ2 > λ3 = 0
    for X in (line, blob, flat):
        X = X - X.mean(axis=1, keepdims=True)
        S = np.einsum("fni,fnj->fij", X, X)
        lam, vec = np.linalg.eigh(S)
        v = _top_eigenvectors(S)
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
        # Sv = λ1 v to eigh's own accuracy (also where λ1 ≈ λ2, where v itself is ill-posed)
        Sv = np.einsum("fij,fj->fi", S, v)
        np.testing.assert_allclose(Sv, lam[:, -1:] * v, atol=1e-10 * lam[:, -1:].max())
        gap = (lam[:, -1] - lam[:, -2]) / lam[:, -1]
        sharp = gap > 1e-3
        assert np.abs(np.abs(np.einsum("fi,fi->f", v, vec[:, :, -1]))[sharp] - 1).max() < 1e-9
    zero = _top_eigenvectors(np.zeros((2, 3, 3)))
    assert np.isfinite(zero).all()


def test_lab_points_align_the_points_frames_to_the_body_frames():
    # points3d may lack frames the body has (and hold points the wings do not use)
    from dfpipe.pipeline.stages.wings import _lab_points

    rng = np.random.default_rng(2)
    xyz = rng.normal(size=(4, 3, 3))
    pts_frames = np.array([10, 11, 13, 14])
    body_frames = np.array([9, 10, 11, 12, 13])
    lab = _lab_points(pts_frames, xyz, body_frames, [1, 3, 5])
    assert lab.shape == (5, 5, 3)
    np.testing.assert_array_equal(lab[[1, 2, 4], :3], xyz[:3])
    assert np.isnan(lab[[0, 3]]).all() and np.isnan(lab[:, 3:]).all()
    assert _lab_points(pts_frames, xyz, pts_frames, [1, 3]) is xyz  # aligned: no copy
