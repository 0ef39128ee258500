"""Body kinematics on closed forms: rigid fits, template, body axes, hang lines, rates."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dfpipe.pipeline.angular import continuous_euler
from dfpipe.pipeline.body import (
    alpha_quaternion,
    anatomy_template,
    body_axes,
    body_kinematics,
    body_pose,
    com_from_hangs,
    continuous_euler_guided,
    fit_rigid,
    intersect_lines,
    to_yframe,
    yframe_axes,
)
from dfpipe.pipeline.euler import alpha_from_euler, omega_from_euler, zyx_to_matrix

# Body geometry as the synthetic dragonfly has it (body coordinates, mm).
YFRAME_B = np.array([[1.0, 0.3, 6.0], [-6.46, 1.25, 8.72], [-6.54, -4.47, 10.52]])
LANDMARKS_B = np.array([[2.5, 1.8, 3.6], [2.5, -1.8, 3.6], [-3.0, 0.0, 3.6]])  # FL, FR, R


def rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle (rad) of Ra · Rbᵀ: rotations compared as rotations, not componentwise."""
    return Rotation.from_matrix(Ra @ np.swapaxes(Rb, -1, -2)).magnitude()


def to_lab(R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...kj->...ki", R, pts) + t[..., None, :]


def test_yframe_axes_follow_conventions():
    rng = np.random.default_rng(0)
    Y = rng.normal(size=(5, 3, 3)) * 5
    R, o = yframe_axes(Y)
    np.testing.assert_allclose(
        R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    np.testing.assert_array_equal(o, Y[:, 0])
    x = (Y[:, 1] - Y[:, 0]) / np.linalg.norm(Y[:, 1] - Y[:, 0], axis=1)[:, None]
    np.testing.assert_allclose(R[..., 0], x, atol=1e-12)  # x toward point 2
    local = to_yframe(Y, Y)
    np.testing.assert_allclose(local[:, 0], 0.0, atol=1e-12)  # origin at point 1
    np.testing.assert_allclose(local[:, :, 2], 0.0, atol=1e-12)  # the points span x–y
    assert (local[:, 2, 1] > 0).all()  # point 3 on the +y side: z = (p2−p1)×(p3−p1)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3, 3\), got \(4, 3\)"):
        yframe_axes(np.zeros((4, 3)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_rigid_recovers_transforms_and_matches_align_vectors(seed):
    rng = np.random.default_rng(seed)
    F = 40
    R = Rotation.random(F, random_state=seed).as_matrix()
    t = rng.normal(0, 50, (F, 3))
    obs = to_lab(R, t, YFRAME_B)
    R_fit, t_fit, rms = fit_rigid(YFRAME_B, obs)
    assert rot_angle(R_fit, R).max() < 1e-12
    np.testing.assert_allclose(t_fit, t, atol=1e-11)
    assert rms.max() < 1e-12
    # With noise: the same rotation as scipy's Kabsch (align_vectors) frame by frame.
    noisy = obs + rng.normal(0, 0.05, obs.shape)
    R_fit, _, rms = fit_rigid(YFRAME_B, noisy)
    for f in range(5):
        ref, _ = Rotation.align_vectors(
            noisy[f] - noisy[f].mean(axis=0), YFRAME_B - YFRAME_B.mean(axis=0)
        )
        assert rot_angle(R_fit[f], ref.as_matrix()) < 1e-12
    assert 0 < np.median(rms) < 0.1


def test_fit_rigid_never_reflects_and_nan_frames():
    # Three points span a plane, so the SVD's third axis has no sign of its own: the guard
    # sets it (det +1), and a mirrored triangle is fitted by the rotation that flips it.
    tri = np.stack([YFRAME_B, YFRAME_B * np.array([1.0, -1.0, 1.0])])
    R, _, rms = fit_rigid(YFRAME_B, tri)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    assert rms.max() < 1e-12
    # Four points off a plane: a mirror image is not a rotation, and none is returned.
    tet = np.vstack([YFRAME_B, [[0.0, 0.0, 0.0]]])
    R, _, rms = fit_rigid(tet, (tet * np.array([1.0, -1.0, 1.0]))[None])
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    assert rms[0] > 0.1
    # A missing point, or all points on one spot: no pose, not a guess.
    obs = np.stack([YFRAME_B, YFRAME_B, np.repeat(YFRAME_B[:1], 3, axis=0)])
    obs[1, 1] = np.nan
    R, t, rms = fit_rigid(YFRAME_B, obs)
    assert np.isfinite(R[0]).all()
    assert np.isnan(R[1]).all() and np.isnan(t[1]).all() and np.isnan(rms[1])
    assert np.isnan(R[2]).all()
    with pytest.raises(ValueError, match=r"\(F, K ≥ 3, 3\), got \(3, 2, 3\)"):
        fit_rigid(YFRAME_B[:2], np.zeros((3, 2, 3)))


def test_body_axes_of_the_landmarks():
    # The synthetic geometry is built so that its landmarks give exactly the body frame.
    np.testing.assert_allclose(body_axes(*LANDMARKS_B), np.eye(3), atol=1e-15)
    R = Rotation.from_euler("ZYX", [0.4, -0.3, 1.2]).as_matrix()
    lm = LANDMARKS_B @ R.T + np.array([3.0, -2.0, 7.0])
    np.testing.assert_allclose(body_axes(*lm), R, atol=1e-14)
    # R off the symmetric plane: x is still ⊥ y, through the foot of R on the FR–FL line.
    A = body_axes(LANDMARKS_B[0], LANDMARKS_B[1], np.array([-3.0, 0.7, 2.0]))
    np.testing.assert_allclose(A.T @ A, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(A[:, 1], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(A[:, 0], np.array([5.5, 0.0, 1.6]) / np.hypot(5.5, 1.6))


def test_anatomy_template_recovers_landmarks():
    rng = np.random.default_rng(3)
    N = 12
    R = Rotation.random(N, random_state=4).as_matrix()
    t = rng.normal(0, 30, (N, 3))
    yf, lm = to_lab(R, t, YFRAME_B), to_lab(R, t, LANDMARKS_B)
    lm[4, 1] = np.nan  # a frame missing a landmark is left out
    tpl = anatomy_template(yf, lm)
    assert tpl.n_frames == N - 1 and tpl.rms < 1e-12
    np.testing.assert_allclose(tpl.yframe, to_yframe(YFRAME_B, YFRAME_B), atol=1e-12)
    np.testing.assert_allclose(tpl.landmarks, to_yframe(LANDMARKS_B, YFRAME_B), atol=1e-12)
    # Noise: the template is the mean, so its error shrinks as 1/√N (σ = 0.05 mm here,
    # ~0.03 mm per point after the fit's own noise; 5σ/√N bound).
    noisy = anatomy_template(yf + rng.normal(0, 0.05, yf.shape), lm + rng.normal(0, 0.05, lm.shape))
    err = np.linalg.norm(noisy.landmarks - tpl.landmarks, axis=1)
    assert err.max() < 5 * 0.05 / np.sqrt(N - 1) * np.sqrt(3)
    with pytest.raises(ValueError, match="no anatomy frame shows"):
        anatomy_template(yf[:1], np.full((1, 3, 3), np.nan))


def test_template_rotation_se_is_the_spread_of_its_own_error():
    """The template's rotation standard error (from the frames' scatter) against the RMS of
    its actual error over 300 noise draws: a still scene, anisotropic noise (0.03, 0.05,
    0.08 mm along lab x, y, z, as a 3-camera rig's depth error), 60 frames.

    The floor this measures: about x_B and z_B ≈ σ√2 / |FL − FR| / √N (the landmarks
    3.6 mm apart), about y_B the rear landmark's 5.5 mm lever; the y-frame adds its own.
    """
    rng = np.random.default_rng(11)
    N, draws = 60, 300
    R = Rotation.from_euler("ZYX", [0.7, -0.2, 0.1]).as_matrix()
    t = np.array([10.0, -4.0, 30.0])
    pts = to_lab(R[None], t[None], np.vstack([YFRAME_B, LANDMARKS_B]))[0]
    sd = np.array([0.03, 0.05, 0.08])
    truth = body_axes(*LANDMARKS_B)  # = I: the body frame itself
    err, se = [], []
    for _ in range(draws):
        noisy = pts + rng.normal(0.0, 1.0, (N, 6, 3)) * sd
        tpl = anatomy_template(noisy[:, :3], noisy[:, 3:])
        # The body orientation this template gives a flight frame showing the exact y-frame.
        R_fit, _, _ = fit_rigid(tpl.yframe, YFRAME_B[None])
        R_LB = R_fit[0] @ body_axes(*tpl.landmarks)
        err.append(Rotation.from_matrix(truth.T @ R_LB).as_rotvec())
        se.append(tpl.rotation_se)
    rms = np.sqrt(np.mean(np.square(err), axis=0))
    mean_se = np.mean(se, axis=0)
    # 300 draws: the RMS itself is known to ±4 % (1σ); the estimate's mean within 12 %.
    np.testing.assert_allclose(mean_se, rms, rtol=0.12)
    # The floor's leading term about z_B: the FL − FR direction's error across itself.
    base = np.linalg.norm(LANDMARKS_B[0] - LANDMARKS_B[1])
    assert rms[2] > np.sqrt(2) * 0.03 / base / np.sqrt(N)  # at least the x noise alone
    one = anatomy_template(pts[None, :3], pts[None, 3:])
    assert np.isnan(one.rotation_se).all()  # one frame: no scatter to measure


def test_intersect_lines_and_near_parallel_error():
    x0 = np.array([1.0, -2.0, 3.0])
    d = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, -1.0]])
    p = x0 + d * np.array([[2.0], [-3.0], [0.5]])
    x, dist, spread = intersect_lines(p, d)
    np.testing.assert_allclose(x, x0, atol=1e-14)
    assert dist.max() < 1e-14 and spread > 40
    # Two lines: the spread is the angle between them; the point is halfway between.
    x, dist, spread = intersect_lines(
        np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    )
    np.testing.assert_allclose(x, [0.0, 0.5, 0.0], atol=1e-15)
    np.testing.assert_allclose(spread, 90.0)
    np.testing.assert_allclose(dist, [0.5, 0.5])
    tilt = np.radians(2.0)
    with pytest.raises(ValueError, match=r"near-parallel \(spread 2\.00°"):
        intersect_lines(
            np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]),
            np.array([[0.0, 0.0, 1.0], [np.sin(tilt), 0.0, np.cos(tilt)]]),
        )


def hang_points(vertex: int, heading: float) -> np.ndarray:
    """Y-frame points (n=4 frames, 3, 3) of a body hanging still from one vertex, com at 0."""
    v = YFRAME_B[vertex - 1] / np.linalg.norm(YFRAME_B[vertex - 1])
    align, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [v])
    R = (Rotation.from_euler("z", heading) * align).as_matrix()
    com = np.array([10.0, -4.0, 2.0])
    return np.broadcast_to(com + YFRAME_B @ R.T, (4, 3, 3)).copy()


