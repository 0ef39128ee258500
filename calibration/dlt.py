"""The 11-parameter direct linear transform (DLT) and its conversions.

A camera's DLT maps a lab point X = (X, Y, Z) to (undistorted) pixels:

    u = (L1 X + L2 Y + L3 Z + L4) / (L9 X + L10 Y + L11 Z + 1)
    v = (L5 X + L6 Y + L7 Z + L8) / (L9 X + L10 Y + L11 Z + 1)

which is the 3x4 projection matrix P = [[L1 L2 L3 L4], [L5 L6 L7 L8], [L9 L10 L11 1]].
Pixels are in whatever origin the coefficients were made for (see ``flip_v``); all
functions here are origin-agnostic except ``flip_v`` itself.

Shapes: C cameras, N points. Lengths in the trial's unit, pixels in px.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "camera_center",
    "decompose",
    "dlt_from_projection",
    "fit_dlt",
    "flip_v",
    "from_krt",
    "project",
    "projection_from_dlt",
]


def projection_from_dlt(L: np.ndarray) -> np.ndarray:
    """DLT coefficients, shape (..., 11), to projection matrices, shape (..., 3, 4)."""
    L = np.asarray(L, dtype=float)
    if L.shape[-1] != 11:
        raise ValueError(f"DLT coefficients need a last axis of 11, got shape {L.shape}")
    ones = np.ones(L.shape[:-1] + (1,))
    return np.concatenate([L, ones], axis=-1).reshape(L.shape[:-1] + (3, 4))


def dlt_from_projection(P: np.ndarray) -> np.ndarray:
    """Projection matrices, shape (..., 3, 4), to DLT coefficients, shape (..., 11).

    P is scaled so that P[2, 3] = 1; a P with P[2, 3] = 0 (the lab origin on the camera's
    focal plane) has no 11-parameter DLT and raises.
    """
    P = np.asarray(P, dtype=float)
    if P.shape[-2:] != (3, 4):
        raise ValueError(f"projection matrices need shape (..., 3, 4), got {P.shape}")
    p34 = P[..., 2, 3]
    if np.any(np.abs(p34) < 1e-12 * np.abs(P).max()):
        raise ValueError("P[2, 3] is zero: the lab origin lies in the camera's focal plane")
    flat = (P / p34[..., None, None]).reshape(P.shape[:-2] + (12,))
    return flat[..., :11]


def project(L: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Project lab points through DLT cameras.

    Parameters
    ----------
    L : shape (11,) or (C, 11)
    X : shape (..., 3)

    Returns
    -------
    uv : shape (..., 2) for one camera, (..., C, 2) for C cameras; NaN where X is NaN.
    """
    L = np.asarray(L, dtype=float)
    X = np.asarray(X, dtype=float)
    P = projection_from_dlt(L)
    Xh = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], axis=-1)
    if L.ndim == 1:
        h = Xh @ P.T
    else:
        h = np.einsum("cij,...j->...ci", P, Xh)
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[..., :2] / h[..., 2:3]


def _normalizer(pts: np.ndarray) -> np.ndarray:
    """Similarity that moves points to zero mean and RMS distance sqrt(dim) (Hartley)."""
    d = pts.shape[1]
    mean = pts.mean(axis=0)
    scale = np.sqrt(d) / np.sqrt(np.mean(np.sum((pts - mean) ** 2, axis=1)))
    T = np.eye(d + 1)
    T[:d, :d] *= scale
    T[:d, d] = -scale * mean
    return T


