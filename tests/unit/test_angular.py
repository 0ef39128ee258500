"""Orientation series and the angular-velocity estimators on closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dfpipe.pipeline.angular import (
    choose_omega,
    continuous_euler,
    continuous_quaternion,
    omega_euler,
    omega_markers,
    omega_quaternion,
    omega_rotation_matrix,
)
from dfpipe.pipeline.euler import zyx_to_matrix


def spin(F: int = 400, dt: float = 1e-3, w_body=(3.0, -2.0, 5.0)):
    """R(t) = R0 · exp(t S(ω_B)): a constant body-frame spin; and its exact Ṙ."""
    t = np.arange(F) * dt
    R0 = Rotation.from_rotvec([0.3, -0.2, 0.7])
    rot = R0 * Rotation.from_rotvec(np.outer(t, w_body))
    R = rot.as_matrix()
    w = np.asarray(w_body)
    S = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    return t, rot, R, R @ S


def test_continuous_euler_through_pitch_90():
    # An Immelmann-like path: pitch rises through 90° to 160°, yaw and roll smooth.
    F = 500
    s = np.linspace(0, 1, F)
    phi, theta, psi = 0.3 + 0.5 * s, np.deg2rad(10 + 150 * s), 0.2 * np.sin(3 * s)
    R = zyx_to_matrix(phi, theta, psi)
    ang, mir = continuous_euler(R)
    # Same rotations, no jumps, and the mirrored branch exactly where θ > 90°.
    np.testing.assert_allclose(zyx_to_matrix(*ang.T), R, atol=1e-12)
    assert np.abs(np.diff(ang, axis=0)).max() < np.deg2rad(2)
    np.testing.assert_array_equal(mir, theta > np.pi / 2)
    np.testing.assert_allclose(ang[:, 1], theta, atol=1e-9)
    np.testing.assert_allclose(ang[:, 0], phi, atol=1e-9)


def test_continuous_euler_unwraps_yaw_and_skips_nan():
    F = 300
    phi = np.linspace(0, 3 * 2 * np.pi, F)  # three full turns
    R = zyx_to_matrix(phi, 0.2, -0.1)
    R[100:110] = np.nan
    ang, mir = continuous_euler(R)
    ok = np.ones(F, bool)
    ok[100:110] = False
    np.testing.assert_allclose(ang[ok, 0], phi[ok], atol=1e-9)
    assert np.isnan(ang[~ok]).all() and not mir.any()


def test_continuous_quaternion_sign():
    _, _, R, _ = spin(F=2000, dt=2e-3)  # turns through > 2π: q changes sign if unchecked
    q = continuous_quaternion(R)
    assert q[0, 0] >= 0
    assert np.min(np.sum(q[1:] * q[:-1], axis=1)) > 0.99
    np.testing.assert_allclose(Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), R, atol=1e-12)


def test_estimators_on_constant_spin():
    t, _, R, R_dot = spin()
    w = np.array([3.0, -2.0, 5.0])
    np.testing.assert_allclose(omega_rotation_matrix(R, R_dot), np.tile(w, (len(t), 1)), atol=1e-12)
    # q̇ = ½ q ⊗ (0, ω_B) for a body-frame ω.
    q = continuous_quaternion(R)
    wq = np.concatenate([np.zeros((len(t), 1)), np.tile(w, (len(t), 1))], axis=1)
    qw, qv = q[:, :1], q[:, 1:]
    q_dot = 0.5 * np.concatenate(
        [-np.sum(qv * wq[:, 1:], axis=1, keepdims=True), qw * wq[:, 1:] + np.cross(qv, wq[:, 1:])],
        axis=1,
    )
    np.testing.assert_allclose(omega_quaternion(q, q_dot), np.tile(w, (len(t), 1)), atol=1e-12)
    # Markers: an origin and three 10 mm along the body axes, moving rigidly.
    body = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10.0]])
    r = np.einsum("fij,mj->fmi", R, body)
    r_dot = np.einsum("fij,mj->fmi", R_dot, body)
    np.testing.assert_allclose(omega_markers(r, r_dot, R), np.tile(w, (len(t), 1)), atol=1e-10)
    np.testing.assert_allclose(
        omega_markers(r[:, :3], r_dot[:, :3], R), np.tile(w, (len(t), 1)), atol=1e-10
    )


def test_omega_euler_matches_rotation_derivative():
    # Random smooth angles: ω from eq. 4.13 equals the antisymmetric part of RᵀṘ.
    t = np.linspace(0, 1, 2001)
    ang = np.stack([np.sin(3 * t), 0.8 * np.cos(2 * t), t**2], axis=1)
    rates = np.stack([3 * np.cos(3 * t), -1.6 * np.sin(2 * t), 2 * t], axis=1)
    R = zyx_to_matrix(*ang.T)
    R_dot = np.gradient(R, t, axis=0, edge_order=2)
    we = omega_euler(ang, rates)
    wr = omega_rotation_matrix(R, R_dot)
    np.testing.assert_allclose(we[5:-5], wr[5:-5], atol=1e-4)


@pytest.mark.parametrize("bad", [0.0, 50.0])
def test_choose_omega(bad):
    wq = np.tile([10.0, 0.0, 0.0], (4, 1))
    we = wq.copy()
    we[2] += [bad, 0, 0]
    w, use_q = choose_omega(we, wq)
    assert use_q.tolist() == [False, False, bad > 0, False]
    np.testing.assert_allclose(w, wq if bad else we)


def test_omega_markers_does_not_depend_on_the_length_unit():
    # markers 8 mm apart, in metres: det(AᵀA) ≈ 1e-13, once below an absolute threshold
    rng = np.random.default_rng(4)
    R = Rotation.random(20, random_state=5).as_matrix()
    body = np.array([[0, 0, 0], [8e-3, 0, 0], [0, 8e-3, 0], [0, 0, 8e-3]])
    w_lab = rng.normal(size=(20, 3)) * 50
    r = np.einsum("fij,mj->fmi", R, body)
    r_dot = np.cross(w_lab[:, None], r)
    w = omega_markers(r, r_dot, R)
    np.testing.assert_allclose(w, np.einsum("fji,fj->fi", R, w_lab), rtol=1e-9, atol=1e-9)
    # collinear markers are still refused
    line = np.array([[0, 0, 0], [8e-3, 0, 0], [16e-3, 0, 0]])
    r = np.einsum("fij,mj->fmi", R, line)
    assert np.isnan(omega_markers(r, np.cross(w_lab[:, None], r), R)).all()


def test_omega_markers_is_the_least_squares_solution_of_noisy_markers():
    # The closed-form normal equations against lstsq of the stacked rows v_i = ω × d_i.
    rng = np.random.default_rng(6)
    F, M = 50, 4
    R = Rotation.random(F, random_state=7).as_matrix()
    r = rng.normal(size=(F, M, 3)) * 10
    r_dot = rng.normal(size=(F, M, 3)) * 100
    w = omega_markers(r, r_dot, R)
    for f in range(F):
        d, v = r[f, 1:] - r[f, 0], r_dot[f, 1:] - r_dot[f, 0]
        A = np.concatenate([np.cross(di, np.eye(3)) for di in d])  # A ω stacks ω × d_i
        w_lab = np.linalg.lstsq(A, v.ravel(), rcond=None)[0]
        np.testing.assert_allclose(w[f], R[f].T @ w_lab, rtol=1e-10, atol=1e-10)
