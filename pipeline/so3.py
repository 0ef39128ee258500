"""Angular velocity by smoothing on SO(3): dfpipe's estimators beyond the thesis's five.

The thesis (§4.1.9) smooths Euler angles, rotation-matrix entries, quaternion components or
marker positions with a local cubic over 5 samples and differentiates the fit. At 200 Hz a
30 Hz motion has under 7 samples per period, and those fits are biased by 5–20 %. This
module holds what dfpipe does instead, all pure functions of arrays with time on axis 0
(F frames) and any trailing shape (...) for independent series (e.g. repeats):

- ``procrustes``: per-frame least-squares rotation of marker sets (batched Kabsch with the
  reflection guard); the pose every estimator here starts from.
- ``SplineSmoother``: a penalised quintic spline (knots at the samples, not-a-knot at the
  ends, penalty on the integrated squared third derivative), the smoothing parameter λ per
  series by generalised cross-validation (GCV) times a fixed factor; value and first
  derivative from the same spline. A few matrix products for all series at once.
- ``omega_quaternion_spline``: the spline on sign-continuous quaternions, then
  ω = 2 vec(q̄ ⊗ q̇)/|q|² (``angular.omega_quaternion``).
- ``omega_euler_spline``: the spline on continuous Z-Y-X angles, then eq. 4.13.
- ``omega_tangent``: local polynomial fits of the rotation vector in a moving tangent
  space, log(R_cᵀ R_{c+k}) against k, derivative at k = 0; exact for a constant spin.
- ``gate_by_pitch``: per frame, the Euler result where the Z-Y-X chart is well conditioned
  (|cos θ| above a bound over a neighbourhood), else the quaternion one.

Frames: R = R_LB maps body to lab; ω is the body-frame angular velocity (Ṙ = R S(ω)),
rad/s; quaternions are scalar first (conventions.md). Time step ``dt`` in s.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .angular import omega_euler, omega_quaternion

__all__ = [
    "GCV_LAMBDAS",
    "SplineFit",
    "SplineSmoother",
    "gate_by_pitch",
    "nearest_rotation",
    "omega_euler_spline",
    "omega_quaternion_spline",
    "omega_tangent",
    "procrustes",
    "quat_conjugate",
    "quat_log",
    "quat_multiply",
    "right_jacobian_apply",
]

# λ grid searched by GCV, in sample units (time measured in samples, so λ does not depend
# on the frame rate): from near interpolation to a near-quadratic fit of 200 samples.
GCV_LAMBDAS = np.logspace(-8, 4, 49)


# --- quaternions (scalar first), batched over any leading shape --------------------------


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of (..., 4) arrays (scalar first), broadcast together."""
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    return np.concatenate(
        [aw * bw - np.sum(av * bv, axis=-1, keepdims=True), aw * bv + bw * av + np.cross(av, bv)],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """q̄ of (..., 4) quaternions (scalar first)."""
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3), angle in [0, π], of unit quaternions (..., 4)."""
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    with np.errstate(invalid="ignore", divide="ignore"):
        # angle / s → 2 / w as s → 0 (small rotations).
        scale = np.where(s > 1e-12, angle / s, 2.0 / q[..., :1])
    return q[..., 1:] * scale


def right_jacobian_apply(r: np.ndarray, r_dot: np.ndarray) -> np.ndarray:
    """ω = J_r(r) ṙ for R(t) = R_c exp(S(r(t))), r and ṙ (..., 3).

    J_r(r) = I − (1 − cos θ)/θ² S(r) + (θ − sin θ)/θ³ S(r)², θ = |r|.
    """
    th = np.linalg.norm(r, axis=-1, keepdims=True)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ths - np.sin(ths)) / ths**3)
    c = np.cross(r, r_dot)
    return r_dot - a * c + b * np.cross(r, c)


# --- poses from markers -------------------------------------------------------------------


def procrustes(body: np.ndarray, lab: np.ndarray, *, center: bool = True) -> np.ndarray:
    """Least-squares rotations R with lab ≈ R body (+ t), one per frame and series.

    body : (M, 3) marker positions in the body frame (M ≥ 3, not on one line).
    lab : (..., M, 3) the same markers measured in the lab.
    center : True subtracts each set's centroid first (Kabsch: the maximum-likelihood pose
        under isotropic marker noise); False fits the vectors as given, e.g. offsets from a
        reference marker (the rotation nearest to their matrix: an orthogonal Procrustes).
    Returns R (..., 3, 3) with det R = +1 (the reflection guard); NaN where any marker is.
    """
    body = np.asarray(body, dtype=float)
    lab = np.asarray(lab, dtype=float)
    if body.ndim != 2 or body.shape[1] != 3 or lab.shape[-2:] != body.shape:
        raise ValueError(
            f"procrustes needs body (M, 3) and lab (..., M, 3), got {body.shape}, {lab.shape}"
        )
    if center:
        body = body - body.mean(axis=0)
        lab = lab - lab.mean(axis=-2, keepdims=True)
    H = np.einsum("...mi,mj->...ij", lab, body)  # Σ lab bodyᵀ: R = argmax tr(Rᵀ H)
    ok = np.isfinite(H).all(axis=(-2, -1))
    R, _ = nearest_rotation(np.where(ok[..., None, None], H, np.eye(3)))
    return np.where(ok[..., None, None], R, np.nan)


def nearest_rotation(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation R maximising tr(Rᵀ H), for cross-covariances H (..., 3, 3) (finite).

    SVD H = U S Vᵀ, R = U diag(1, 1, d) Vᵀ with d = sign det(U Vᵀ): the reflection guard
    of Kabsch's method, so det R = +1 always. Returns R (..., 3, 3) and S (..., 3)
    (descending; S[..., 1] ≈ 0 means the points were collinear).
    """
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U * np.stack([np.ones_like(d), np.ones_like(d), d], axis=-1)[..., None, :]
    return U @ Vt, S


