"""The wand bundle adjustment's analytic Jacobian against central differences of its own
residuals, for every parameter block (poses, intrinsics with and without distortion and
principal point, wand frames, background points)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dfpipe.calibration import wand


def _bundle(distortion: str, fix_pp: bool, seed: int = 0) -> tuple[wand._Bundle, np.ndarray]:
    rng = np.random.default_rng(seed)
    C, n_wand, n_bg = 3, 12, 4
    rvec = np.vstack([np.zeros(3), rng.normal(0, 0.4, (C - 1, 3))])
    t = np.vstack([np.zeros(3), rng.normal(0, 20, (C - 1, 3))])
    t[:, 2] += 400.0  # the points sit in front of every camera
    cams = wand._Cams(
        rvec,
        t,
        rng.uniform(800, 1200, C),
        rng.uniform(480, 540, (C, 2)),
        rng.normal(0, 0.1, (C, 2)) if distortion != "none" else np.zeros((C, 2)),
    )
    centre = rng.normal(0, 30, (n_wand, 3))
    direction = rng.normal(size=(n_wand, 3))
    bg = rng.normal(0, 30, (n_bg, 3))
    P = 2 * n_wand + n_bg
    seen = rng.random((P, C)) < 0.8
    seen[:, :2] = True
    uv = np.where(seen[..., None], rng.uniform(0, 1024, (P, C, 2)), np.nan)
    opts = wand.WandOptions(distortion=distortion, fix_principal_point=fix_pp)
    b = wand._Bundle(cams, centre, direction, bg, wand._observations(uv), 20.0, opts)
    x = b.x0 + rng.normal(0, 1e-2, b.x0.size)  # directions off their chart's origin too
    return b, x


@pytest.mark.parametrize(
    ("distortion", "fix_pp"), [("none", False), ("radial1", False), ("radial2", True)]
)
def test_analytic_jacobian_equals_central_differences(distortion, fix_pp):
    b, x = _bundle(distortion, fix_pp)
    J = b.jacobian(x).toarray()
    h = 1e-6 * np.maximum(1.0, np.abs(x))
    num = np.empty_like(J)
    for i in range(x.size):  # central differences, O(h²)
        e = np.zeros_like(x)
        e[i] = h[i]
        num[:, i] = (b.residuals(x + e) - b.residuals(x - e)) / (2 * h[i])
    scale = np.abs(num).max(axis=0, keepdims=True) + 1e-12
    np.testing.assert_allclose(J / scale, num / scale, atol=1e-6)
    # and nothing outside the declared sparsity
    assert not np.any(J[b.sparsity().toarray() == 0])


def test_right_jacobian_small_and_large_angles():
    rng = np.random.default_rng(1)
    for scale in (1e-9, 1e-3, 1.0, 3.0):
        phi = rng.normal(size=(5, 3))
        phi *= scale / np.linalg.norm(phi, axis=1, keepdims=True)
        Jr = wand._right_jacobian(phi)
        for k in range(5):
            d = 1e-7 * rng.normal(size=3)
            lhs = Rotation.from_rotvec(phi[k] + d)
            rhs = Rotation.from_rotvec(phi[k]) * Rotation.from_rotvec(Jr[k] @ d)
            assert (lhs.inv() * rhs).magnitude() < 1e-12


@pytest.mark.parametrize(
    ("distortion", "fix_pp"), [("none", False), ("radial1", False), ("radial2", True)]
)
def test_whitening_turns_the_normal_matrix_into_the_identity(distortion, fix_pp):
    b, _ = _realistic_bundle(0.3, distortion, fix_pp)
    J = b.jacobian(b.x0)
    T, T_inv = wand._whitening(J, b)
    JT = (J @ T).toarray()
    np.testing.assert_allclose(JT.T @ JT, np.eye(b.size), atol=1e-6)  # rounding: cond(J) ≈ 1e8
    np.testing.assert_allclose((T @ T_inv).toarray(), np.eye(b.size), atol=1e-9)


def _realistic_bundle(
    noise_px: float, distortion: str = "radial1", fix_pp: bool = False, seed: int = 2
) -> tuple[wand._Bundle, np.ndarray]:
    """Three cameras 400 mm from a 80 mm volume (camera 1's gauge), 60 wand frames of 20 mm
    seen by all, 6 background points: observations are the projections at x_true (+ noise);
    the bundle starts off, as from an initial rig (f 2 % off, poses and points off)."""
    rng = np.random.default_rng(seed)
    C, n_wand, n_bg = 3, 60, 6
    centre_w = np.array([0.0, 0.0, 400.0])
    rot = Rotation.from_euler("yx", [[0.0, 0.0], [35.0, 10.0], [-30.0, -8.0]], degrees=True)
    R = rot.as_matrix()
    t = centre_w - np.einsum("nij,j->ni", R, centre_w)  # each camera looks at the centre
    cams = wand._Cams(
        rot.as_rotvec(), t, np.array([1000.0, 1100.0, 950.0]), np.full((C, 2), 512.0),
        np.column_stack([rng.normal(0, 0.05, C), np.zeros(C)]),
    )  # fmt: skip
    centre = centre_w + rng.uniform(-40, 40, (n_wand, 3))
    direction = rng.normal(size=(n_wand, 3))
    bg = centre_w + rng.uniform(-40, 40, (n_bg, 3))
    uv = np.zeros((2 * n_wand + n_bg, C, 2))
    opts = wand.WandOptions(distortion=distortion, fix_principal_point=fix_pp)
    b = wand._Bundle(cams, centre, direction, bg, wand._observations(uv), 20.0, opts)
    x_true = b.x0.copy()
    b.obs = wand._Obs(
        b.obs.point,
        b.obs.cam,
        b.predict(x_true) + rng.normal(0, noise_px, (b.obs.cam.size, 2)),
    )
    x0 = x_true.copy()
    x0[: b.off_int] += rng.normal(0, 5e-3, b.off_int)  # rotations (rad), translations (mm)
    x0[b.off_int : b.off_fr : b.n_int] *= 1.02  # focal lengths
    x0[b.off_fr :] += rng.normal(0, 0.1, b.size - b.off_fr)  # wand frames, background points
    b.x0 = x0
    return b, x_true


def test_whitened_solve_reaches_the_plain_fits_minimum():
    """_Bundle.solve (whitened restarts) against least_squares on x itself as it was run
    before (x_scale="jac", LSMR to 1e-10): the same minimum (the cost to 1e-9; x to 1e-3, as
    flat as the cost is along the worst-determined camera parameters), and jac mapped back
    to x is the x-space Jacobian there."""
    from scipy.optimize import least_squares

    opts = wand.WandOptions(distortion="radial1", loss="linear")
    b, _ = _realistic_bundle(0.3)
    sol = b.solve(opts, 1.0)
    plain = least_squares(
        b.residuals, b.x0, jac=b.jacobian, method="trf", x_scale="jac",
        ftol=1e-10, xtol=1e-10, gtol=1e-10, tr_options={"atol": 1e-10, "btol": 1e-10},
    )  # fmt: skip
    assert sol.success and plain.success
    assert sol.cost == pytest.approx(plain.cost, rel=1e-9)
    np.testing.assert_allclose(sol.x, plain.x, rtol=0, atol=1e-3)
    np.testing.assert_allclose(sol.jac.toarray(), b.jacobian(sol.x).toarray(), atol=1e-8)
    # noise-free: the truth itself
    b0, x0_true = _realistic_bundle(0.0)
    np.testing.assert_allclose(b0.solve(opts, 1.0).x, x0_true, rtol=1e-8, atol=1e-8)
