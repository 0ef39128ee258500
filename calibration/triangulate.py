"""Linear DLT triangulation, vectorised over any number of points.

For camera c with coefficients L and an (undistorted) observation (u, v), the lab point X
satisfies two linear equations (DLTdv's formulation):

    (L1 − u L9) X + (L2 − u L10) Y + (L3 − u L11) Z = u − L4
    (L5 − v L9) X + (L6 − v L10) Y + (L7 − v L11) Z = v − L8

Stacked over the cameras that see the point (n ≥ 2) and solved in the least-squares sense
through the 3×3 normal equations, batched with ``np.linalg.solve``.

``residual_px`` is DLTdv's residual: sqrt(Σ_c d_c² / (2n − 3)), d_c the reprojection
distance in camera c (px). With n = 2 it is the root of the summed squared distances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dlt import project as project_dlt

__all__ = ["AUTO", "Triangulation", "pixel_noise", "reprojection_distance", "triangulate"]

_BLOCK = 8192  # points per block of the all-camera solve: its temporaries stay in L2 cache


@dataclass(frozen=True)
class Triangulation:
    """Triangulated points. Leading shape (...) is that of the input without (C, 2).

    xyz : (..., 3) lab coordinates, NaN where fewer than 2 cameras see the point.
    residual_px : (...) DLTdv residual, NaN where undefined.
    n_cams : (...) int, cameras used (after any outlier drop).
    dropped : (...) int, index of the camera dropped as an outlier, −1 for none.
    reproj_px : (..., C) reprojection distance per camera used, NaN elsewhere.
    thresholds_px : (C,) px, the scale of each camera's residuals in the outlier check: the
        threshold of the absolute rule, or the estimated pixel noise σ_c of ``"auto"``;
        None without the check.
    """

    xyz: np.ndarray
    residual_px: np.ndarray
    n_cams: np.ndarray
    dropped: np.ndarray
    reproj_px: np.ndarray
    thresholds_px: np.ndarray | None = None

    @property
    def n_dropped(self) -> int:
        return int(np.count_nonzero(self.dropped >= 0))


def _solve(L: np.ndarray, uv: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Least-squares points for uv (N, C, 2) with camera weights w (N, C) in {0, 1}.

    The 3×3 normal equations are accumulated camera by camera on contiguous (N,) arrays
    and solved by the adjugate: for batches of small systems this is several times faster
    than batched LAPACK, and exact to rounding for the well-conditioned systems that real
    camera geometry gives.
    """
    n = np.zeros((6, uv.shape[0]))  # upper triangle: 00 01 02 11 12 22
    r = np.zeros((3, uv.shape[0]))
    pairs = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
    for c in range(L.shape[0]):
        a = L[c]
        wc = np.ascontiguousarray(w[:, c])
        for axis, off in ((0, 0), (1, 4)):
            m = np.ascontiguousarray(uv[:, c, axis])
            row = [(a[off + i] - m * a[8 + i]) * wc for i in range(3)]
            b = m - a[off + 3]
            for k, (i, j) in enumerate(pairs):
                n[k] += row[i] * row[j]
            for i in range(3):
                r[i] += row[i] * b
    a, b, c, d, e, f = n
    # Adjugate of the symmetric matrix [[a b c] [b d e] [c e f]].
    A00 = d * f - e * e
    A01 = c * e - b * f
    A02 = b * e - c * d
    A11 = a * f - c * c
    A12 = b * c - a * e
    A22 = a * d - b * b
    det = a * A00 + b * A01 + c * A02
    # Degenerate geometry (parallel rays, < 2 views) gives a near-singular system: NaN
    # rather than a wild point. det / trace³ stands in for the inverse condition number.
    tr = a + d + f
    ok = (w.sum(axis=1) >= 2) & (np.abs(det) > 1e-14 * tr**3)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(ok, 1.0 / det, np.nan)
        out = np.empty((uv.shape[0], 3))
        out[:, 0] = (A00 * r[0] + A01 * r[1] + A02 * r[2]) * inv
        out[:, 1] = (A01 * r[0] + A11 * r[1] + A12 * r[2]) * inv
        out[:, 2] = (A02 * r[0] + A12 * r[1] + A22 * r[2]) * inv
    return out


