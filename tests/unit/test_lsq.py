"""lsq.fit_compressed: the same solution, cost and iterations as least_squares on all residuals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from dfpipe.pipeline.lsq import fit_compressed

rng = np.random.default_rng(5)
T = np.linspace(0.0, 3.0, 4000)
Y = 2.0 * np.exp(-1.3 * T) + 0.5 * np.sin(4.0 * T) + rng.normal(0, 0.05, T.size)


def _fun_jac(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, k, b = p
    e = np.exp(-k * T)
    r = a * e + b * np.sin(4.0 * T) - Y
    return r, np.stack([e, -a * T * e, np.sin(4.0 * T)], axis=1)


@pytest.mark.parametrize("method", ["trf", "lm", "dogbox"])
def test_compressed_fit_follows_the_full_problem(method):
    x0 = np.array([0.5, 0.2, 0.0])
    tol = dict(xtol=1e-14, ftol=1e-14, gtol=1e-14)
    full = least_squares(
        lambda p: _fun_jac(p)[0], x0, jac=lambda p: _fun_jac(p)[1], method=method, **tol
    )
    comp = fit_compressed(_fun_jac, x0, method=method, **tol)
    np.testing.assert_allclose(comp.x, full.x, rtol=1e-10)
    assert comp.cost == pytest.approx(full.cost, rel=1e-12)
    assert comp.fun.shape == (4,) and comp.jac.shape == (4, 3)
    # the same steps: the same number of evaluations, within a rounding-decided last one
    assert abs(comp.nfev - full.nfev) <= 1
    # the truth is within the noise
    assert abs(comp.x[1] - 1.3) < 0.05


def test_rank_deficient_jacobian_fits_the_determined_part():
    # Two parameters that only enter as their sum: J has rank 1 (its zero eigenvalue gets a
    # zero row); the cost still falls to its minimum with the sum right.
    def fun_jac(p):
        s = p[0] + p[1]
        return s * T - 2.0 * T, np.stack([T, T], axis=1)

    for method in ("trf", "lm"):
        tol = dict(xtol=1e-14, ftol=1e-14, gtol=1e-14)
        sol = fit_compressed(fun_jac, np.array([0.3, -0.1]), method=method, **tol)
        assert sol.x.sum() == pytest.approx(2.0, abs=1e-9)
        assert sol.cost < 1e-16 and np.isfinite(sol.x).all()
