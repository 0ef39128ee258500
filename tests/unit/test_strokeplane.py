"""Stroke-plane frame and fit, against conventions.md written out by hand."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dfpipe.pipeline.euler import wing_angles_to_matrix
from dfpipe.pipeline.strokeplane import (
    _w_derivatives,
    canonical,
    deviations,
    fit_stroke_plane,
    initial_guess,
    pitching_axes,
    stroke_frame,
    stroke_normal,
)

D = np.radians


def _first_frames(gamma, beta, eta, stroke, dev, pitch):
    """W1 = R_BS · R_SW · Rz(−η) (N, 3, 3): the frames whose angles are the given ones."""
    R_SW = wing_angles_to_matrix(stroke, dev, pitch)
    return stroke_frame(gamma, beta) @ R_SW @ Rotation.from_euler("z", -eta).as_matrix()


def _flap(n=400, dev_amp=0.0, seed=0):
    t = np.linspace(0, 3.3 * 2 * np.pi, n)
    rng = np.random.default_rng(seed)
    return (
        D(40) * np.cos(t) + D(4),
        dev_amp * np.sin(2 * t + rng.uniform(0, 1)),
        D(85) - D(55) * np.tanh(2.5 * np.sin(t)),
    )


def test_stroke_frame_matches_the_conventions():
    g, b = D(-8.0), D(52.0)
    R = stroke_frame(g, b)
    Rz = np.array([[np.cos(g), -np.sin(g), 0], [np.sin(g), np.cos(g), 0], [0, 0, 1]])
    np.testing.assert_allclose(R[:, 2], Rz @ [np.sin(b), 0, np.cos(b)], atol=1e-15)
    np.testing.assert_allclose(R[:, 0], Rz @ [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(R[:, 1], np.cross(R[:, 2], R[:, 0]), atol=1e-15)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # β > 0 tilts the normal toward the head; y_S then points back and up.
    assert R[0, 2] > 0 and R[0, 1] < 0 and R[2, 1] > 0
    np.testing.assert_allclose(stroke_normal(g, b), R[:, 2], atol=1e-15)


def test_pitching_axis_turns_toward_the_trailing_edge():
    W1 = np.eye(3)[None]
    np.testing.assert_allclose(pitching_axes(W1, D(30))[0], [np.cos(D(30)), np.sin(D(30)), 0])


@pytest.mark.parametrize(
    ("gamma", "beta", "eta"),
    [(-8.0, 52.0, 4.0), (12.0, 46.0, -3.0), (0.0, 0.0, 0.0), (-60.0, -30.0, 45.0), (70, 80, -80)],
)
def test_canonical_keeps_the_plane_and_axis_and_lands_in_range(gamma, beta, eta):
    g, b, e = D(gamma), D(beta), D(eta)
    # Every other spelling of the same plane and axis line: flipped normal, η + 180°.
    for g2, b2, e2 in [
        (g, b, e),
        (g + np.pi, -b, e),
        (g, b + np.pi, e + np.pi),
        (g + np.pi, np.pi - b, e - np.pi),
    ]:
        cg, cb, ce = canonical(g2, b2, e2)
        assert abs(cg) < np.pi / 2 and abs(cb) < np.pi / 2 and abs(ce) < np.pi / 2
        np.testing.assert_allclose([cg, cb, ce], [g, b, e], atol=1e-12)


@pytest.mark.parametrize(
    ("gamma", "beta", "eta"), [(-8.0, 52.0, 4.0), (12.0, 46.0, -3.0), (25.0, -20.0, 15.0)]
)
def test_zero_deviation_is_recovered_exactly(gamma, beta, eta):
    stroke, _, pitch = _flap()
    W1 = _first_frames(D(gamma), D(beta), D(eta), stroke, 0.0, pitch)
    fit = fit_stroke_plane(W1)
    assert fit
    # Zero-residual least squares: rounding only (the issue asks 1e-6°).
    np.testing.assert_allclose(
        np.degrees([fit.gamma, fit.beta, fit.eta]), [gamma, beta, eta], atol=1e-9
    )
    assert np.degrees(fit.rms_deviation) < 1e-9
    # The grid guess (1° in η) is already close.
    np.testing.assert_allclose(np.degrees(fit.initial), [gamma, beta, eta], atol=1.0)


def test_with_deviation_the_fit_is_the_least_squares_minimum():
    g, b, e = D(12.0), D(46.0), D(-3.0)
    stroke, dev, pitch = _flap(dev_amp=D(5.0), seed=2)  # a figure-of-eight, phase-shifted
    W1 = _first_frames(g, b, e, stroke, dev, pitch)
    fit = fit_stroke_plane(W1)
    best = np.sum(deviations(W1, fit.gamma, fit.beta, fit.eta) ** 2)
    for k in range(3):
        for step in (-1e-4, 1e-4):
            p = np.array([fit.gamma, fit.beta, fit.eta])
            p[k] += step
            assert np.sum(deviations(W1, *p) ** 2) > best
    # θw is the deviation of R_SW: the rms reported is that of the angles themselves.
    assert fit.rms_deviation == pytest.approx(np.sqrt(best / len(W1)))
    # The plane that minimises the deviation is not the generating one: a phase-shifted
    # figure-of-eight correlates with the stroke, and tilting the plane absorbs part of it.
    assert fit.rms_deviation < np.sqrt(np.mean(dev**2))


def test_mirrored_right_wing_shares_the_plane():
    """A right wing reflected y → −y is a left wing: the pair's samples fit together."""
    stroke, _, pitch = _flap()
    left = _first_frames(D(-8), D(52), D(4), stroke, 0.0, pitch)
    M = np.diag([1.0, -1.0, 1.0])
    right_real = M @ left @ M  # the right wing's frame axes, reflected into the real body
    right_mirrored = M @ right_real @ M
    fit = fit_stroke_plane(np.concatenate([left, right_mirrored]))
    np.testing.assert_allclose(np.degrees([fit.gamma, fit.beta, fit.eta]), [-8, 52, 4], atol=1e-9)