def fit_dlt(X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Linear least-squares DLT from N >= 6 control points (known 3D, measured pixels).

    Solved homogeneously on Hartley-normalised coordinates (which keeps the system well
    conditioned for any unit and pixel size), then scaled to the 11-parameter form.
    Rows with NaN in X or uv are ignored.

    Parameters
    ----------
    X : shape (N, 3), lab coordinates
    uv : shape (N, 2), pixels

    Returns
    -------
    L : shape (11,)
    """
    X = np.asarray(X, dtype=float)
    uv = np.asarray(uv, dtype=float)
    ok = np.isfinite(X).all(axis=1) & np.isfinite(uv).all(axis=1)
    X, uv = X[ok], uv[ok]
    if len(X) < 6:
        raise ValueError(f"a DLT needs at least 6 control points, got {len(X)}")
    T3 = _normalizer(X)
    T2 = _normalizer(uv)
    Xn = X @ T3[:3, :3].T + T3[:3, 3]
    un = uv @ T2[:2, :2].T + T2[:2, 2]
    n = len(X)
    Xh = np.column_stack([Xn, np.ones(n)])
    A = np.zeros((2 * n, 12))
    A[0::2, 0:4] = Xh
    A[0::2, 8:12] = -un[:, :1] * Xh
    A[1::2, 4:8] = Xh
    A[1::2, 8:12] = -un[:, 1:2] * Xh
    _, _, vt = np.linalg.svd(A, full_matrices=False)
    Pn = vt[-1].reshape(3, 4)
    P = np.linalg.solve(T2, Pn @ T3)
    return dlt_from_projection(P)


def from_krt(K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """DLT of a pinhole camera x ~ K (R X + t).

    K : shape (..., 3, 3); R : shape (..., 3, 3), lab → camera; t : shape (..., 3).
    Returns L : shape (..., 11).
    """
    K, R, t = (np.asarray(a, dtype=float) for a in (K, R, t))
    Rt = np.concatenate([R, t[..., :, None]], axis=-1)
    return dlt_from_projection(K @ Rt)


def decompose(L: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split one DLT into K (upper triangular, K[2, 2] = 1, positive focal lengths), R and t.

    P ~ K [R | t]. When the pixel axes are left-handed relative to the camera (a bottom-left
    pixel origin gives that), the returned R has det(R) = -1: such a camera is not a proper
    rotation, and callers that need one should ``flip_v`` first.

    Returns
    -------
    K : (3, 3), R : (3, 3) lab → camera, t : (3,) so that camera coordinates are R X + t.
    """
    import scipy.linalg  # here: projecting and triangulating (e.g. dfpipe report) need no scipy

    P = projection_from_dlt(L)
    K, R = scipy.linalg.rq(P[:, :3])
    # RQ is unique up to the signs of K's diagonal; make them positive.
    s = np.diag(np.sign(np.diag(K)))
    K, R = K @ s, s @ R
    # P = K [R | K⁻¹ p4] with K[2, 2] > 0, so a point's depth (R X + t)_z has the sign of
    # the DLT denominator, which is positive in the calibrated volume (P[2, 3] = 1 > 0 at
    # the lab origin): the right sign of P is already chosen.
    t = np.linalg.solve(K, P[:, 3])
    return K / K[2, 2], R, t


def camera_center(L: np.ndarray) -> np.ndarray:
    """Optical centres of DLT cameras: the null vector of P. L : (..., 11) → (..., 3)."""
    P = projection_from_dlt(L)
    M = P[..., :3]
    return -np.linalg.solve(M, P[..., 3][..., None])[..., 0]


def flip_v(L: np.ndarray, height: float | np.ndarray) -> np.ndarray:
    """Convert DLT coefficients between a top-left and a bottom-left pixel origin.

    v_other = H − v (as DLTdv 8's own flip), which is its own inverse. Since
    H − v = ((H L9 − L5) X + (H L10 − L6) Y + (H L11 − L7) Z + (H − L8)) / (L9 X + ... + 1),
    the result is again an 11-parameter DLT.

    L : shape (..., 11); height : scalar or shape (...), image height in px.
    """
    L = np.array(L, dtype=float, copy=True)
    H = np.asarray(height, dtype=float)[..., None]
    out = L.copy()
    out[..., 4:7] = H * L[..., 8:11] - L[..., 4:7]
    out[..., 7:8] = H - L[..., 7:8]
    return out
