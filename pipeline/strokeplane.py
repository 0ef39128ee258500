"""Stroke plane (γ, β) and pitching axis (η) of a wing pair (thesis §4.1.6, conventions.md).

In body coordinates, for a left wing (right wings are mirrored y → −y before anything here):

    z_S = Rz(γ) · (sin β, 0, cos β)       stroke-plane normal
    x_S = Rz(γ) · (0, 1, 0)               in the plane, lateral
    y_S = z_S × x_S
    a   = cos η · x₁ + sin η · y₁         pitching axis, from the first wing frame (x₁, y₁, z₁)

The deviation of the pitching axis from the stroke plane is θw = asin(z_S · a) (R_SW's R31).
``fit_stroke_plane`` finds γ, β, η minimising Σ θw² over every sample given (frames × wings
of the pair × stations) with ``scipy.optimize.least_squares`` on the residuals θw and their
exact Jacobian (compressed to 4 residuals: ``lsq.fit_compressed``). Initial guess: for a
fixed η the normal minimising Σ (n · a)² (≈ Σ θw²) is the eigenvector of the smallest
eigenvalue of Σ a aᵀ; that 3 × 3 matrix is quadratic in (cos η, sin η), so a 1° grid over η
costs one batched ``eigh`` and the best η on it seeds the fit.

The cost does not change under z_S → −z_S nor η → η + 180°; the result is reported in the
conventions' spelling: γ ∈ (−90°, 90°) (x_S toward the wing's own side), β ∈ (−90°, 90°)
(z_S dorsal), η ∈ (−90°, 90°) (the pitching axis outward, like the span).

Shapes: N samples (first wing frames stacked over frames, wings and stations). Angles rad.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .lsq import fit_compressed

__all__ = [
    "StrokePlaneFit",
    "canonical",
    "deviations",
    "fit_stroke_plane",
    "initial_guess",
    "pitching_axes",
    "stroke_frame",
    "stroke_normal",
]

_HALF_PI = np.pi / 2


def stroke_normal(gamma: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """z_S = Rz(γ)(sin β, 0, cos β) in body coordinates. Angles (...) rad → (..., 3)."""
    g, b = np.broadcast_arrays(np.asarray(gamma, dtype=float), np.asarray(beta, dtype=float))
    return np.stack([np.cos(g) * np.sin(b), np.sin(g) * np.sin(b), np.cos(b)], axis=-1)


def stroke_frame(gamma: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """R_BS = [x_S y_S z_S] (columns in body coordinates). Angles (...) rad → (..., 3, 3)."""
    z = stroke_normal(gamma, beta)
    g = np.broadcast_to(np.asarray(gamma, dtype=float), z.shape[:-1])
    x = np.stack([-np.sin(g), np.cos(g), np.zeros_like(g)], axis=-1)
    return np.stack([x, np.cross(z, x), z], axis=-1)


def pitching_axes(R_BW1: np.ndarray, eta: float) -> np.ndarray:
    """a = cos η x₁ + sin η y₁ of first wing frames R_BW1 (..., 3, 3) → (..., 3)."""
    R = np.asarray(R_BW1, dtype=float)
    return np.cos(eta) * R[..., :, 0] + np.sin(eta) * R[..., :, 1]


def canonical(gamma: float, beta: float, eta: float) -> tuple[float, float, float]:
    """The conventions' spelling of a stroke plane and pitching axis (rad).

    Same plane and axis line, with γ, β, η ∈ (−π/2, π/2): z_S flipped to the dorsal side
    when needed, γ chosen so that x_S points to +y, η taken modulo π.
    """
    n = stroke_normal(gamma, beta)
    if n[2] < 0:
        n = -n
    rho = np.hypot(n[0], n[1])
    if n[0] < 0:
        g, rho = np.arctan2(-n[1], -n[0]), -rho
    else:
        g = np.arctan2(n[1], n[0])
    b = np.arctan2(rho, n[2])
    e = np.mod(eta + _HALF_PI, np.pi) - _HALF_PI
    return float(g), float(b), float(e)


def _normal_to_angles(n: np.ndarray) -> tuple[float, float]:
    """(γ, β) of a unit normal, in the canonical spelling."""
    g, b, _ = canonical(np.arctan2(n[1], n[0]), np.arccos(np.clip(n[2], -1, 1)), 0.0)
    return g, b


def initial_guess(R_BW1: np.ndarray, n_eta: int = 180) -> tuple[float, float, float]:
    """(γ, β, η) rad from the η grid and the smallest eigenvector of Σ a aᵀ (see module doc).

    R_BW1 : (N, 3, 3) finite first wing frames (left-wing coordinates).
    n_eta : grid points over η ∈ [−90°, 90°).
    """
    return _initial_guess(R_BW1[:, :, 0], R_BW1[:, :, 1], n_eta)


def _initial_guess(x1: np.ndarray, y1: np.ndarray, n_eta: int = 180) -> tuple[float, float, float]:
    """``initial_guess`` of the samples' x₁ and y₁ (N, 3) each."""
    Sxx, Syy = x1.T @ x1, y1.T @ y1
    Sxy = x1.T @ y1
    eta = -_HALF_PI + np.pi * np.arange(n_eta) / n_eta
    c, s = np.cos(eta)[:, None, None], np.sin(eta)[:, None, None]
    M = c**2 * Sxx + s**2 * Syy + c * s * (Sxy + Sxy.T)  # (G, 3, 3) = Σ a aᵀ per η
    lam, vec = np.linalg.eigh(M)
    best = int(np.argmin(lam[:, 0]))
    g, b = _normal_to_angles(vec[best, :, 0])
    return g, b, float(eta[best])