def reprojection_distance(L: np.ndarray, X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Distance (px) between DLT projections of X (..., 3) and uv (..., C, 2) → (..., C)."""
    L = np.asarray(L, dtype=float)
    X = np.asarray(X, dtype=float)
    uv = np.asarray(uv, dtype=float)
    lead = X.shape[:-1]
    x, y, z = (np.ascontiguousarray(X[..., i]).ravel() for i in range(3))
    flat = uv.reshape(-1, L.shape[0], 2)
    out = np.empty((x.size, L.shape[0]))
    with np.errstate(divide="ignore", invalid="ignore"):
        for c, a in enumerate(L):
            den = x * a[8] + y * a[9] + z * a[10] + 1.0
            du = (x * a[0] + y * a[1] + z * a[2] + a[3]) / den - flat[:, c, 0]
            dv = (x * a[4] + y * a[5] + z * a[6] + a[7]) / den - flat[:, c, 1]
            out[:, c] = np.sqrt(du * du + dv * dv)
    return out.reshape((*lead, L.shape[0]))


def _residual(d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """DLTdv residual over the cameras with w > 0 of each row of d (N, C) → (N,); NaN with
    < 2 of them or where a used camera's distance is not finite (no point: nothing to
    measure, not a perfect fit). By blocks of rows, as ``_sum_squares``."""
    out = np.empty(d.shape[0])
    for a in range(0, d.shape[0], _BLOCK):
        wb = w[a : a + _BLOCK]
        n = wb.sum(axis=-1)
        ss = _sum_squares(d[a : a + _BLOCK], wb)  # NaN where a used distance is NaN
        with np.errstate(divide="ignore", invalid="ignore"):
            out[a : a + _BLOCK] = np.where(
                (n >= 2) & np.isfinite(ss), np.sqrt(ss / (2 * n - 3)), np.nan
            )
    return out


def _sum_squares(d: np.ndarray, w: np.ndarray, scale: np.ndarray | float = 1.0) -> np.ndarray:
    """Σ_c (d_c / scale_c)² over the views with w > 0 of each row of d (N, C) → (N,), by
    blocks of rows (no (N, C) temporaries: 94 MB each at 100k frames × 39 markers)."""
    out = np.empty(d.shape[0])
    for a in range(0, d.shape[0], _BLOCK):
        z = np.where(w[a : a + _BLOCK] > 0, d[a : a + _BLOCK] / scale, 0.0)
        out[a : a + _BLOCK] = np.einsum("nc,nc->n", z, z)
    return out


# The default ("auto") outlier rule, scale-aware. A view's *deleted residual* e is its
# offset from the projection of the point triangulated without it (cameras ≥ 3): a
# displaced view shows its whole displacement there, whereas the all-camera point absorbs
# part of it. Its covariance under Gaussian pixel noise (σ_c per camera) is
# σ_c² I + J Cov(X₋c) Jᵀ, J the camera's projection Jacobian and Cov(X₋c) the sandwich
# covariance of the linear DLT point from the other views, so m² = eᵀ Cov⁻¹ e is χ²(2)
# whatever the camera's quality and the point's geometry. σ_c is estimated per camera from
# the trial's own points (the median of m² is that of χ²(2)). A view is an outlier when
# m > AUTO_K and |e| > AUTO_FLOOR_PX: P(m > 6) = e^(−18) ≈ 1.5e-8 per clean view, and the
# floor keeps sub-pixel trials from dropping a view for a digitising error.
AUTO = "auto"
AUTO_K = 6.0
AUTO_FLOOR_PX = 5.0
_MEDIAN_CHI2_2 = 2.0 * np.log(2.0)
_SIGMA_SAMPLE = 5_000  # points used to estimate σ_c (evenly spaced)
_SCREEN = 0.6  # margin of the screen on the all-camera residuals (see triangulate)
_CONSISTENT = 3.0  # residual (in σ) under which the views left after a removal agree


_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # upper triangle of a 3×3
_SYM = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])  # (i, j) → index in _PAIRS


def _sym_inverse(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched inverse of symmetric 3×3 matrices given as 6 rows (upper triangle, (6, N)) by
    the adjugate; returns (6, N) and a mask of the well-conditioned ones."""
    a, b, c, d, e, f = n
    adj = np.stack(
        [d * f - e * e, c * e - b * f, b * e - c * d, a * f - c * c, b * c - a * e, a * d - b * b]
    )
    det = a * adj[0] + b * adj[1] + c * adj[2]
    tr = a + d + f
    ok = np.isfinite(det) & (np.abs(det) > 1e-14 * np.abs(tr) ** 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        return adj / np.where(ok, det, np.nan), ok


def _quad(ga: list, s: np.ndarray, gb: list) -> np.ndarray:
    """gaᵀ S gb for 3-vectors ga, gb (lists of (N,) arrays) and S (6, N) symmetric."""
    return sum(ga[i] * s[_SYM[i, j]] * gb[j] for i in range(3) for j in range(3))


def _deleted_residuals(
    L: np.ndarray, clean: np.ndarray | _Cleaned, w: np.ndarray, rows: np.ndarray, sigma: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Deleted residuals of the points ``rows``: |e| (R, C) px and m (R, C), the
    Mahalanobis length of e under pixel noise sigma (C,); NaN where a camera misses the
    point, the point has < 3 views, or the other views give no point.

    The covariance of the point from the other views is the sandwich N⁻¹ S N⁻¹ of the
    linear DLT equations (rows a of camera j: N = Σ aᵀa, S = Σ (σ_j D_j)² aᵀa, D_j the
    point's projective depth, since a·X − b = D_j (u_proj − u)); it reaches the deleted
    camera through its projection Jacobian a_c / D_c. Component arithmetic on (N,) arrays.
    """
    C = L.shape[0]
    e_px = np.full((rows.size, C), np.nan)
    m = np.full((rows.size, C), np.nan)
    for c in range(C):  # a loop over cameras, each vectorised over points
        sub = np.flatnonzero((w[rows, c] > 0) & (w[rows].sum(axis=1) >= 3))
        uv, wc = clean[rows[sub]], w[rows[sub]].copy()
        wc[:, c] = 0.0
        X = _solve(L, uv, wc)
        info = np.zeros((6, sub.size))
        meat = np.zeros((6, sub.size))
        for j in range(C):
            if j == c:
                continue
            scale = (sigma[j] * (X @ L[j, 8:11] + 1.0)) ** 2
            for axis, off in ((0, 0), (1, 4)):
                obs = uv[:, j, axis]
                row = [(L[j, off + i] - obs * L[j, 8 + i]) * wc[:, j] for i in range(3)]
                for k, (i, jj) in enumerate(_PAIRS):
                    t = row[i] * row[jj]
                    info[k] += t
                    meat[k] += t * scale
        inv, ok = _sym_inverse(info)
        with np.errstate(invalid="ignore", divide="ignore"):
            proj = project_dlt(L[c], X)
            den = X @ L[c, 8:11] + 1.0
            # g = N⁻¹ Jᵀ per Jacobian row; then cov_e[a, b] = g_aᵀ S g_b.
            g = []
            for axis, off in ((0, 0), (1, 4)):
                Jrow = [(L[c, off + i] - proj[:, axis] * L[c, 8 + i]) / den for i in range(3)]
                g.append([sum(inv[_SYM[i, k]] * Jrow[k] for k in range(3)) for i in range(3)])

            p = _quad(g[0], meat, g[0]) + sigma[c] ** 2
            q = _quad(g[0], meat, g[1])
            r = _quad(g[1], meat, g[1]) + sigma[c] ** 2
        e = uv[:, c] - proj
        det = p * r - q * q
        ok &= np.isfinite(det) & (det > 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            m2 = (r * e[:, 0] ** 2 - 2 * q * e[:, 0] * e[:, 1] + p * e[:, 1] ** 2) / det
        e_px[sub[ok], c] = np.hypot(e[ok, 0], e[ok, 1])
        m[sub[ok], c] = np.sqrt(m2[ok])
    return e_px, m


def pixel_noise(
    L: np.ndarray, clean: np.ndarray | _Cleaned, w: np.ndarray, iterations: int = 4
) -> np.ndarray:
    """Robust per-camera pixel noise σ_c (C,) px from the points seen by ≥ 3 cameras.

    Fixed point of σ_c ← σ_c · sqrt(median m_c² / median χ²(2)) on up to
    ``_SIGMA_SAMPLE`` evenly spaced points; NaN for a camera without such views.
    """
    C = L.shape[0]
    rows = np.flatnonzero(w.sum(axis=1) >= 3)
    if rows.size > _SIGMA_SAMPLE:
        rows = rows[np.linspace(0, rows.size - 1, _SIGMA_SAMPLE).astype(int)]
    sigma = np.ones(C)
    for _ in range(iterations):
        _, m = _deleted_residuals(L, clean, w, rows, sigma)
        for c in range(C):
            ok = np.isfinite(m[:, c])
            if ok.any():
                sigma[c] *= np.sqrt(np.median(m[ok, c] ** 2) / _MEDIAN_CHI2_2)
            else:
                sigma[c] = np.nan
    return sigma


def _drop_one(
    L: np.ndarray,
    clean: np.ndarray | _Cleaned,
    w: np.ndarray,
    rows: np.ndarray,
    candidates: np.ndarray,
    thr: np.ndarray,
    reference: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For the points ``rows``, the candidate camera (``candidates`` (R, C) bool) whose
    removal leaves the smallest residual, distances in units of each camera's threshold
    ``thr`` (C,). With 3 cameras a view displaced along another camera's epipolar line
    leaves two consistent pairs (residual < ``_CONSISTENT``); where ``reference`` (R, 3)
    gives the point's position from its neighbours in time, the consistent removal whose
    point lies nearest to it wins. Returns that camera (−1: no candidate leaves a point),
    the point (R, 3) and the distances (R, C) without it."""
    C = L.shape[0]
    res = np.full((rows.size, C), np.inf)
    Xs = np.full((rows.size, C, 3), np.nan)
    ds = np.full((rows.size, C, C), np.nan)
    uv = clean[rows]
    for c in range(C):
        wc = w[rows].copy()
        wc[:, c] = 0.0
        Xs[:, c] = _solve(L, uv, wc)
        ds[:, c] = np.where(wc > 0, reprojection_distance(L, Xs[:, c], uv), np.nan)
        rc = _residual(ds[:, c] / thr, wc)
        res[:, c] = np.where(candidates[:, c] & np.isfinite(rc), rc, np.inf)
    best = np.argmin(res, axis=1)
    if reference is not None:
        consistent = res < _CONSISTENT
        ambiguous = (consistent.sum(axis=1) >= 2) & np.isfinite(reference).all(axis=1)
        if ambiguous.any():
            gap = np.linalg.norm(Xs[ambiguous] - reference[ambiguous, None], axis=-1)
            gap[~consistent[ambiguous]] = np.inf
            best[ambiguous] = np.argmin(gap, axis=1)
    r = np.arange(rows.size)
    found = np.isfinite(res[r, best])
    return np.where(found, best, -1), Xs[r, best], ds[r, best]


def _time_reference(X: np.ndarray, lead: tuple[int, ...], rows: np.ndarray) -> np.ndarray:
    """(R, 3) positions of the points ``rows`` from their neighbours along axis 0 of
    ``lead`` (the frames): the mean of the previous and next frames' points (linear in
    time), whichever are finite and not themselves suspect; NaN without either."""
    stride = int(np.prod(lead[1:], dtype=int))
    frame = rows // stride
    suspect = np.zeros(len(X), bool)
    suspect[rows] = True
    acc = np.zeros((rows.size, 3))
    n = np.zeros(rows.size)
    for step, ok in ((-stride, frame > 0), (stride, frame < lead[0] - 1)):
        nb = np.where(ok, rows + step, 0)
        use = ok & ~suspect[nb] & np.isfinite(X[nb]).all(axis=1)
        acc[use] += X[nb[use]]
        n[use] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n[:, None] > 0, acc / n[:, None], np.nan)


class _Cleaned:
    """uv (N, C, 2) with unseen views (w = 0) zeroed, made row by row as indexed: the
    solves need finite numbers, and a zeroed copy of every view would double the input's
    memory (190 MB at 100k frames × 39 markers × 3 cameras)."""

    def __init__(self, uv: np.ndarray, w: np.ndarray) -> None:
        self.uv, self.w = uv, w

    def __getitem__(self, rows) -> np.ndarray:
        return np.where(self.w[rows][..., None] > 0, self.uv[rows], 0.0)


def _solve_all(L: np.ndarray, clean: _Cleaned, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All-camera points (N, 3) and reprojection distances (N, C), NaN where unseen.

    Points are independent: blocks of ``_BLOCK`` keep every temporary in cache (in one
    piece, 3.9 million points took 1.8x the time per point of blocks).
    """
    N = w.shape[0]
    X = np.empty((N, 3))
    d = np.empty((N, L.shape[0]))
    for a in range(0, N, _BLOCK):
        b = min(a + _BLOCK, N)
        uv = clean[a:b]
        X[a:b] = _solve(L, uv, w[a:b])
        d[a:b] = np.where(w[a:b] > 0, reprojection_distance(L, X[a:b], uv), np.nan)
    return X, d


def triangulate(
    L: np.ndarray,
    uv: np.ndarray,
    *,
    outlier_px: float | str | None = None,
    time_axis: int | None = None,
) -> Triangulation:
    """Triangulate points from C DLT cameras.

    Parameters
    ----------
    L : shape (C, 11), DLT coefficients.
    uv : shape (..., C, 2), undistorted pixels in the coefficients' origin; NaN = not seen.
    outlier_px : the outlier rule, for points seen by ≥ 3 cameras; one camera at most is
        dropped per point, the candidate whose removal leaves the smallest residual
        (distances in units of each camera's threshold; a removal that leaves no point
        never wins).
        ``"auto"``: a view is a candidate when its deleted residual (from the point
        triangulated without it) exceeds ``AUTO_K`` standard deviations (Mahalanobis,
        with each camera's pixel noise estimated from these points, ``pixel_noise``) and
        ``AUTO_FLOOR_PX`` pixels.
        A number (px): today's absolute rule: a point whose worst all-camera reprojection
        distance exceeds it has every seen camera as a candidate.
        None: never drop.
    time_axis : 0 when the first axis of uv's leading shape is time (frames of a track):
        with ``"auto"``, the neighbouring frames then settle the 3-camera ambiguity of a
        view displaced along an epipolar line (see ``_drop_one``). None: no such axis.

    Returns
    -------
    Triangulation with leading shape (...).
    """
    L = np.asarray(L, dtype=float)
    uv = np.asarray(uv, dtype=float)
    C = L.shape[0]
    if L.shape != (C, 11) or uv.shape[-2:] != (C, 2):
        raise ValueError(
            f"expected L of shape (C, 11) and uv of shape (..., C, 2); got {L.shape} and {uv.shape}"
        )
    if not (outlier_px is None or outlier_px == AUTO):
        if isinstance(outlier_px, str) or not float(outlier_px) > 0:
            raise ValueError(f"outlier_px must be > 0, {AUTO!r} or None; got {outlier_px!r}")
    lead = uv.shape[:-2]
    flat = uv.reshape(-1, C, 2)
    # Weights in {0, 1}: float32 holds them exactly in half the memory of float64.
    w = np.isfinite(flat).all(axis=-1).astype(np.float32)
    clean = _Cleaned(flat, w)
    X, d = _solve_all(L, clean, w)
    dropped = np.full(flat.shape[0], -1)

    thr = None
    if outlier_px is not None and C >= 3:
        many = w.sum(axis=1) >= 3
        if outlier_px == AUTO:
            sigma = pixel_noise(L, clean, w)
            # Screen: a view's m² is (nearly) the drop in the point's σ-normalised sum of
            # squares when it is left out, so only points whose sum exceeds (a margin
            # under) AUTO_K² can hold an outlier (a few per cent of clean points).
            q = np.nan_to_num(_sum_squares(d, w, np.fmax(np.nan_to_num(sigma), 1e-9)))
            screen = np.flatnonzero(many & ~(q <= (_SCREEN * AUTO_K) ** 2))
            e_px, m = _deleted_residuals(L, clean, w, screen, np.nan_to_num(sigma))
            candidates = np.zeros(w.shape, bool)
            candidates[screen] = (np.nan_to_num(m) > AUTO_K) & (np.nan_to_num(e_px) > AUTO_FLOOR_PX)
            thr = np.where(np.isfinite(sigma), np.fmax(sigma, 1e-9), np.inf)  # units of σ_c
        else:
            thr = np.full(C, float(outlier_px))
            # A non-finite distance (no point from the solve) is beyond any threshold.
            over = (w > 0) & ~(np.where(np.isfinite(d), d, np.inf) <= thr)
            candidates = over.any(axis=1, keepdims=True) & (w > 0)
        rows = np.flatnonzero(many & candidates.any(axis=1))
        if rows.size:
            ref = None
            if outlier_px == AUTO and time_axis is not None and len(lead) >= 1:
                if time_axis != 0:
                    raise ValueError(f"time_axis must be 0 or None, got {time_axis!r}")
                ref = _time_reference(X, lead, rows)
            best_c, best_X, best_d = _drop_one(L, clean, w, rows, candidates[rows], thr, ref)
            take = best_c >= 0
            X[rows[take]] = best_X[take]
            d[rows[take]] = best_d[take]
            w[rows[take], best_c[take]] = 0.0
            dropped[rows[take]] = best_c[take]

    n = w.sum(axis=1).astype(int)
    res = _residual(d, w)
    X[n < 2] = np.nan
    return Triangulation(
        xyz=X.reshape(lead + (3,)),
        residual_px=res.reshape(lead),
        n_cams=n.reshape(lead),
        dropped=dropped.reshape(lead),
        reproj_px=d.reshape(lead + (C,)),
        thresholds_px=thr,
    )