def test_nan_rows_are_left_out_and_too_few_samples_fail():
    stroke, _, pitch = _flap(n=60)
    W1 = _first_frames(D(5), D(40), D(2), stroke, 0.0, pitch)
    W1[::3] = np.nan
    fit = fit_stroke_plane(W1)
    assert fit.n_samples == 40
    np.testing.assert_allclose(np.degrees([fit.gamma, fit.beta, fit.eta]), [5, 40, 2], atol=1e-9)
    few = fit_stroke_plane(W1[:6])
    assert not few and "need" in few.reason and np.isnan(few.gamma)


def test_a_list_of_sample_arrays_is_fitted_as_their_concatenation():
    stroke, dev, pitch = _flap(dev_amp=D(5.0), seed=3)
    W1 = _first_frames(D(12.0), D(46.0), D(-3.0), stroke, dev, pitch)
    W1[::7] = np.nan
    parts = [W1[:150], W1[150:151], W1[151:]]
    a, b = fit_stroke_plane(parts), fit_stroke_plane(W1)
    assert a.n_samples == b.n_samples
    np.testing.assert_allclose(
        [a.gamma, a.beta, a.eta, a.rms_deviation], [b.gamma, b.beta, b.eta, b.rms_deviation],
        rtol=0, atol=1e-13,
    )  # fmt: skip
    with pytest.raises(ValueError, match="shape"):
        fit_stroke_plane([W1, W1[:, :2]])


def test_initial_guess_alone():
    stroke, _, pitch = _flap()
    g, b, e = initial_guess(_first_frames(D(-8), D(52), D(4), stroke, 0.0, pitch), n_eta=180)
    # On the grid point η = 4° the smallest eigenvector is the exact normal.
    np.testing.assert_allclose(np.degrees([g, b, e]), [-8, 52, 4], atol=1e-9)


def test_bad_shape_raises():
    with pytest.raises(ValueError, match=r"shape \(N, 3, 3\)"):
        fit_stroke_plane(np.zeros((5, 3)))


def test_newton_hessian_is_the_cost_curvature():
    # The exact Hessian of ½Σθw² (Newton's steps) against central differences of the
    # exact gradient Jᵀr.
    R = _first_frames(D(-8.0), D(52.0), D(4.0), *_flap(dev_amp=D(6.0)))
    U = np.concatenate([R[:, :, 0], R[:, :, 1]], axis=1)

    def terms(p):
        W, W2 = _w_derivatives(p)
        P = U @ W
        s = P[:, 0]
        k = 1.0 / np.sqrt(1.0 - s**2)
        r, Dv = np.arcsin(s), P[:, 1:]
        J = k[:, None] * Dv
        H = J.T @ J + W2 @ (U.T @ (r * k)) + Dv.T @ (Dv * (r * k**3 * s)[:, None])
        return J.T @ r, H

    p = np.array([0.2, 0.7, -0.3])
    h = 1e-6
    numeric = np.array([(terms(p + h * e)[0] - terms(p - h * e)[0]) / (2 * h) for e in np.eye(3)])
    H = terms(p)[1]
    np.testing.assert_allclose(H, H.T, atol=1e-12 * np.abs(H).max())
    np.testing.assert_allclose(numeric, H, atol=1e-8 * np.abs(H).max())


def test_fit_end_point_is_the_minimum_to_rounding():
    # The cost is flat along one direction, where a tolerance-stopped fit ends wherever
    # rounding stops it; with Newton's steps a 1e-14 change of the input moves the result
    # by rounding only (the generator's truth planes, compared across machines, rely on it).
    R = _first_frames(D(-8.0), D(52.0), D(4.0), *_flap(n=4000, dev_amp=D(6.0)))
    ref = fit_stroke_plane(R)
    # at the end point the gradient Jᵀr vanishes to rounding
    U = np.concatenate([R[:, :, 0], R[:, :, 1]], axis=1)
    P = U @ _w_derivatives(np.array([ref.gamma, ref.beta, ref.eta]))[0]
    J = P[:, 1:] / np.sqrt(1.0 - P[:, :1] ** 2)
    r = np.arcsin(P[:, 0])
    assert np.linalg.norm(J.T @ r) < 1e-13 * np.linalg.norm(J) * np.linalg.norm(r)
    rng = np.random.default_rng(3)
    for _ in range(5):
        fit = fit_stroke_plane(R * (1 + 1e-14 * rng.normal(size=R.shape)))
        moved = np.abs(np.subtract((fit.gamma, fit.beta, fit.eta), (ref.gamma, ref.beta, ref.eta)))
        assert moved.max() < 1e-12


def test_degenerate_frames_keep_the_least_squares_fit():
    # One pitching axis repeated (no flapping): the plane through it is not unique, the
    # Hessian is singular; the fit still ends with a plane that holds the axis.
    R = np.repeat(_first_frames(D(-8.0), D(52.0), D(4.0), *_flap(n=3))[:1], 50, axis=0)
    fit = fit_stroke_plane(R)
    assert fit
    assert fit.rms_deviation < 1e-6