# --- the penalised spline -----------------------------------------------------------------


@dataclass(frozen=True)
class SplineFit:
    """value (F, ...), d1 (F, ...) per s, and the λ used per series (...), sample units."""

    value: np.ndarray
    d1: np.ndarray
    lam: np.ndarray


class SplineSmoother:
    """Penalised spline smoothing of uniformly sampled series, value and first derivative.

    f minimises Σ_i (y_i − f(i))² + λ ∫ f⁽ᵐ⁾(x)² dx over splines of degree k with knots at
    the samples but the k − 1 nearest the ends (x in samples; default k = 5, m = 3: a
    quintic smoothing spline with not-a-knot ends; F basis functions for F samples). In the
    Demmler–Reinsch basis of the problem (an orthogonal A in which the smoother is diagonal,
    f = A diag(1/(1 + λ s)) Aᵀ y), every λ costs one diagonal scaling, so GCV over a λ grid
    and the fit are a few matrix products for all series at once.

    The operators depend only on (F, k, m): build once (``SplineSmoother.for_length``) and
    reuse. Series must be gap-free (NaN propagates).
    """

    def __init__(self, n_samples: int, degree: int = 5, penalty_order: int = 3) -> None:
        F, k, m = int(n_samples), int(degree), int(penalty_order)
        if not 1 <= m <= k or F < k + 2:
            raise ValueError(
                f"need 1 ≤ penalty_order ≤ degree and n_samples ≥ degree + 2, "
                f"got degree {k}, penalty_order {m}, n_samples {F}"
            )
        from scipy.interpolate import BSpline  # here: body.py imports this module at start-up

        x = np.arange(F, dtype=float)
        # Knots at the samples, less the k − 1 interior ones nearest the ends (as a
        # not-a-knot end condition does): F basis functions for F samples, so BᵀB is
        # positive definite and the smoother is an exact F × F operator.
        r1 = (k - 1) // 2
        inner = x[1 + r1 : F - 1 - (k - 1 - r1)]
        knots = np.concatenate([np.full(k + 1, x[0]), inner, np.full(k + 1, x[-1])])
        basis = BSpline(knots, np.eye(F), k)
        B = basis(x)  # (F, F)
        B1 = basis.derivative(1)(x)
        # ∫ (f⁽ᵐ⁾)² by Gauss–Legendre on every sample interval (exact: the integrand is a
        # polynomial of degree 2(k − m) between knots, and knots are at samples).
        g, gw = np.polynomial.legendre.leggauss(k - m + 1)
        xs = (x[:-1, None] + 0.5 + 0.5 * g[None, :]).ravel()
        ws = np.tile(0.5 * gw, F - 1)
        Dm = basis.derivative(m)(xs)
        P = (Dm * ws[:, None]).T @ Dm
        # Demmler–Reinsch: BᵀB = L Lᵀ, L⁻¹ P L⁻ᵀ = U diag(s) Uᵀ, A = B L⁻ᵀ U (orthogonal),
        # and the smoother is A diag(1/(1 + λ s)) Aᵀ.
        L = np.linalg.cholesky(B.T @ B)
        Li = np.linalg.inv(L)
        Mx = Li @ P @ Li.T
        s, U = np.linalg.eigh(0.5 * (Mx + Mx.T))
        self.n_samples, self.degree, self.penalty_order = F, k, m
        self._s = np.clip(s, 0.0, None)
        self._A = B @ Li.T @ U
        self._A1 = B1 @ Li.T @ U

    @staticmethod
    @lru_cache(maxsize=16)
    def for_length(n_samples: int, degree: int = 5, penalty_order: int = 3) -> SplineSmoother:
        """A shared smoother for series of ``n_samples`` (built once per shape)."""
        return SplineSmoother(n_samples, degree, penalty_order)

    def gcv(self, y: np.ndarray, lams: np.ndarray = GCV_LAMBDAS) -> np.ndarray:
        """λ minimising GCV(λ) = F · RSS(λ) / (F − tr S_λ)² per series; y (F, ...) → (...)."""
        F = self.n_samples
        Y = np.asarray(y, dtype=float).reshape(F, -1)
        z2 = (self._A.T @ Y) ** 2
        c = 1.0 / (1.0 + lams[:, None] * self._s[None, :])  # (L, F) smoother eigenvalues
        rss = ((1.0 - c) ** 2) @ z2  # A is orthogonal: RSS = Σ (1 − c)² z²
        dof = c.sum(axis=1)[:, None]
        score = F * rss / np.maximum(F - dof, 1e-9) ** 2
        return lams[np.argmin(score, axis=0)].reshape(np.shape(y)[1:])

    def fit(
        self, y: np.ndarray, dt: float, *, lam: float | np.ndarray | None = None, gcv_scale=1.0
    ) -> SplineFit:
        """Smooth y (F, ...) along axis 0.

        lam : λ (sample units), a number or one per series (...); None chooses it per series
            by GCV, then multiplies it by ``gcv_scale`` (GCV targets the fitted values, and
            a derivative wants somewhat more smoothing).
        Returns value, d1 = dy/dt (per s) and the λ used.
        """
        y = np.asarray(y, dtype=float)
        F = self.n_samples
        if y.shape[0] != F:
            raise ValueError(f"series of {F} samples expected on axis 0, got shape {y.shape}")
        if lam is None:
            lam = self.gcv(y) * gcv_scale
        lam = np.broadcast_to(np.asarray(lam, dtype=float), y.shape[1:])
        Y = y.reshape(F, -1)
        z = self._A.T @ Y
        z = z / (1.0 + self._s[:, None] * lam.reshape(1, -1))
        value = (self._A @ z).reshape(y.shape)
        d1 = (self._A1 @ z).reshape(y.shape) / dt
        return SplineFit(value, d1, np.array(lam))


