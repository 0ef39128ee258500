"""Wing hinge centres: every wing marker, seen in the body frame, traces a sphere about its hinge.

The thesis (§4.1.6) models the wing–thorax joint as a ball joint and the wing as rigid, so
each marker k of a wing stays at a constant distance r_k from one point c fixed in the body
frame. ``fit_hinge`` finds c and the radii by constrained least squares, after Chang &
Pollard (2007), whom the thesis cites (their paper was not at hand; this is the geometric
form of the problem they pose): one centre shared by all markers, one radius per marker
(the constraint: a marker's distance to the centre does not change in time), minimising

    Σ_k Σ_f (|m_kf − c| − r_k)²

over the frames f where marker k is seen. For a fixed c the best r_k is the mean distance,
so the radii are eliminated (variable projection) and ``scipy.optimize.least_squares``
(Levenberg–Marquardt, on the compressed problem of ``lsq.fit_compressed``) works on c alone,
with the exact Jacobian −(u_kf − ū_k), u the unit vector c → m. The initial guess is the
Gamage–Lasenby (2002) closed form, the linear least-squares solution of the algebraic error
Σ (|m − c|² − r_k²)²:

    2 Σ_k Σ_f d dᵀ · c = Σ_k Σ_f d (|m|² − ⟨|m|²⟩_k),   d = m − ⟨m⟩_k.

Determinacy. A wing that only flaps about one axis moves every marker on a circle about
that axis: the centre can slide along the axis without changing any distance, and the fit
is singular there. Pitching (rotation about the span) and deviation take the markers out of
their flap planes and make the centre determinable. The fit reports
``spread = sqrt(λmin / λmax)`` of its normal matrix JᵀJ (how much worse the least-determined
direction is fixed than the best one; 0 for a pure flap) and the standard error of the
centre along that direction, and ``planar`` is set when ``spread < MIN_SPREAD``. A planar
fit is then not left to slide along the axis: its height there is where the line through
the leading-edge markers (``anchor``, on the span line through the hinge) meets the axis.

Shapes: F frames, K markers. Lengths in the trial's unit (mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .lsq import fit_compressed

__all__ = ["MIN_SPREAD", "HingeFit", "fit_hinge", "gamage_lasenby"]

#: Below this ratio of the weakest to the strongest direction's leverage (singular values of
#: the fit's Jacobian) the centre is flagged as poorly determined along the weak axis. A
#: pure flap gives 0 (to rounding, or ~0.02 at 0.1 mm of noise); the synthetic wings, which
#: pitch by ~110° per half stroke, give 0.08–0.14 (0.08 with no deviation at all); a flap
#: with ≤ 30° of pitch and no deviation gives < 0.03, where 0.1 mm of noise already moves
#: the centre by ~0.4 mm along the weak axis.
MIN_SPREAD = 0.05


@dataclass(frozen=True)
class HingeFit:
    """The result of ``fit_hinge``; falsy (``reason`` set, numbers NaN) when no fit was possible.

    centre : (3,) hinge position, in the coordinates of the input markers.
    radii : (K,) each marker's distance to the centre (NaN for markers never seen).
    rms : RMS of the geometric residuals |m − c| − r_k over all samples used.
    n_samples : marker-frames used.
    spread : sqrt(λmin/λmax) of JᵀJ at the solution (dimensionless, 0 = undetermined).
    weak_axis : (3,) unit direction along which the centre is least determined.
    weak_se : standard error of the centre along ``weak_axis`` (rms / sqrt(λmin)).
    planar : spread < MIN_SPREAD: the motion is too planar to fix the centre along the
        weak (stroke) axis.
    held : the data could not fix the centre along the weak axis, so it was placed there
        from the anchor markers (see ``fit_hinge``); ``weak_axis`` is then the flap axis.
    """

    centre: np.ndarray
    radii: np.ndarray
    rms: float
    n_samples: int
    spread: float
    weak_axis: np.ndarray
    weak_se: float
    planar: bool
    held: bool = False
    reason: str | None = None

    def __bool__(self) -> bool:
        return self.reason is None


def _failed(K: int, reason: str, n: int = 0) -> HingeFit:
    nan3 = np.full(3, np.nan)
    return HingeFit(
        nan3, np.full(K, np.nan), np.nan, n, np.nan, nan3, np.nan, planar=False, reason=reason
    )


def _check(markers: np.ndarray) -> np.ndarray:
    m = np.asarray(markers, dtype=float)
    if m.ndim != 3 or m.shape[-1] != 3:
        raise ValueError(f"markers need shape (F, K, 3), got {m.shape}")
    return m


def gamage_lasenby(markers: np.ndarray) -> np.ndarray:
    """Closed-form sphere centre shared by K markers (Gamage & Lasenby 2002).

    markers : (F, K, 3), NaN where a marker is missing (its frames are left out).
    Returns the centre (3,). Where the normal matrix is singular (a pure flap) the
    pseudo-inverse puts the undetermined component of the centre at the markers' centroid.
    """
    m = _check(markers)
    ok = np.isfinite(m).all(axis=-1)  # (F, K)
    w = ok[..., None]
    n = ok.sum(axis=0)  # (K,)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(w, m, 0.0).sum(axis=0) / n[:, None]  # (K, 3)
        sq = np.where(ok, np.einsum("fki,fki->fk", m, m), 0.0)
        mean_sq = sq.sum(axis=0) / n
    d = np.where(w, m - mean, 0.0)
    A = 2.0 * np.einsum("fki,fkj->ij", d, d)
    b = np.einsum("fki,fk->i", d, np.where(ok, sq - mean_sq, 0.0))
    centroid = mean[n > 0].mean(axis=0)
    return centroid + np.linalg.pinv(A, rcond=1e-10) @ (b - A @ centroid)


def _held_fit(pts, k_idx, counts, c0, anchor, solve, per_marker_mean):
    """The centre of a (nearly) pure flap: in-plane by least squares, along the axis from
    the anchor markers. Returns (centre, axis).

    Each marker circles the flap axis n in a plane ⊥ n, so the per-marker-centred samples
    span that plane and their smallest singular vector is n. The distances are blind to the
    centre's height along n; the in-plane fit is done at any height. Markers on a line
    through the hinge circle at heights H_k = z0 + t ρ_k proportional to their circle radii
    ρ_k (the line is a generator of a cone about n with its apex at the hinge), so the
    hinge's height z0 is the intercept of H on ρ over the anchor markers (one anchor: its
    own height, i.e. the span taken perpendicular to the axis).
    """
    K = len(counts)
    idx = np.arange(K) if anchor is None else np.asarray(anchor, dtype=int)
    idx = idx[counts[idx] > 0]
    sel = np.isin(k_idx, idx) if idx.size else np.ones(len(k_idx), bool)
    d = (pts - per_marker_mean(pts))[sel]
    normal = np.linalg.svd(d, full_matrices=False)[2][-1]
    basis = np.linalg.svd(np.eye(3) - np.outer(normal, normal))[0][:, :2]
    c_plane = solve(c0, basis)
    height = pts @ normal
    rho = np.linalg.norm((pts - c_plane) - np.outer(height - c_plane @ normal, normal), axis=1)
    H = np.bincount(k_idx, weights=height, minlength=K)[idx] / counts[idx]
    P = np.bincount(k_idx, weights=rho, minlength=K)[idx] / counts[idx]
    if idx.size >= 2 and np.ptp(P) > 1e-9 * max(P.max(), 1e-300):
        z0 = np.polynomial.polynomial.polyfit(P, H, 1)[0]
    else:
        z0 = float(np.mean(H)) if idx.size else float(np.mean(height))
    return c_plane + (z0 - c_plane @ normal) * normal, normal


def fit_hinge(
    markers: np.ndarray,
    *,
    anchor: np.ndarray | list[int] | None = None,
    x0: np.ndarray | None = None,
    min_spread: float = MIN_SPREAD,
    min_samples: int = 10,
) -> HingeFit:
    """One hinge centre for a wing's markers: common centre, one radius per marker.

    Parameters
    ----------
    markers : (F, K, 3) marker positions in the body frame (mm), NaN where missing.
    anchor : indices of the markers that lie on a line through the hinge (the leading-edge
        markers, or the two-marker layout's outer one); default all. Used only when the
        motion is too planar (``planar``): a free fit of a noisy pure flap drifts along the
        flap axis wherever the noise takes it (tens of mm), so the centre is then fitted
        across the axis and placed along it where the line through these markers meets
        the axis (``held``; see ``_held_fit``).
    x0 : (3,) initial centre; default the Gamage–Lasenby closed form.
    min_spread : the ``planar`` threshold on ``spread`` (see the module docstring).
    min_samples : fewest marker-frames for a fit (else a falsy result with the reason).

    Returns
    -------
    HingeFit (falsy when too few samples or the initial guess is not finite).
    """
    m = _check(markers)
    K = m.shape[1]
    ok = np.isfinite(m).all(axis=-1)
    n_samples = int(ok.sum())
    need = max(min_samples, 4)
    if n_samples < need:
        return _failed(K, f"{n_samples} marker-frames seen, need ≥ {need}", n_samples)
    counts = ok.sum(axis=0).astype(float)
    if not (counts >= 2).any():
        return _failed(K, "no marker seen in two frames", n_samples)
    # Marker-major samples: each marker's are contiguous, so its sums are one reduceat.
    k_idx, f_idx = np.nonzero(ok.T)
    pts = m[f_idx, k_idx]  # (N, 3)
    n_k = counts[counts > 0].astype(np.intp)
    starts = np.concatenate([[0], np.cumsum(n_k)[:-1]])

    def per_marker_mean(v: np.ndarray) -> np.ndarray:
        """(N, d) sample values → (N, d) the mean of each sample's marker."""
        return np.repeat(np.add.reduceat(v, starts, axis=0) / n_k[:, None], n_k, axis=0)

    def fun_jac(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals |m − c| − r_k (N,) and their Jacobian −(u − ū_k) (N, 3)."""
        u = pts - c
        dist = np.sqrt(np.einsum("ni,ni->n", u, u))[:, None]
        u /= dist
        J = per_marker_mean(u)
        J -= u
        return (dist - per_marker_mean(dist))[:, 0], J

    def solve(c0: np.ndarray, basis: np.ndarray) -> np.ndarray:
        """Least squares over c = c⊥ + basis · x, from c0 (basis (3, d) orthonormal).

        x holds coordinates of c itself (not a step from c0) so that the relative
        tolerances apply to the centre's size. Levenberg–Marquardt (MINPACK), on the
        compressed problem (``lsq.fit_compressed``: the same iterates at a fraction of
        the cost).
        """
        x0 = basis.T @ c0
        fixed = c0 - basis @ x0

        def reduced(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            r, J = fun_jac(fixed + basis @ x)
            return r, J @ basis

        sol = fit_compressed(reduced, x0, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12)
        return fixed + basis @ sol.x

    c0 = gamage_lasenby(m) if x0 is None else np.asarray(x0, dtype=float)
    if not np.isfinite(c0).all():
        return _failed(K, "the closed-form initial guess is not finite", n_samples)
    c = solve(c0, np.eye(3))
    r, J = fun_jac(c)
    lam, vec = np.linalg.eigh(J.T @ J)
    planar = not (lam[-1] > 0 and np.sqrt(max(lam[0], 0.0) / lam[-1]) >= min_spread)
    held = False
    if planar:
        c, normal = _held_fit(pts, k_idx, counts, c0, anchor, solve, per_marker_mean)
        held = True
        r, J = fun_jac(c)
        lam, vec = np.linalg.eigh(J.T @ J)
    dist = np.linalg.norm(pts - c, axis=1)
    radii = np.full(K, np.nan)
    radii[counts > 0] = np.add.reduceat(dist, starts) / n_k
    lam = np.clip(lam, 0.0, None)
    spread = float(np.sqrt(lam[0] / lam[-1])) if lam[-1] > 0 else 0.0
    rms = float(np.sqrt(np.mean(r**2)))
    weak_se = float(rms / np.sqrt(lam[0])) if lam[0] > 0 else np.inf
    return HingeFit(
        centre=c,
        radii=radii,
        rms=rms,
        n_samples=n_samples,
        spread=spread,
        weak_axis=normal if held else vec[:, 0],
        weak_se=weak_se,
        planar=planar or spread < min_spread,
        held=held,
    )