@dataclass(frozen=True)
class StrokePlaneFit:
    """γ, β, η (rad, conventions' spelling) of one pair; falsy with ``reason`` when unfitted.

    rms_deviation : sqrt(mean θw²) at the solution, rad. n_samples : samples fitted.
    initial : the (γ, β, η) the least-squares fit started from.
    """

    gamma: float
    beta: float
    eta: float
    rms_deviation: float
    n_samples: int
    initial: tuple[float, float, float]
    reason: str | None = None

    def __bool__(self) -> bool:
        return self.reason is None


def deviations(R_BW1: np.ndarray, gamma: float, beta: float, eta: float) -> np.ndarray:
    """θw = asin(z_S · a) of each sample (N,), rad, for frames R_BW1 (N, 3, 3)."""
    s = pitching_axes(R_BW1, eta) @ stroke_normal(gamma, beta)
    return np.arcsin(np.clip(s, -1.0, 1.0))


def _w_derivatives(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """w(p) = (cos η n, sin η n) with its derivatives: (6, 4) [w, ∂w/∂γ, ∂w/∂β, ∂w/∂η] and
    the second derivatives (3, 3, 6) ∂²w/∂p_a∂p_b, p = (γ, β, η), n = z_S(γ, β)."""
    g, b, e = p
    cg, sg, cb, sb, ce, se = np.cos(g), np.sin(g), np.cos(b), np.sin(b), np.cos(e), np.sin(e)
    n = np.array([cg * sb, sg * sb, cb])
    n_g, n_b = np.array([-sg * sb, cg * sb, 0.0]), np.array([cg * cb, sg * cb, -sb])
    n_gg, n_gb = np.array([-cg * sb, -sg * sb, 0.0]), np.array([-sg * cb, cg * cb, 0.0])

    def even(v: np.ndarray) -> np.ndarray:  # (cos η v, sin η v)
        return np.r_[ce * v, se * v]

    def odd(v: np.ndarray) -> np.ndarray:  # ∂/∂η of even(v)
        return np.r_[-se * v, ce * v]

    W = np.stack([even(n), even(n_g), even(n_b), odd(n)], axis=1)
    W2 = np.array(
        [
            [even(n_gg), even(n_gb), odd(n_g)],
            [even(n_gb), even(-n), odd(n_b)],
            [odd(n_g), odd(n_b), -even(n)],
        ]
    )
    return W, W2


def _deviations(U: np.ndarray, p: np.ndarray):
    """θw of each sample and what its derivatives need, at p = (γ, β, η).

    U : (N, 6) the samples' (x₁, y₁) rows. Returns θw (N,), s = sin θw = U · w (N,),
    k = 1 / cos θw (N,), D = ∂s/∂p (N, 3) and ∂²w/∂p² (3, 3, 6).
    """
    W, W2 = _w_derivatives(p)
    P = U @ W  # (N, 4): U · w and its derivatives
    s = np.clip(P[:, 0], -1.0, 1.0)
    k = 1.0 / np.sqrt(np.maximum(1.0 - s**2, 1e-300))
    return np.arcsin(s), s, k, P[:, 1:], W2


def _solve(U: np.ndarray, p0: np.ndarray) -> np.ndarray:
    """(γ, β, η) minimising Σ asin(U · w)², w = (cos η n, sin η n), from p0.

    U : (N, 6) the samples' (x₁, y₁) rows. trf on the residuals and their exact Jacobian
    (compressed: ``lsq.fit_compressed``) to 1e-10, then Newton steps with the exact Hessian.
    The cost is flat along one direction (γ and η turn the pitching axis alike), where
    trf's steps shrink only linearly and its stopping test is decided by rounding (a
    1e-14 change of the input moved the end point by 2e-7°); Newton converges
    quadratically, so the result is the minimum to rounding, the same on every machine.
    """

    def fun_jac(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r, _, k, D, _ = _deviations(U, p)
        return r, k[:, None] * D

    p = fit_compressed(fun_jac, p0, method="trf", xtol=1e-10, ftol=1e-10, gtol=1e-10).x
    for _ in range(_NEWTON_STEPS):
        r, s, k, D, W2 = _deviations(U, p)
        J = k[:, None] * D
        # ∇²(½Σr²) = JᵀJ + Σ r ∇²r, ∇²r = k U·∂²w + k³ s (U·∂w)(U·∂w)ᵀ
        H = J.T @ J + W2 @ (U.T @ (r * k)) + D.T @ (D * (r * k**3 * s)[:, None])
        try:
            lowest = np.linalg.eigvalsh(H)[0]
            step = np.linalg.solve(H, J.T @ r)
        except np.linalg.LinAlgError:
            break
        # Only a polish of trf's fit: at a minimum (H positive definite) and a small step
        # (trf at 1e-10 leaves ~1e-6 rad along the flat direction); anything else (a
        # degenerate set of frames) keeps trf's.
        if not (lowest > 0 and np.isfinite(step).all() and np.abs(step).max() < _NEWTON_MAX):
            break
        p = p - step
    return p


#: Newton steps after trf (from 1e-10 each step squares the error: two reach rounding).
_NEWTON_STEPS = 2
_NEWTON_MAX = 1e-3  # rad: the largest step taken as a polish


def fit_stroke_plane(
    R_BW1: np.ndarray | Sequence[np.ndarray], *, min_samples: int = 10
) -> StrokePlaneFit:
    """γ, β, η minimising Σ θw² over the samples (thesis §4.1.6).

    Parameters
    ----------
    R_BW1 : (N, 3, 3) first wing frames (x = span, y toward the trailing edge) in body
        coordinates, right wings already mirrored; rows with NaN are left out. Or a
        sequence of such arrays (a pair's wings and stations), fitted as their
        concatenation without making it.
    min_samples : fewest finite samples for a fit (else a falsy result with the reason).
    """
    parts = [R_BW1] if isinstance(R_BW1, np.ndarray) else list(R_BW1)
    # (x₁, y₁) of each sample as one contiguous row: θw = asin(U · w(p)), w = (cos η n, sin η n)
    rows = []
    for part in parts:
        R = np.asarray(part, dtype=float)
        if R.ndim != 3 or R.shape[1:] != (3, 3):
            raise ValueError(f"R_BW1 needs shape (N, 3, 3), got {R.shape}")
        ok = np.isfinite(R).all(axis=(1, 2))
        rows.append(np.concatenate([R[ok, :, 0], R[ok, :, 1]], axis=1))
    U = np.concatenate(rows) if rows else np.zeros((0, 6))  # (N, 6)
    del rows
    n = len(U)
    nan = float("nan")
    if n < min_samples:
        return StrokePlaneFit(
            nan, nan, nan, nan, n, (nan, nan, nan), f"{n} samples, need ≥ {min_samples}"
        )
    p0 = _initial_guess(U[:, :3], U[:, 3:])
    g, b, e = canonical(*_solve(U, np.array(p0)))
    rms = float(np.sqrt(np.mean(_deviations(U, np.array([g, b, e]))[0] ** 2)))
    return StrokePlaneFit(g, b, e, rms, n, p0)
