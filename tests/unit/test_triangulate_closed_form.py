"""Closed forms: exact points, the DLTdv residual, degenerate views."""

from __future__ import annotations

import numpy as np
import pytest

from dfpipe.calibration.dlt import project
from dfpipe.calibration.triangulate import triangulate


def test_exact_points_any_leading_shape(rig3):
    X = np.random.default_rng(1).uniform(-75, 75, (4, 5, 3))
    tri = triangulate(rig3, project(rig3, X))
    assert tri.xyz.shape == (4, 5, 3) and tri.residual_px.shape == (4, 5)
    np.testing.assert_allclose(tri.xyz, X, atol=1e-9)
    np.testing.assert_allclose(tri.residual_px, 0, atol=1e-8)


def test_residual_is_dltdv_definition(rig3):
    # Two cameras: 2n − 3 = 1, so the residual is the root of the summed squared distances.
    X = np.array([[10.0, -20.0, 5.0]])
    uv = project(rig3, X)
    uv[0, 0] += [1.0, 0.0]
    uv[0, 2] = np.nan
    tri = triangulate(rig3, uv)
    d = np.linalg.norm(project(rig3[:2], tri.xyz[0]) - uv[0, :2], axis=-1)
    assert tri.residual_px[0] == pytest.approx(np.sqrt(np.sum(d**2) / 1.0), rel=1e-10)
    assert tri.residual_px[0] > 0.1


def test_single_view_and_parallel_rays_are_nan(rig3):
    uv = project(rig3, np.zeros((1, 3)))
    uv[0, 1:] = np.nan
    assert np.isnan(triangulate(rig3, uv).xyz).all()
    same = np.stack([rig3[0], rig3[0]])  # two identical cameras: rays coincide
    assert np.isnan(triangulate(same, project(same, np.zeros((1, 3)))).xyz).all()


def test_shape_errors_name_shapes(rig3):
    with pytest.raises(ValueError, match=r"\(C, 11\).*\(\.\.\., C, 2\)"):
        triangulate(rig3, np.zeros((5, 2, 2)))


@pytest.mark.parametrize("rule", [3.0, "auto"])
def test_blocks_give_the_whole_array_result(rig3, monkeypatch, rule):
    # Points are triangulated in blocks (cache size); blocks that split the points anywhere,
    # outlier drops included, give exactly what one block of all of them gives.
    from dfpipe.calibration import triangulate as tri_mod

    rng = np.random.default_rng(4)
    X = rng.uniform(-75, 75, (7, 11, 3))
    uv = project(rig3, X) + rng.normal(0, 0.5, (7, 11, 3, 2))
    uv[rng.random((7, 11, 3)) < 0.15] = np.nan
    uv[rng.random((7, 11)) < 0.1, 1] += 20.0  # outliers in camera 2
    monkeypatch.setattr(tri_mod, "_BLOCK", 10**9)
    whole = triangulate(rig3, uv, outlier_px=rule)
    assert whole.n_dropped > 0
    for block in (1, 5, 13, 76):
        monkeypatch.setattr(tri_mod, "_BLOCK", block)
        part = triangulate(rig3, uv, outlier_px=rule)
        for field in ("xyz", "residual_px", "n_cams", "dropped", "reproj_px"):
            np.testing.assert_array_equal(getattr(part, field), getattr(whole, field))