def omega_quaternion_spline(
    q: np.ndarray, dt: float, *, lam=None, gcv_scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """ω (F, ..., 3) from the spline on sign-continuous quaternions q (F, ..., 4).

    Each component is smoothed on its own (λ per component by GCV × ``gcv_scale`` unless
    given); ω = 2 vec(q̄ ⊗ q̇)/|q|² of the smoothed q, which need not be unit length.
    Returns ω and the smoothed quaternions normalised (F, ..., 4).
    """
    q = np.asarray(q, dtype=float)
    fit = SplineSmoother.for_length(q.shape[0]).fit(q, dt, lam=lam, gcv_scale=gcv_scale)
    w = omega_quaternion(fit.value.reshape(-1, 4), fit.d1.reshape(-1, 4))
    unit = fit.value / np.linalg.norm(fit.value, axis=-1, keepdims=True)
    return w.reshape(q.shape[:-1] + (3,)), unit


def omega_euler_spline(
    angles: np.ndarray, dt: float, *, lam=None, gcv_scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """ω (F, ..., 3) by eq. 4.13 from the spline on continuous Z-Y-X angles (F, ..., 3).

    Returns ω and the smoothed angles (φ, θ, ψ), rad.
    """
    angles = np.asarray(angles, dtype=float)
    fit = SplineSmoother.for_length(angles.shape[0]).fit(angles, dt, lam=lam, gcv_scale=gcv_scale)
    return omega_euler(fit.value, fit.d1), fit.value


def gate_by_pitch(
    omega_e: np.ndarray,
    omega_q: np.ndarray,
    pitch: np.ndarray,
    *,
    cos_min: float = 0.9,
    halfwidth: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the Euler-rate ω where the Z-Y-X chart is far from gimbal lock, else ω_q.

    Eq. 4.13 itself is regular everywhere, but the angle rates it consumes grow without
    bound as cos θ → 0, and a smoother differentiating them is biased well before that: the
    Euler result is used where |cos θ| > ``cos_min`` over the ±``halfwidth`` samples around
    the frame (NaN pitch: the quaternion result).

    omega_e, omega_q : (F, ..., 3); pitch : θ (F, ...), rad. Returns ω (F, ..., 3) and
    use_quaternion (F, ...).
    """
    # The running minimum over ±halfwidth (ends padded with the end values). By a strided
    # view, not scipy.ndimage: importing ndimage costs the body stage more than the
    # smoothing itself (~0.3–0.9 s).
    c = np.abs(np.cos(np.asarray(pitch, dtype=float)))
    pad = [(halfwidth, halfwidth)] + [(0, 0)] * (c.ndim - 1)
    windows = np.lib.stride_tricks.sliding_window_view(
        np.pad(c, pad, mode="edge"), 2 * halfwidth + 1, axis=0
    )
    with np.errstate(invalid="ignore"):
        use_q = ~(windows.min(axis=-1) > cos_min)
    return np.where(use_q[..., None], omega_q, omega_e), use_q


# --- local fits in a moving tangent space -------------------------------------------------


@lru_cache(maxsize=32)
def _local_poly(F: int, window: int, degree: int) -> tuple[np.ndarray, ...]:
    """Window indices (F, n), offsets k (F, n) and the weights (F, n) giving the fitted value
    and first derivative (per sample) at k = 0 of unweighted least-squares polynomials;
    n-sample windows centred, shifted inward at the ends."""
    n = min(int(window), F)
    half = (n - 1) // 2
    i = np.arange(F)
    start = np.clip(i - half, 0, F - n)
    idx = start[:, None] + np.arange(n)
    k = idx - i[:, None]
    X = k[..., None].astype(float) ** np.arange(degree + 1)
    XtX = np.einsum("fnp,fnq->fpq", X, X)
    coef = np.linalg.solve(XtX, X.transpose(0, 2, 1))  # (F, p, n)
    return idx, k, coef[:, 0], coef[:, 1]


def _unwrap_offsets(r: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Make rotation vectors r (F, n, ..., 3) continuous in the offset, outward from k = 0.

    log() returns angles in [0, π]; a relative rotation past π comes back as the short way
    round. Each vector is replaced by r + 2πm r̂ (m an integer: the same rotation) closest
    to the linear extrapolation of its two inner neighbours. A loop over the
    window's offsets (a handful), not over frames.
    """
    F, n = k.shape
    out = r.copy()
    rows = np.arange(F)
    centre = np.argmax(k == 0, axis=1)
    shape = (F,) + (1,) * (r.ndim - 2)
    for step in (1, -1):
        for s in range(1, n):
            j = centre + step * s
            valid = (j >= 0) & (j < n)
            if not valid.any():
                break
            jj = np.clip(j, 0, n - 1)
            p1 = out[rows, np.clip(j - step, 0, n - 1)]
            p2 = out[rows, np.clip(j - 2 * step, 0, n - 1)] if s >= 2 else out[rows, centre]
            pred = 2.0 * p1 - p2 if s >= 2 else p1
            cur = out[rows, jj]
            th = np.linalg.norm(cur, axis=-1, keepdims=True)
            u = np.where(th > 1e-12, cur / np.where(th > 1e-12, th, 1.0), 0.0)
            # The same rotation is (θ + 2πm) u for any integer m: take the m nearest pred.
            m = np.round((np.sum(pred * u, axis=-1, keepdims=True) - th) / (2.0 * np.pi))
            best = cur + 2.0 * np.pi * m * u
            out[rows, jj] = np.where(valid.reshape(shape), best, cur)
    return out


def omega_tangent(q: np.ndarray, dt: float, window: int = 7, degree: int = 4) -> np.ndarray:
    """ω (F, ..., 3) from local polynomial fits in a moving tangent space of SO(3).

    At each frame c the window's rotations are taken relative to R_c, r_k = log(R_cᵀ R_{c+k})
    (continuous in k), and a least-squares polynomial of ``degree`` in k is fitted to each
    component; since r_0 = 0 and R(t) = R_c exp(S(r(t))), ω_c = J_r(r(0)) ṙ(0), with the
    fitted r(0) (0 for an interpolating fit). A constant spin gives r_k = k ω dt exactly,
    so the estimate is exact for any degree ≥ 1. Windows are ``window`` samples, centred,
    shifted inward at the ends.

    q : (F, ..., 4) unit quaternions of R_LB (scalar first; any sign convention).
    """
    q = np.asarray(q, dtype=float)
    F = q.shape[0]
    if not 1 <= degree < window <= F:
        raise ValueError(f"need 1 ≤ degree < window ≤ F, got {degree}, {window}, F = {F}")
    idx, k, w0, w1 = _local_poly(F, int(window), int(degree))
    rel = quat_multiply(quat_conjugate(q)[:, None], q[idx])  # (F, n, ..., 4)
    r = _unwrap_offsets(quat_log(rel), k)
    r0 = np.einsum("fn,fn...->f...", w0, r)
    r_dot = np.einsum("fn,fn...->f...", w1, r) / dt
    return right_jacobian_apply(r0, r_dot)
