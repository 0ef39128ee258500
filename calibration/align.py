"""Changes of lab frame: axis points, gravity, similarity fits, and moving DLTs.

A change of frame is written ``X_new = s · R_new_old @ X_old + t_new_old`` (scale s = 1
for a rigid change). ``R_new_old`` maps old coordinates to new ones; its rows are the new
axes expressed in old coordinates. All functions are pure array → array; lengths are in
the trial's unit and the lab frame they build is right-handed (conventions.md).

Shapes: N points, C cameras, K points down a plumb line, R repeated rows (frames).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .dlt import dlt_from_projection, projection_from_dlt

__all__ = [
    "apply_similarity",
    "compose_similarity",
    "frame_from_axes",
    "frame_from_camera",
    "gravity_down",
    "invert_similarity",
    "rotation_angle_deg",
    "similarity_transform",
    "transform_dlt",
]

# Two directions closer than this (sine of the angle) are treated as parallel.
_PARALLEL_SIN = 1e-6


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"{what}: zero or non-finite vector {v}")
    return v / n


def _point(p: np.ndarray, what: str) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.shape != (3,) or not np.isfinite(p).all():
        raise ValueError(f"{what}: expected one finite 3D point, shape (3,), got {p}")
    return p


def frame_from_axes(
    origin: np.ndarray,
    on_x: np.ndarray,
    on_y: np.ndarray,
    *,
    down: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The lab frame defined by axis points (and gravity), in old coordinates.

    Without gravity: x = unit(X − O), z = unit(x × (Y − O)), y = z × x.
    With gravity (``down``, a direction in old coordinates): z = −unit(down) exactly, x =
    the part of (X − O) perpendicular to z (the +x point projected onto the horizontal
    plane), y = z × x; the +y point then only has to lie on the +y side (it is unused
    otherwise, because gravity already fixes the handedness-relevant axis).

    Parameters
    ----------
    origin, on_x, on_y : shape (3,), old coordinates.
    down : shape (3,), optional; the direction of gravity in old coordinates.

    Returns
    -------
    R_new_old : (3, 3), rows are the new axes in old coordinates (a proper rotation).
    t_new_old : (3,), so that ``X_new = R_new_old @ X_old + t_new_old`` (the origin maps to 0).
    """
    o = _point(origin, "axis origin")
    ex = _point(on_x, "point on +x") - o
    ey = _point(on_y, "point on +y") - o
    if down is None:
        x = _unit(ex, "axis origin to +x point")
        z = np.cross(x, ey)
        if np.linalg.norm(z) < _PARALLEL_SIN * np.linalg.norm(ey):
            raise ValueError("axis points: origin, +x and +y points are collinear")
        z = _unit(z, "x × (Y − O)")
    else:
        z = -_unit(np.asarray(down, dtype=float), "gravity direction")
        x = ex - (ex @ z) * z
        if np.linalg.norm(x) < _PARALLEL_SIN * np.linalg.norm(ex):
            raise ValueError("axis points: the +x point lies straight above or below the origin")
        x = _unit(x, "horizontal part of X − O")
    y = np.cross(z, x)
    if down is not None and ey @ y <= 0:
        # Gravity fixed z, so the +y point is not needed for y; it must still agree, or the
        # axis points are mislabelled (x and y swapped, or a point marked on the wrong side),
        # or the pixels were read in the wrong origin: flipping the image v axis mirrors the
        # reconstruction, which puts +y on the other side.
        raise ValueError(
            "axis points: the +y point lies on the −y side of the frame that +x and gravity "
            "define (are the +x and +y points swapped, or is [cameras] origin wrong?)"
        )
    R_new_old = np.stack([x, y, z])
    return R_new_old, -R_new_old @ o


