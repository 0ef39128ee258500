"""Orientation time series and body angular velocity, the ways the thesis compares (§4.1.9).

Everything here is a pure function of arrays with time on axis 0 (F frames); the smoothing
that feeds the derivatives is ``dfpipe.pipeline.smoothing.lowess``. Frames: R = R_LB maps
body to lab (columns are the body axes in lab coordinates); ω is in the body frame,
Ṙ = R S(ω), rad/s (conventions.md).

- ``continuous_euler``: Z-Y-X angles with natural/mirrored branch switching and unwrapping.
- ``continuous_quaternion``: scalar-first unit quaternions with a continuous sign.
- ω estimators: ``omega_euler`` (eq. 4.13), ``omega_rotation_matrix`` (S(ω) = RᵀṘ),
  ``omega_quaternion`` (2·vec(q̄ ⊗ q̇)), ``omega_markers`` (least squares over marker
  velocities; three markers give eq. 4.16), and ``choose_omega``, the dual Euler/quaternion
  rule of ``dfpipe run``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .euler import matrix_to_zyx, mirrored, omega_from_euler

__all__ = [
    "OMEGA_AGREE_ABS",
    "OMEGA_AGREE_REL",
    "choose_omega",
    "continuous_euler",
    "continuous_quaternion",
    "omega_euler",
    "omega_markers",
    "omega_quaternion",
    "omega_rotation_matrix",
    "wrap_angle",
]

TWO_PI = 2.0 * np.pi


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles (rad, any shape) to (−π, π]."""
    return np.pi - np.mod(np.pi - a, TWO_PI)


def _last_valid(ok: np.ndarray) -> np.ndarray:
    """Per series, the index of the last valid frame at or before each frame (F, ...);
    frames before the first valid one point at the first valid one (−1 without any)."""
    F = ok.shape[0]
    frames = np.arange(F).reshape((F,) + (1,) * (ok.ndim - 1))
    last = np.maximum.accumulate(np.where(ok, frames, -1), axis=0)
    first = np.where(ok.any(axis=0), np.argmax(ok, axis=0), -1)
    return np.where(last < 0, first, last)


def continuous_euler(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous Z-Y-X angles of a rotation series, per conventions.md.

    The series starts on the natural branch; at each next valid frame the branch (natural
    or mirrored) closer to the previous frame's angles is taken (sum of squared differences,
    each modulo 2π), then every angle is unwrapped so that no 2π jump remains. NaN frames
    (no pose) stay NaN and are skipped: the next valid frame continues from the last one.

    The choice needs no scan over frames: the distance from a frame's mirrored angles to
    the previous frame's mirrored angles equals the distance between the two natural ones
    (and natural-to-mirrored equals mirrored-to-natural), so whether the branch *switches*
    at a frame depends only on the natural and mirrored angles of the two frames, and the
    branch in use is the parity of the switches so far.

    Parameters
    ----------
    R : (F, ..., 3, 3) rotation matrices, NaN for frames without a pose; any trailing
        shape (...) holds independent series (e.g. repeats).

    Returns
    -------
    angles : (F, ..., 3) as (φ, θ, ψ), rad, continuous and unbounded.
    mirrored_branch : (F, ...) bool, True where the mirrored branch is in use.
    """
    R = np.asarray(R, dtype=float)
    nat = np.stack(matrix_to_zyx(R), axis=-1)  # (F, ..., 3)
    mir = np.stack(mirrored(*np.moveaxis(nat, -1, 0)), axis=-1)
    ok = np.isfinite(nat).all(axis=-1)
    angles = np.full(nat.shape, np.nan)
    if not ok.any():
        return angles, np.zeros(ok.shape, dtype=bool)
    last = _last_valid(ok)  # (F, ...)
    prev = np.concatenate([last[:1], last[:-1]], axis=0)  # last valid frame before each
    has_prev = ok & (np.arange(ok.shape[0]).reshape((-1,) + (1,) * (ok.ndim - 1)) > prev)
    prev_nat = np.take_along_axis(nat, np.maximum(prev, 0)[..., None], axis=0)
    with np.errstate(invalid="ignore"):
        dn = np.sum(wrap_angle(nat - prev_nat) ** 2, axis=-1)
        dm = np.sum(wrap_angle(mir - prev_nat) ** 2, axis=-1)
    switch = has_prev & (dm < dn)
    branch = (np.cumsum(switch, axis=0) % 2).astype(bool) & ok
    picked = np.where(branch[..., None], mir, nat)
    # Unwrap over valid frames only: gaps are filled with the last valid angles (zero
    # steps), unwrapped, then emptied again.
    filled = np.take_along_axis(picked, np.maximum(last, 0)[..., None], axis=0)
    angles = np.where(ok[..., None], np.unwrap(filled, axis=0), np.nan)
    return angles, branch


def continuous_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (F, ..., 4), scalar first, of R (F, ..., 3, 3); qw ≥ 0 at the first
    valid frame, then the sign that keeps q continuous (q·q_prev ≥ 0 with the previous
    valid frame). NaN frames stay NaN. Any trailing shape (...) holds independent series."""
    R = np.asarray(R, dtype=float)
    q = np.full(R.shape[:-2] + (4,), np.nan)
    ok = np.isfinite(R).all(axis=(-2, -1))
    if not ok.any():
        return q
    xyzw = Rotation.from_matrix(R[ok]).as_quat()  # scalar last
    q[ok] = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    # Sign continuity: flip where the dot with the previous valid frame is negative; the
    # flips accumulate, hence the cumulative product. Gaps carry the last valid quaternion
    # (a dot of 1: no flip).
    filled = np.take_along_axis(q, np.maximum(_last_valid(ok), 0)[..., None], axis=0)
    dots = np.sum(filled[1:] * filled[:-1], axis=-1)
    first = np.where(filled[0, ..., 0] >= 0, 1.0, -1.0)
    sign = np.concatenate([first[None], np.where(dots < 0, -1.0, 1.0)], axis=0)
    return np.where(ok[..., None], filled * np.cumprod(sign, axis=0)[..., None], np.nan)


