"""Wing frames and wing angles per frame (thesis §4.1.6, conventions.md "Wing frame W").

Per wing, with its markers in the body frame (right wings reflected y → −y first, see
``mirror``, so that both sides are handled as left wings):

- span: the line through the leading-edge markers (SVD), oriented hinge → tip. A wing given
  with one station only has one leading-edge marker: its span is then hinge → that marker.
- chord at each station: the line through its LE, C and TE markers (SVD), oriented
  LE → TE (any two of the three are enough to draw it).
- first wing frame W1: x₁ = span, z₁ = unit(span × chord), y₁ = z₁ × x₁.
- two-marker layout (large arena): span = hinge → outer marker, chord = the part of
  (inner − hinge) perpendicular to the span; one station, ``span``.
- pitching axis: W = W1 · Rz(η), i.e. x_W = cos η x₁ + sin η y₁, z_W = z₁.
- R_SW = R_BSᵀ R_BW = Rz(φw) · Ry'(θw) · Rx(−ψw) → (stroke, deviation, pitch), then each
  series unwrapped in time (``unwrap``).

A frame where a line cannot be drawn (fewer than two of its markers, or span and chord
parallel) is NaN in every output of that station; nothing is filled in.

Shapes: F frames, M markers of the trial, K markers of one wing, N points of one line.
Rotations (F, 3, 3) with columns the frame's axes in body coordinates. Angles rad.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from .euler import matrix_to_wing_angles
from .strokeplane import stroke_frame

__all__ = [
    "MIRROR",
    "first_wing_frame",
    "lab_to_body",
    "line_directions",
    "mirror",
    "pitching_frame",
    "pose_from_quaternion",
    "two_marker_frame",
    "unwrap",
    "wing_angles",
    "wing_frames",
]

#: Reflection through the body x–z plane (y → −y): right-wing geometry ↔ left-wing geometry.
MIRROR = np.diag([1.0, -1.0, 1.0])

_PARALLEL = 1e-9  # |span × chord| below this (unit vectors): no wing plane → NaN


def pose_from_quaternion(q: np.ndarray) -> np.ndarray:
    """R_LB (F, 3, 3) of scalar-first unit quaternions (F, 4) (body.parquet's qw..qz).

    Rows with NaN give NaN matrices.
    """
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"quaternions need shape (F, 4) scalar first, got {q.shape}")
    ok = np.isfinite(q).all(axis=1) & (np.linalg.norm(np.nan_to_num(q), axis=1) > 0)
    R = np.full((len(q), 3, 3), np.nan)
    if ok.any():
        R[ok] = Rotation.from_quat(q[ok], scalar_first=True).as_matrix()
    return R


def lab_to_body(points: np.ndarray, com: np.ndarray, R_LB: np.ndarray) -> np.ndarray:
    """Lab points (F, M, 3) → body coordinates R_LBᵀ (p − com), (F, M, 3).

    com : (F, 3) centre of mass in the lab; R_LB : (F, 3, 3) body → lab. NaN propagates.
    """
    return np.einsum("fji,fmj->fmi", R_LB, points - com[:, None, :])


def mirror(points: np.ndarray) -> np.ndarray:
    """Reflect (..., 3) points or vectors through the body x–z plane (y → −y)."""
    return np.asarray(points, dtype=float) * np.array([1.0, -1.0, 1.0])


def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _top_eigenvectors(S: np.ndarray, iters: int = 3, tol: float = 1e-12) -> np.ndarray:
    """Unit eigenvector (F, 3) of the largest eigenvalue of symmetric PSD matrices (F, 3, 3).

    The largest right singular vector of centred points X is the top eigenvector of their
    scatter XᵀX. Marker lines are nearly straight (λ2/λ1 ~ (noise / spread)² ≪ 1), so a few
    power iterations from the scatter's largest column converge to rounding; batched
    LAPACK ``eigh`` costs ~2 µs per 3 × 3 matrix, ten times the iterations. Matrices whose
    iterate has not converged (relative residual |S v − λ v| / λ > ``tol``: points not
    on a line, or λ1 ≈ λ2) are solved by ``eigh``, so the result is eigh's everywhere to
    its accuracy (eps · λ1 / (λ1 − λ2)). Zero matrices give an arbitrary unit vector.
    """
    col = np.argmax(np.einsum("fii->fi", S), axis=1)
    v = np.take_along_axis(S, col[:, None, None], axis=2)[..., 0]  # S e_col: in the top space
    with np.errstate(invalid="ignore", divide="ignore"):
        for _ in range(iters):
            v = np.einsum("fij,fj->fi", S, v)
            v /= np.sqrt(np.einsum("fi,fi->f", v, v))[:, None]
        Sv = np.einsum("fij,fj->fi", S, v)
        lam = np.einsum("fi,fi->f", v, Sv)
        Sv -= lam[:, None] * v
        res = np.sqrt(np.einsum("fi,fi->f", Sv, Sv)) / lam
    redo = ~(res <= tol) & np.isfinite(S).all(axis=(1, 2))
    if redo.any():
        v[redo] = np.linalg.eigh(S[redo])[1][:, :, -1]
    return v


def line_directions(points: np.ndarray, order: np.ndarray | None = None) -> np.ndarray:
    """Direction (F, 3) of the least-squares (SVD) line through each frame's points (F, N, 3).

    Points with NaN are left out; frames with fewer than two points give NaN. With
    ``order`` (N,) the direction is signed so that the points' projections increase with
    it (e.g. 0, 1, 2 for LE, C, TE); without it the sign is SVD's.
    """
    p = np.asarray(points, dtype=float)
    ok = np.isfinite(p).all(axis=-1)  # (F, N)
    n = ok.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(ok[..., None], p, 0.0).sum(axis=1) / n[:, None]
    X = np.where(ok[..., None], p - mean[:, None, :], 0.0)
    v = _top_eigenvectors(np.einsum("fni,fnj->fij", X, X))
    if order is not None:
        w = np.asarray(order, dtype=float)
        # The projections' covariance with the order: positive → increasing along v.
        w = np.where(ok, w - (np.where(ok, w, 0.0).sum(axis=1) / np.maximum(n, 1))[:, None], 0.0)
        sign = np.sign(np.einsum("fn,fni,fi->f", w, X, v))
        v = v * np.where(sign == 0, 1.0, sign)[:, None]
    v[n < 2] = np.nan
    return v


def first_wing_frame(span: np.ndarray, chord: np.ndarray) -> np.ndarray:
    """W1 (F, 3, 3): x = span, z = unit(span × chord), y = z × x. span, chord (F, 3).

    Frames where the chord is (nearly) parallel to the span are NaN.
    """
    x = _unit(np.asarray(span, dtype=float))
    chord = np.asarray(chord, dtype=float)
    zc = np.cross(x, chord)
    norm = np.linalg.norm(zc, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = zc / norm
        bad = ~(norm > _PARALLEL * np.linalg.norm(chord, axis=-1, keepdims=True))
    R = np.stack([x, np.cross(z, x), z], axis=-1)
    R[bad[..., 0] | ~np.isfinite(R).all(axis=(-2, -1))] = np.nan
    return R


def two_marker_frame(inner: np.ndarray, outer: np.ndarray, hinge: np.ndarray) -> np.ndarray:
    """W1 (F, 3, 3) of the two-marker layout: span hinge → outer, chord ⊥ from (inner − hinge).

    inner, outer : (F, 3) markers; hinge : (3,). All in (mirrored) body coordinates.
    """
    x = _unit(np.asarray(outer, dtype=float) - hinge)
    d = np.asarray(inner, dtype=float) - hinge
    chord = d - np.sum(d * x, axis=-1, keepdims=True) * x
    return first_wing_frame(x, chord)


def wing_frames(
    markers: np.ndarray,
    hinge: np.ndarray,
    *,
    stations: Mapping[str, tuple[int, int, int]] | None = None,
    span: tuple[int, int] | None = None,
) -> dict[str, np.ndarray]:
    """First wing frames W1 per station of one wing.

    Parameters
    ----------
    markers : (F, K, 3) the wing's markers in body coordinates (a right wing mirrored),
        NaN where missing.
    hinge : (3,) the hinge in the same coordinates.
    stations : station name → column indices (LE, C, TE) into ``markers``; or
    span : (inner, outer) column indices of the two-marker layout (station ``span``).

    Returns
    -------
    station → (F, 3, 3), NaN in frames where the frame cannot be built.
    """
    m = np.asarray(markers, dtype=float)
    if (stations is None) == (span is None):
        raise ValueError("give exactly one of stations (LE, C, TE per station) or span")
    if span is not None:
        return {"span": two_marker_frame(m[:, span[0]], m[:, span[1]], hinge)}
    le = m[:, [ix[0] for ix in stations.values()]]  # (F, S, 3)
    if le.shape[1] >= 2:
        x = line_directions(le)
        ok = np.isfinite(le).all(axis=-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            centroid = np.where(ok, le, 0.0).sum(axis=1) / ok.sum(axis=1)
        sign = np.sign(np.sum((centroid - hinge) * x, axis=-1))
        x = x * np.where(sign == 0, 1.0, sign)[:, None]
    else:  # one station: its leading edge and the hinge fix the span
        x = _unit(le[:, 0] - hinge)
    return {
        st: first_wing_frame(x, line_directions(m[:, list(ix)], order=np.arange(3)))
        for st, ix in stations.items()
    }


def pitching_frame(R_BW1: np.ndarray, eta: float) -> np.ndarray:
    """W = W1 · Rz(η): x_W = cos η x₁ + sin η y₁, z_W = z₁. (…, 3, 3) → (…, 3, 3)."""
    return np.asarray(R_BW1, dtype=float) @ Rotation.from_euler("z", eta).as_matrix()


def wing_angles(R_BW1: np.ndarray, gamma: float, beta: float, eta: float) -> np.ndarray:
    """(stroke φw, deviation θw, pitch ψw) (F, 3), rad, each in its principal range.

    R_BW1 : (F, 3, 3) first wing frames (left-wing coordinates); γ, β, η of the pair, rad.
    R_SW = R_BSᵀ · R_BW1 · Rz(η), decomposed per conventions.md (``matrix_to_wing_angles``).
    """
    R_SW = stroke_frame(gamma, beta).T @ pitching_frame(R_BW1, eta)
    with np.errstate(invalid="ignore"):
        return np.stack(matrix_to_wing_angles(R_SW), axis=-1)


def unwrap(angles: np.ndarray) -> np.ndarray:
    """Unwrap (F, ...) angles (rad) along time, axis 0, across NaN gaps.

    Each series starts at its first finite value as given; every later finite value is
    moved by a multiple of 2π to within π of the previous finite one. NaN stays NaN.
    """
    a = np.asarray(angles, dtype=float)
    flat = a.reshape(len(a), -1)
    ok = np.isfinite(flat)
    idx = np.where(ok, np.arange(len(a))[:, None], -1)
    last = np.maximum.accumulate(idx, axis=0)  # index of the latest finite sample
    first = np.argmax(ok, axis=0)
    last = np.where(last < 0, first[None, :], last)
    filled = np.take_along_axis(flat, last, axis=0)  # gaps carry the last value
    out = np.unwrap(filled, axis=0)
    out[~ok] = np.nan
    return out.reshape(a.shape)