def frame_from_camera(
    R_cam_old: np.ndarray,
    t_cam_old: np.ndarray,
    *,
    down: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A lab frame at a camera's centre: the camera's own frame, or that frame turned upright.

    Without gravity the new frame is the camera frame (OpenCV: x right, y down in the image,
    z along the optical axis). With gravity, z = −unit(down) exactly and x = the camera's
    x axis (image right) projected onto the horizontal plane, y = z × x — for a level camera
    that is a −90° turn about the camera's x axis, so +y looks along the optical axis.

    Parameters
    ----------
    R_cam_old : (3, 3), old → camera rotation; t_cam_old : (3,), camera = R X_old + t.
    down : shape (3,), optional; the direction of gravity in old coordinates.

    Returns
    -------
    R_new_old, t_new_old as in ``frame_from_axes``.
    """
    R_cam_old = np.asarray(R_cam_old, dtype=float)
    t_cam_old = np.asarray(t_cam_old, dtype=float)
    if down is None:
        return R_cam_old.copy(), t_cam_old.copy()
    centre = -R_cam_old.T @ t_cam_old
    x_cam = R_cam_old[0]  # the camera's x axis in old coordinates
    z = -_unit(np.asarray(down, dtype=float), "gravity direction")
    x = x_cam - (x_cam @ z) * z
    if np.linalg.norm(x) < _PARALLEL_SIN:
        # Camera rolled by 90° (image x vertical): use its optical axis instead.
        z_cam = R_cam_old[2]
        x = z_cam - (z_cam @ z) * z
    x = _unit(x, "horizontal part of the camera's x axis")
    R_new_old = np.stack([x, np.cross(z, x), z])
    return R_new_old, -R_new_old @ centre


def gravity_down(plumb: np.ndarray) -> np.ndarray:
    """Direction of gravity from points down one or more plumb lines.

    Each row is one sighting of a plumb line (top first); rows may be the same line in
    several frames or different lines. Every row is centred on its own mean before one
    total-least-squares (SVD) direction is fitted to all of them, so lines at different
    places share a direction but not a position.

    Parameters
    ----------
    plumb : shape (R, K, 3), K ≥ 2 points per row, NaN rows/points ignored.

    Returns
    -------
    down : shape (3,), unit vector pointing from the top points toward the bottom ones.
    """
    P = np.asarray(plumb, dtype=float)
    if P.ndim == 2:
        P = P[None]
    if P.ndim != 3 or P.shape[-1] != 3 or P.shape[1] < 2:
        raise ValueError(f"plumb points need shape (R, K ≥ 2, 3), got {np.shape(plumb)}")
    ok = np.isfinite(P).all(axis=-1)  # (R, K)
    rows = ok.sum(axis=1) >= 2
    if not rows.any():
        raise ValueError("plumb line: no row has two or more triangulated points")
    P, ok = P[rows], ok[rows]
    n = ok.sum(axis=1)[:, None]  # (R, 1) points per row
    centred = np.where(
        ok[..., None], P - (np.where(ok[..., None], P, 0.0).sum(axis=1) / n)[:, None], 0.0
    )
    _, _, vt = np.linalg.svd(centred.reshape(-1, 3), full_matrices=False)
    d = vt[0]
    # Orient top → bottom: position along d should grow with the point's index in its row.
    k = np.broadcast_to(np.arange(P.shape[1], dtype=float), ok.shape)
    k_centred = np.where(ok, k - np.where(ok, k, 0.0).sum(axis=1, keepdims=True) / n, 0.0)
    if np.sum(k_centred * (centred @ d)) < 0:
        d = -d
    return d


def similarity_transform(
    A: np.ndarray, B: np.ndarray, *, scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity B ≈ s R A + t (Umeyama 1991), points as rows.

    Parameters
    ----------
    A, B : shape (N, 3), N ≥ 3 non-collinear; rows with NaN in either are ignored.
    scale : False fits a rigid transform (s = 1).

    Returns
    -------
    s : float; R : (3, 3) proper rotation; t : (3,).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if A.shape != B.shape or A.ndim != 2 or A.shape[1] != 3:
        raise ValueError(f"need two point sets of the same shape (N, 3), got {A.shape}, {B.shape}")
    ok = np.isfinite(A).all(axis=1) & np.isfinite(B).all(axis=1)
    A, B = A[ok], B[ok]
    if len(A) < 3:
        raise ValueError(f"a similarity needs at least 3 points, got {len(A)}")
    mA, mB = A.mean(axis=0), B.mean(axis=0)
    a, b = A - mA, B - mB
    cov = b.T @ a / len(A)
    U, S, Vt = np.linalg.svd(cov)
    # Reflection guard: flip the weakest axis when U Vᵀ would be improper.
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ np.diag(d) @ Vt
    var_a = np.mean(np.sum(a * a, axis=1))
    s = float(np.sum(S * d) / var_a) if scale else 1.0
    t = mB - s * R @ mA
    return s, R, t


def apply_similarity(X: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """X_new = s R X + t for points X of shape (..., 3)."""
    X = np.asarray(X, dtype=float)
    return s * X @ np.asarray(R, dtype=float).T + np.asarray(t, dtype=float)


def invert_similarity(
    s: float, R: np.ndarray, t: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """Inverse of X_new = s R X + t: X = (1/s) Rᵀ X_new − (1/s) Rᵀ t."""
    R = np.asarray(R, dtype=float)
    return 1.0 / s, R.T, -(R.T @ np.asarray(t, dtype=float)) / s


def compose_similarity(
    first: tuple[float, np.ndarray, np.ndarray], second: tuple[float, np.ndarray, np.ndarray]
) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``second ∘ first`` (apply ``first``, then ``second``)."""
    s1, R1, t1 = first
    s2, R2, t2 = second
    R2 = np.asarray(R2, dtype=float)
    return s2 * s1, R2 @ np.asarray(R1, dtype=float), s2 * R2 @ np.asarray(t1, dtype=float) + t2


def transform_dlt(
    L: np.ndarray, R_new_old: np.ndarray, t_new_old: np.ndarray, s: float = 1.0
) -> np.ndarray:
    """DLT coefficients for the same cameras after a change of lab frame.

    With X_new = s R X_old + t, the moved coefficients satisfy
    ``project(L_new, X_new) == project(L_old, X_old)``: P_new = P_old T⁻¹ with
    T = [[s R, t], [0, 1]], rescaled so that P_new[2, 3] = 1.

    Parameters
    ----------
    L : shape (11,) or (C, 11).
    R_new_old : (3, 3); t_new_old : (3,); s : scale (1 for a rigid change).

    Returns
    -------
    L_new : same shape as L.
    """
    P = projection_from_dlt(L)
    si, Ri, ti = invert_similarity(s, R_new_old, t_new_old)
    T_inv = np.eye(4)
    T_inv[:3, :3] = si * Ri
    T_inv[:3, 3] = ti
    return dlt_from_projection(P @ T_inv)


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle (deg) of the rotation R_a R_bᵀ, the way rotations are compared in tests."""
    M = np.asarray(R_a, dtype=float) @ np.asarray(R_b, dtype=float).T
    return float(np.degrees(Rotation.from_matrix(M).magnitude()))
