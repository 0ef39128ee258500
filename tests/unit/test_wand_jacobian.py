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
