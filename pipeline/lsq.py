"""Least squares with few parameters and very many residuals, at the cost of one pass per step.

``scipy.optimize.least_squares`` factors the full (N, p) Jacobian at every iteration (an SVD
for ``trf``, a QR for ``lm``) and copies it a few times: with p = 3 and N ~ 10⁶ samples (a
hinge or stroke-plane fit over 100,000 frames) that is most of the fit's time, though the
step depends on J and r only through JᵀJ and Jᵀr. ``fit_compressed`` hands the solver p + 1
residuals with the same cost and the same local model instead:

    JᵀJ = V Λ Vᵀ,   J̃ = [Λ^½ Vᵀ; 0],   r̃ = [Λ^-½ Vᵀ Jᵀr;  sqrt(|r|² − |Λ^-½ Vᵀ Jᵀr|²)]

so that |r̃|² = |r|², J̃ᵀJ̃ = JᵀJ and J̃ᵀr̃ = Jᵀr (and the column norms of J̃, which set the
solvers' scaling, are those of J). Every quantity the trust-region methods use (the cost,
the gradient, the Gauss–Newton model |r + J δ|² = |r̃ + J̃ δ|², hence the steps and the
stopping tests) is unchanged: the iterates are those of the full problem, to rounding.
Directions with λ ≤ eps · λmax (a rank-deficient J) carry no gradient and get a zero row.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.optimize import OptimizeResult, least_squares

__all__ = ["fit_compressed"]


def fit_compressed(
    fun_jac: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    x0: np.ndarray,
    **options: Any,
) -> OptimizeResult:
    """``least_squares`` of the residuals r(x) (N,) with Jacobian J(x) (N, p), N ≫ p.

    fun_jac : x (p,) → (r (N,), J (N, p)), both at x (they share their work).
    options : passed to ``least_squares`` (method, tolerances; loss must stay linear).
    Returns its result; ``fun`` and ``jac`` there are the compressed (p + 1) ones, ``cost``
    is the full problem's ½ |r|².
    """
    last: dict[str, Any] = {}

    def compressed(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if last.get("x") is None or not np.array_equal(last["x"], x):
            r, J = fun_jac(x)
            lam, V = np.linalg.eigh(J.T @ J)
            keep = lam > np.finfo(float).eps * max(lam[-1], 0.0)
            root = np.sqrt(np.where(keep, lam, 1.0))
            b = np.where(keep, (V.T @ (J.T @ r)) / root, 0.0)
            tail = np.sqrt(max(float(r @ r) - float(b @ b), 0.0))
            Jt = np.vstack([np.where(keep, root, 0.0)[:, None] * V.T, np.zeros(len(x))])
            last.update(x=np.array(x), r=np.append(b, tail), J=Jt)
        return last["r"], last["J"]

    return least_squares(
        lambda x: compressed(x)[0],
        np.asarray(x0, dtype=float),
        jac=lambda x: compressed(x)[1],
        **options,
    )