def test_com_from_hangs_exact():
    tpl = to_yframe(YFRAME_B, YFRAME_B)
    hangs = [(hang_points(k, 1.3 * k), k) for k in (1, 2, 3)]
    fit = com_from_hangs(tpl, hangs)
    np.testing.assert_allclose(fit.com, to_yframe(np.zeros((1, 3)), YFRAME_B)[0], atol=1e-12)
    assert fit.distances.max() < 1e-12 and list(fit.n_frames) == [4, 4, 4]
    # The same vertex twice gives the same line twice: near-parallel, a clear error.
    with pytest.raises(ValueError, match="near-parallel"):
        com_from_hangs(tpl, [(hang_points(1, 0.0), 1), (hang_points(1, 2.0), 1)])
    with pytest.raises(ValueError, match="hang 2: no frame shows"):
        com_from_hangs(tpl, [(hang_points(1, 0.0), 1), (np.full((2, 3, 3), np.nan), 2)])


def cubic_euler_motion(F: int = 600, fps: float = 4000.0):
    """Euler angles and a centre of mass that are cubics in time: LOWESS is exact on them."""
    t = np.arange(F) / fps
    T = t[-1]
    s = t / T
    c = np.array([[0.3, 1.2, -0.8, 0.5], [0.2, 0.9, 0.4, -0.6], [-0.1, 0.7, -1.1, 0.9]])
    ang = np.stack([np.polyval(ci[::-1], s) for ci in c], axis=1)
    rate = np.stack([np.polyval(np.polyder(ci[::-1]), s) / T for ci in c], axis=1)
    acc = np.stack([np.polyval(np.polyder(ci[::-1], 2), s) / T**2 for ci in c], axis=1)
    com = np.stack([10 * s**3 - 4 * s, 5 * s**2, -3 * s**3 + s], axis=1) * 10
    com_v = np.stack([30 * s**2 - 4, 10 * s, -9 * s**2 + 1], axis=1) * 10 / T
    com_a = np.stack([60 * s, np.full_like(s, 10), -18 * s], axis=1) * 10 / T**2
    return t, ang, rate, acc, com, com_v, com_a