def omega_euler(angles: np.ndarray, rates: np.ndarray) -> np.ndarray:
    """ω (F, 3) from Z-Y-X angles (F, 3) and their rates (F, 3) (thesis eq. 4.13)."""
    return omega_from_euler(angles, rates)


def omega_rotation_matrix(R: np.ndarray, R_dot: np.ndarray) -> np.ndarray:
    """ω (F, 3) from R (F, 3, 3) and Ṙ: the antisymmetric part of S = Rᵀ Ṙ (eq. 4.14).

    Taking the antisymmetric part discards what smoothing did to R's orthogonality.
    """
    S = np.einsum("fji,fjk->fik", R, R_dot)
    A = 0.5 * (S - np.swapaxes(S, 1, 2))
    return np.stack([A[:, 2, 1], A[:, 0, 2], A[:, 1, 0]], axis=-1)


def omega_quaternion(q: np.ndarray, q_dot: np.ndarray) -> np.ndarray:
    """ω (F, 3) = 2 · vec(q̄ ⊗ q̇) / |q|² from q, q̇ (F, 4), scalar first (eq. 4.15).

    Dividing by |q|² keeps the estimate right for smoothed quaternions that are no longer
    exactly unit length.
    """
    w, v = q[:, 0], q[:, 1:]
    wd, vd = q_dot[:, 0], q_dot[:, 1:]
    # vec(q̄ ⊗ q̇) = w v̇ − ẇ v − v × v̇
    vec = w[:, None] * vd - wd[:, None] * v - np.cross(v, vd)
    return 2.0 * vec / np.sum(q * q, axis=1)[:, None]


def omega_markers(r: np.ndarray, r_dot: np.ndarray, R: np.ndarray) -> np.ndarray:
    """ω (F, 3) in the body frame from M ≥ 3 markers' positions and velocities.

    Rigid motion gives ṙ_i − ṙ_1 = ω_L × (r_i − r_1) for every marker i > 1; ω_L (lab frame)
    is their least-squares solution (with three markers, thesis eq. 4.16), and ω = Rᵀ ω_L.

    r, r_dot : (F, M, 3) lab positions and velocities; R : (F, 3, 3) body → lab.
    """
    d = r[:, 1:] - r[:, :1]  # (F, M−1, 3)
    v = r_dot[:, 1:] - r_dot[:, :1]
    # ω × d_i = v_i for every marker: −S(d_i) ω = v_i, S(d) x = d × x. The normal equations
    # in closed form, N = Σ S(d_i)ᵀ S(d_i) = Σ (|d_i|² I − d_i d_iᵀ) and Σ S(d_i) v_i =
    # Σ d_i × v_i, solved by the adjugate: elementwise over frames, where batched LAPACK
    # pays its per-matrix overhead on 3 × 3 systems.
    dd = np.einsum("fmi,fmj->fij", d, d)
    N = np.einsum("fii->f", dd)[:, None, None] * np.eye(3) - dd
    rhs = np.cross(d, v).sum(axis=1)
    (a, b, c), (_, e, f), (_, _, i) = (N[:, k, :].T for k in range(3))
    A00, A01, A02 = e * i - f * f, c * f - b * i, b * f - c * e
    A11, A12, A22 = a * i - c * c, b * c - a * f, a * e - b * b
    det = a * A00 + b * A01 + c * A02
    out = np.full((r.shape[0], 3), np.nan)
    ok = np.isfinite(det) & np.isfinite(rhs).all(axis=1)
    # Collinear markers leave ω along their line undetermined. The test is relative
    # (det against (trace/3)³, both ∝ |d|⁶) so that it does not depend on the length unit.
    scale = ((a + e + i) / 3.0) ** 3
    ok &= np.abs(np.where(ok, det, 0.0)) > 1e-12 * np.where(ok, scale, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        x, y, z = rhs.T / np.where(ok, det, np.nan)
        w_lab = np.stack(
            [A00 * x + A01 * y + A02 * z, A01 * x + A11 * y + A12 * z, A02 * x + A12 * y + A22 * z],
            axis=1,
        )
    out[ok] = np.einsum("fji,fj->fi", R[ok], w_lab[ok])
    return out


# The dual rule: where Euler-rate and quaternion ω agree, Euler is kept (the thesis finds it
# the more accurate when it works); where they disagree the Euler angles are near their
# singularity and the quaternion is used. Agreement: |ω_e − ω_q| ≤ ABS + REL·|ω_q|.
OMEGA_AGREE_ABS = 2.0  # rad/s
OMEGA_AGREE_REL = 0.15


def choose_omega(
    omega_e: np.ndarray,
    omega_q: np.ndarray,
    *,
    abs_tol: float = OMEGA_AGREE_ABS,
    rel_tol: float = OMEGA_AGREE_REL,
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the Euler result where it agrees with the quaternion one, else quaternion.

    omega_e, omega_q : (F, 3) rad/s. Returns ω (F, 3) and use_quaternion (F,) bool (also
    True where the Euler result is NaN but the quaternion's is not).
    """
    diff = np.linalg.norm(omega_e - omega_q, axis=1)
    agree = diff <= abs_tol + rel_tol * np.linalg.norm(omega_q, axis=1)
    use_q = ~agree & np.isfinite(omega_q).all(axis=1)
    return np.where(use_q[:, None], omega_q, omega_e), use_q