def test_body_kinematics_exact_on_cubics():
    t, ang, rate, acc, com, com_v, com_a = cubic_euler_motion()
    R = zyx_to_matrix(*ang.T)
    k = body_kinematics(R, com, t[1] - t[0], 91)
    # Cubics through the local-cubic smoother: exact to rounding (relative 1e-9).
    np.testing.assert_allclose(k.euler, ang, atol=1e-9)
    np.testing.assert_allclose(k.euler_rate, rate, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(k.com, com, atol=1e-8)
    np.testing.assert_allclose(k.com_vel, com_v, rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose(k.com_acc, com_a, rtol=1e-6, atol=1e-3)
    np.testing.assert_allclose(k.omega_euler, omega_from_euler(ang, rate), atol=1e-6)
    # The quaternion is not a cubic: it agrees to the smoother's bias (≪ the tolerance), so
    # every frame takes the Euler result, α with it.
    assert not k.use_quaternion.any()
    np.testing.assert_allclose(k.omega, omega_from_euler(ang, rate), atol=1e-6)
    np.testing.assert_allclose(k.alpha, alpha_from_euler(ang, rate, acc), rtol=1e-5, atol=1e-3)
    w_true = omega_from_euler(ang, rate)
    assert np.abs(k.omega_quat - w_true).max() < 1e-3 * np.abs(w_true).max()
    np.testing.assert_allclose(np.linalg.norm(k.quat, axis=1), 1.0)
    assert not k.mirrored.any()


def test_body_kinematics_nan_frames_stay_nan():
    t, ang, *_, com, _, _ = cubic_euler_motion()
    R = zyx_to_matrix(*ang.T)
    R[200:215] = np.nan
    com = com.copy()
    com[200:215] = np.nan
    k = body_kinematics(R, com, t[1] - t[0], 91)
    for a in (k.euler, k.quat, k.omega, k.alpha, k.com, k.com_vel):
        assert np.isnan(a[200:215]).all()
        assert np.isfinite(np.delete(a, np.s_[200:215], axis=0)).all()
    # Fits beside the gap exclude it and stay exact on the cubic.
    np.testing.assert_allclose(
        np.delete(k.euler, np.s_[200:215], axis=0),
        np.delete(ang, np.s_[200:215], axis=0),
        atol=1e-9,
    )


def test_alpha_quaternion_matches_derivative_of_omega():
    # q(t) of a smooth, non-constant spin; α by central differences of ω_q (h⁴ small).
    fps = 1000.0
    t = np.arange(200) / fps
    rv = np.stack([np.sin(3 * t), 0.5 * t**2, np.cos(2 * t) - 1], axis=1)
    q = Rotation.from_rotvec(rv).as_quat()[:, [3, 0, 1, 2]]
    q = q * np.where(q[:, :1] < 0, -1.0, 1.0)
    qd = np.gradient(q, 1 / fps, axis=0, edge_order=2)
    qdd = np.gradient(qd, 1 / fps, axis=0, edge_order=2)
    from dfpipe.pipeline.angular import omega_quaternion

    w = omega_quaternion(q, qd)
    a = alpha_quaternion(q, qd, qdd)
    a_fd = np.gradient(w, 1 / fps, axis=0)
    np.testing.assert_allclose(a[5:-5], a_fd[5:-5], atol=2e-3)
    # A quaternion that is not unit length (smoothing shrinks it) gives the same α.
    scale = (1.0 + 0.1 * t)[:, None]
    qs = q * scale
    qsd = qd * scale + q * 0.1
    qsdd = qdd * scale + 2 * qd * 0.1
    np.testing.assert_allclose(alpha_quaternion(qs, qsd, qsdd), a, atol=1e-9)


def test_guided_euler_takes_the_pass_over_the_top():
    # The nose passes 0.3° beside the pole (as a noisy estimate of an exact pass does): the
    # literal per-frame rule spells it as a fast 180° swing of yaw and roll on the natural
    # branch; the guided rule passes over the top onto the mirrored branch, as for an exact
    # pass, and both spell the same rotations.
    F = 400
    theta = np.radians(np.linspace(60.0, 120.0, F))  # 0.15° per frame
    R_exact = zyx_to_matrix(0.2, theta, 0.1)
    miss = Rotation.from_euler("z", np.radians(0.3)).as_matrix()  # a small body-frame error
    R = R_exact @ miss
    lit, lit_mir = continuous_euler(R)
    gui, gui_mir = continuous_euler_guided(R, R, 100)
    np.testing.assert_allclose(zyx_to_matrix(*gui.T), R, atol=1e-12)
    assert not lit_mir.any() and np.abs(np.diff(lit[:, 0])).max() > np.radians(20)
    assert gui_mir[-1] and np.degrees(gui[-1, 1]) > 115
    ex, _ = continuous_euler(R_exact)
    far = np.abs(np.degrees(theta) - 90) > 20  # off the pole: 0.3° error, ≤ 0.3°/20° rad
    np.testing.assert_allclose(gui[far], ex[far], atol=np.radians(1.0))
    # Away from any pole the guided and literal rules are the same.
    R2 = zyx_to_matrix(np.linspace(0, 9, F), 0.3, np.linspace(0, -7, F))
    np.testing.assert_allclose(continuous_euler_guided(R2, R2, 100)[0], continuous_euler(R2)[0])


def test_body_pose_carries_landmarks_and_com():
    rng = np.random.default_rng(7)
    F = 30
    R_LB = Rotation.random(F, random_state=8).as_matrix()
    com = rng.normal(0, 40, (F, 3))
    yf = to_lab(R_LB, com, YFRAME_B)
    lm = to_lab(R_LB, com, LANDMARKS_B)
    tpl = anatomy_template(yf[:5], lm[:5])
    com_y = to_yframe(np.zeros((1, 3)), YFRAME_B)[0]
    R_est, com_est, _ = body_pose(yf, tpl, com_y)
    assert rot_angle(R_est, R_LB).max() < 1e-12
    np.testing.assert_allclose(com_est, com, atol=1e-11)
    _, com_none, _ = body_pose(yf, tpl, None)
    assert np.isnan(com_none).all()
