"""Calibration of a camera rig from a wand of known length (what easyWand does).

Pixels are top-left (OpenCV) throughout this module: the calling stage converts a
bottom-left trial before and after. Lengths are in the trial's unit (that of the wand).

Method
------
1. *Initial rig.* The camera pair sharing the most wand frames (both ends seen in both)
   gives the first relative pose: essential matrix on normalised points
   (``cv2.findEssentialMat``, RANSAC), ``cv2.recoverPose`` (cheirality), scale from the
   wand length. Without a focal-length guess, a geometric grid of focal lengths (multiples
   of the larger image side) is tried for the pair and the one whose reconstruction gives
   the most constant wand length (the smallest MAD/median of the triangulated lengths) is
   kept: a wrong focal length distorts the reconstruction projectively, which stretches
   the wand differently in different parts of the volume and orientations. Each further
   camera is placed by PnP (``cv2.solvePnPRansac``, then ``cv2.solvePnP`` on the inliers)
   against points triangulated from the cameras already placed or, when too few such
   points exist (sparse recordings see most wand frames in neighbouring pairs only), by
   an essential matrix with the placed camera it shares most frames with. Cameras are
   chained this way; no camera needs to see every frame.
2. *Bundle adjustment* (``scipy.optimize.least_squares``, ``trf``, analytic sparse
   Jacobian (``_Bundle.jacobian``), robust loss, in whitened coordinates: ``_whitening``,
   the Schur complement of the point blocks, makes LSMR's steps cheap) over each
   camera's pose (rotation vector, translation), focal length, principal point (and k1, k2
   with ``distortion="radial2"``), each wand frame as centre + unit direction with the ends
   at ±L/2 — which enforces the wand length exactly and fixes the scale — and the
   background points. Gauge: camera 1 is fixed at the origin with identity rotation
   (6 DOF) and the wand length fixes the scale (1 DOF).
3. *Outlier wand frames*: after a fit, outlier frames (and background points) are dropped
   and the rig refitted, until none is dropped (at most ``max_rejection_rounds``). An
   outlier has an observation farther than ``outlier_px`` from its reprojection or, by
   default, a χ² of its residuals above the level of a 5σ deviation for its degrees of
   freedom, σ the MAD-based scale of the residuals corrected for their leverage.
4. *Lab frame* (``align``): axis points (+ plumb line) define it; without axis points it is
   camera 1's axes (turned so +z is against gravity with a plumb line) with its origin at
   the centre of the wand volume — not at camera 1 itself, whose DLT would not exist there
   (an 11-parameter DLT needs the lab origin off the camera's focal plane).
5. *Export*: an 11-parameter DLT per camera (``dlt.from_krt``) and, with distortion, a
   ``Radial2`` (fx = fy = f); the DLT then maps to undistorted pixels.

Shapes: C cameras, F wand frames, N background points, R rows of axis or plumb points,
K points per plumb row.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse
import scipy.special
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from . import align
from .camera import Camera, Rig
from .distortion import Radial2
from .dlt import from_krt

__all__ = ["WandDataError", "WandOptions", "WandResult", "calibrate_wand"]

# Φ⁻¹(3/4): the MAD of a normal sample is σ times this. statsmodels.robust.scale.mad's
# normalisation, computed by the same special function; statsmodels and scipy.stats are not
# imported for it (together they are ~1 s of start-up, see tests/unit/test_wand_stats.py).
_MAD_NORMAL = float(scipy.special.ndtri(0.75))


def _mad(x: np.ndarray, center: float) -> float:
    """Normalised median absolute deviation about ``center`` (σ for normal data), as
    ``statsmodels.robust.scale.mad(x, center=center)``."""
    return float(np.median(np.abs(np.asarray(x, dtype=float) - center)) / _MAD_NORMAL)


class WandDataError(ValueError):
    """The recording cannot give a calibration (as opposed to a misuse of the function).

    source : which input is at fault, "wand", "axes" or "gravity", so that the caller can
        name its file.
    """

    def __init__(self, source: str, message: str) -> None:
        super().__init__(message)
        self.source = source


@dataclass(frozen=True)
class WandOptions:
    """Settings of the wand calibration (defaults suit 1–2 megapixel high-speed cameras).

    focal_px : initial focal length (px), one for all cameras or one per camera; None →
        searched on a geometric grid (``focal_grid``) for the first pair, and that value is
        the starting guess for the other cameras. The bundle adjustment refines it anyway.
    distortion : "none", "radial2" (OpenCV k1, k2 per camera, fitted with the rest) or
        "radial1" (k1 only, k2 = 0: for narrow lenses, where k2 is not observable and its
        correlation with k1 would blur k1 too).
    outlier_px : reprojection distance (px) above which an observation makes its wand frame
        (or background point) an outlier; None → a per-frame χ² test at the
        ``outlier_sigmas`` level with σ from the MAD of the residuals (at least
        ``sigma_floor_px``), see ``_outliers``.
    outlier_sigmas : the level of that test, in σ of one Gaussian variable (5 → p = 5.7e-7).
    sigma_floor_px : σ is taken as at least this, so rounding in noise-free data is no outlier.
    max_rejection_rounds : fit–reject cycles at most (the last fit is always kept).
    loss, f_scale_px : robust loss of ``least_squares`` and its soft threshold (px).
    fix_principal_point : keep (cx, cy) at the image centre (w/2, h/2) instead of fitting it.
    focal_grid : (lowest, highest, count) multiples of the larger image side to try.
    min_pair_frames : wand frames a camera pair must share to be used for a relative pose.
    min_pnp_points : triangulated points a camera must see to be placed by PnP.
    ransac_px : RANSAC threshold (px) of the essential-matrix and PnP steps.
    max_nfev : function evaluations per bundle-adjustment pass (Jacobians not counted).
    tol : ftol = xtol = gtol of each pass.
    lsmr_tol : atol = btol of the LSMR solves inside each trust-region step. The camera
        block is ill-conditioned (rotation, principal point and focal length nearly trade
        off for narrow lenses); unwhitened, LSMR's default 1e-6 yielded poor steps and the
        fit crawled for hundreds of iterations. The fit is whitened (``_Bundle.solve``), so
        the steps' systems are well conditioned: 1e-8 gives the same fits as 1e-10 (every
        ``workflows/bench_wand.py`` figure to 5 digits, with and without distortion) in
        11–16 % less time.
    """

    focal_px: float | Sequence[float] | None = None
    distortion: str = "none"
    outlier_px: float | None = None
    outlier_sigmas: float = 5.0
    sigma_floor_px: float = 0.1
    max_rejection_rounds: int = 4
    loss: str = "soft_l1"
    f_scale_px: float = 1.0
    fix_principal_point: bool = False
    focal_grid: tuple[float, float, int] = (0.5, 16.0, 21)
    min_pair_frames: int = 8
    min_pnp_points: int = 12
    ransac_px: float = 3.0
    max_nfev: int = 200
    tol: float = 1e-10
    lsmr_tol: float = 1e-8

    def __post_init__(self) -> None:
        if self.distortion not in ("none", "radial1", "radial2"):
            raise ValueError(
                f"distortion must be 'none', 'radial1' or 'radial2', got {self.distortion!r}"
            )
        if self.loss not in ("linear", "soft_l1", "huber", "cauchy", "arctan"):
            raise ValueError(f"unknown loss {self.loss!r}")
        for name in ("f_scale_px", "outlier_sigmas", "ransac_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.outlier_px is not None and not self.outlier_px > 0:
            raise ValueError(f"outlier_px must be > 0 or None, got {self.outlier_px}")
        lo, hi, n = self.focal_grid
        if not (0 < lo <= hi and n >= 1):
            raise ValueError(
                f"focal_grid must be (low > 0, high ≥ low, count ≥ 1), got {self.focal_grid}"
            )


@dataclass(frozen=True)
class WandResult:
    """A wand calibration.

    rig : cameras in top-left pixels, DLT in the final lab frame, Radial2 when modelled.
    reproj_rms_px : (C,) RMS reprojection distance (px) per point observation of each
        camera (wand ends of the frames kept, and background points), measured pixels.
    n_points : (C,) observations behind ``reproj_rms_px``.
    wand_length_mean, wand_length_std : of the wand frames kept, triangulated with the final
        rig from every camera that sees each end (trial units; std with ddof = 1).
    wand_score_pct : 100 · std / mean, as easyWand reports it.
    n_frames_used, n_frames_rejected : wand frames in the final fit / dropped as outliers.
    frame_used : (F,) bool, which wand frames are in the final fit (unusable frames — an
        end seen by < 2 cameras — and outliers are False).
    focal_px, principal_point_px, distortion_k : (C,), (C, 2), (C, 2) fitted intrinsics, and
        ``*_std`` their standard errors from the Gauss–Newton covariance σ̂² (JᵀJ)⁻¹ of the
        final fit (σ̂² = residual sum of squares / degrees of freedom).
    lab_frame : "axes", "axes+gravity", "camera1" or "camera1+gravity".
    warnings : things a person should look at; the fit itself succeeded.
    """

    rig: Rig
    reproj_rms_px: np.ndarray
    n_points: np.ndarray
    wand_length_mean: float
    wand_length_std: float
    wand_score_pct: float
    n_frames_used: int
    n_frames_rejected: int
    lab_frame: str
    warnings: tuple[str, ...]
    frame_used: np.ndarray | None = None  # (F,) bool, wand frames in the final fit
    focal_px: np.ndarray | None = None  # (C,) fitted focal lengths (px)
    principal_point_px: np.ndarray | None = None  # (C, 2) fitted (cx, cy)
    distortion_k: np.ndarray | None = None  # (C, 2) k1, k2 (zeros without distortion)
    focal_std_px: np.ndarray | None = None  # (C,) standard errors of the above
    principal_point_std_px: np.ndarray | None = None  # (C, 2), NaN when fixed
    distortion_k_std: np.ndarray | None = None  # (C, 2), NaN when not modelled


# --------------------------------------------------------------------------------------
# Camera state: plain arrays, camera c maps a point X of the working frame to
# x_cam = R_cam_ref[c] X + t_cam_ref[c], then pixels u = f x (1 + k1 r² + k2 r⁴) + c.
# --------------------------------------------------------------------------------------
@dataclass
class _Cams:
    rvec: np.ndarray  # (C, 3) rotation vectors of R_cam_ref
    t: np.ndarray  # (C, 3)
    f: np.ndarray  # (C,) px
    c: np.ndarray  # (C, 2) px
    k: np.ndarray  # (C, 2)

    @property
    def R(self) -> np.ndarray:
        return Rotation.from_rotvec(self.rvec).as_matrix()

    def P_norm(self) -> np.ndarray:
        """(C, 3, 4) projection matrices [R | t] onto normalised image coordinates."""
        return np.concatenate([self.R, self.t[:, :, None]], axis=2)


def _project(R, t, f, c, k, X, cam):
    """Pixels (n, 2) of points X (n, 3) in cameras ``cam`` (n,) given per-camera arrays."""
    Xc = np.einsum("nij,nj->ni", R[cam], X) + t[cam]
    x = Xc[:, :2] / Xc[:, 2:3]
    r2 = np.sum(x * x, axis=1, keepdims=True)
    kc = k[cam]
    radial = 1.0 + kc[:, :1] * r2 + kc[:, 1:] * r2 * r2
    return f[cam, None] * x * radial + c[cam]


def _normalise(uv: np.ndarray, f: float, c: np.ndarray) -> np.ndarray:
    return (uv - c) / f


def _triangulate_P(P: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Linear triangulation from projection matrices that need not have P[2, 3] = 1.

    P : (C, 3, 4) onto normalised coordinates; x : (N, C, 2) normalised (undistorted)
    coordinates, NaN = not seen. Solves (x P₃ − P₁)·[X, 1] = 0 for the 3 unknowns of X in the
    least-squares sense (batched normal equations). Returns (N, 3), NaN with < 2 views.
    """
    seen = np.isfinite(x).all(axis=-1)  # (N, C)
    xz = np.where(seen[..., None], x, 0.0)
    A_u = xz[..., 0, None] * P[None, :, 2, :] - P[None, :, 0, :]  # (N, C, 4)
    A_v = xz[..., 1, None] * P[None, :, 2, :] - P[None, :, 1, :]
    A = np.concatenate([A_u, A_v], axis=1) * np.concatenate([seen, seen], axis=1)[..., None]
    M, b = A[..., :3], -A[..., 3]
    n = np.einsum("nki,nkj->nij", M, M)
    r = np.einsum("nki,nk->ni", M, b)
    # Parallel rays (or < 2 views) leave a singular system: NaN, not a wild point.
    # det / trace³ stands in for the inverse condition number.
    det = np.linalg.det(n)
    ok = (seen.sum(axis=1) >= 2) & (np.abs(det) > 1e-14 * np.trace(n, axis1=1, axis2=2) ** 3)
    X = np.full((len(x), 3), np.nan)
    if ok.any():
        X[ok] = np.linalg.solve(n[ok], r[ok][..., None])[..., 0]
    return X


def _pixels_to_normalised(uv: np.ndarray, cams: _Cams) -> np.ndarray:
    """Measured pixels (..., C, 2) → undistorted normalised coordinates (..., C, 2)."""
    out = np.empty_like(uv, dtype=float)
    for ci in range(cams.f.size):  # cameras, not frames
        p = uv[..., ci, :]
        if np.any(cams.k[ci] != 0):
            model = Radial2(cams.f[ci], cams.f[ci], *cams.c[ci], *cams.k[ci])
            p = model.undistort(p)
        out[..., ci, :] = _normalise(p, cams.f[ci], cams.c[ci])
    return out


def _triangulate(uv: np.ndarray, cams: _Cams, which: np.ndarray | None = None) -> np.ndarray:
    """Measured pixels (N, C, 2) → points (N, 3) in the working frame (``which`` cameras)."""
    x = _pixels_to_normalised(uv, cams)
    if which is not None:
        x = np.where(np.isin(np.arange(cams.f.size), which)[None, :, None], x, np.nan)
    return _triangulate_P(cams.P_norm(), x)


# --------------------------------------------------------------------------------------
# Initial estimate
# --------------------------------------------------------------------------------------
def _pair_pose(
    uv_a: np.ndarray,
    uv_b: np.ndarray,
    f_a: float,
    f_b: float,
    c_a: np.ndarray,
    c_b: np.ndarray,
    length: float,
    ransac_px: float,
):
    """Relative pose of camera b to camera a from wand frames both see entirely.

    uv_a, uv_b : (M, 2, 2) pixels of the two ends. Returns (score, R_b_a, t_b_a, inlier
    frames) with t scaled to trial units by the wand length, or None when the geometry
    fails; the score is the MAD/median of the triangulated wand lengths (0 = perfect).
    """
    xa = _normalise(uv_a, f_a, c_a).reshape(-1, 2)
    xb = _normalise(uv_b, f_b, c_b).reshape(-1, 2)
    thr = ransac_px / np.sqrt(f_a * f_b)
    E, mask = cv2.findEssentialMat(xa, xb, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=thr)
    if E is None or E.shape[0] < 3:
        return None
    _, R, t, mask2 = cv2.recoverPose(E[:3], xa, xb, np.eye(3), mask=mask.copy())
    inl = (mask2.ravel() > 0).reshape(-1, 2).all(axis=1)
    if inl.sum() < max(5, 0.5 * len(inl)):
        return None
    P = np.stack([np.eye(3, 4), np.concatenate([R, t.reshape(3, 1)], axis=1)])
    x = np.stack([xa, xb], axis=1)  # (2M, 2, 2)
    X = _triangulate_P(P, x).reshape(-1, 2, 3)
    lengths = np.linalg.norm(X[:, 0] - X[:, 1], axis=1)[inl]
    med = np.median(lengths)
    if not med > 0:
        return None
    score = _mad(lengths, med) / float(med)
    return score, R, t.ravel() * (length / med), inl


def _search_focal(uv_a, uv_b, fa, fb, c_a, c_b, length, grid, opts):
    """Best (score, f_a, f_b, R, t, inliers) over the focal grid for the unknown focal(s)."""
    best = None
    for g in grid:
        f1 = g if fa is None else fa
        f2 = g if fb is None else fb
        res = _pair_pose(uv_a, uv_b, f1, f2, c_a, c_b, length, opts.ransac_px)
        if res is not None and (best is None or res[0] < best[0]):
            best = (res[0], f1, f2, *res[1:])
        if fa is not None and fb is not None:
            break
    return best


def _initial_rig(
    uv: np.ndarray,
    n_wand: int,
    f_guess: np.ndarray,
    centres: np.ndarray,
    image_sizes: np.ndarray,
    length: float,
    opts: WandOptions,
    say: Callable[[str], None],
) -> tuple[_Cams, list[str]]:
    """Place every camera in the frame of the first pair's first camera.

    uv : (P, C, 2) measured pixels of all points (wand ends first: point 2j + e is end e of
    wand frame j < n_wand; then background points); f_guess : (C,) px or NaN (unknown).
    """
    C = uv.shape[1]
    notes: list[str] = []
    seen = np.isfinite(uv).all(axis=-1)  # (P, C)
    wand_seen = seen[: 2 * n_wand].reshape(n_wand, 2, C).all(axis=1)  # (Fw, C) both ends
    shared = np.einsum("fa,fb->ab", wand_seen.astype(int), wand_seen.astype(int))
    np.fill_diagonal(shared, 0)
    a, b = np.unravel_index(np.argmax(shared), shared.shape)
    if shared[a, b] < opts.min_pair_frames:
        raise WandDataError(
            "wand",
            f"no camera pair shares at least {opts.min_pair_frames} wand frames with both ends "
            f"seen in both cameras (best: cameras {a + 1} and {b + 1} with {shared[a, b]})",
        )
    side = image_sizes.max(axis=1).astype(float)
    lo, hi, n = opts.focal_grid
    frames = np.flatnonzero(wand_seen[:, a] & wand_seen[:, b])
    ends = uv[: 2 * n_wand].reshape(n_wand, 2, C, 2)[frames]
    fa = None if np.isnan(f_guess[a]) else f_guess[a]
    fb = None if np.isnan(f_guess[b]) else f_guess[b]
    grid = np.sqrt(side[a] * side[b]) * np.geomspace(lo, hi, n)
    say(f"initial pair: cameras {a + 1} and {b + 1} ({len(frames)} shared wand frames)")
    best = _search_focal(
        ends[:, :, a], ends[:, :, b], fa, fb, centres[a], centres[b], length, grid, opts
    )
    if best is None:
        raise WandDataError(
            "wand",
            f"cameras {a + 1} and {b + 1}: no consistent relative pose from their "
            f"{len(frames)} shared wand frames (is each end the same point in both?)",
        )
    _, f1, f2, R, t, _ = best
    if (fa is None or fb is None) and n > 1 and f1 in (grid[0], grid[-1]):
        notes.append(
            f"focal search for cameras {a + 1}, {b + 1} ended at the edge of its grid "
            f"({f1:.0f} px); give WandOptions(focal_px=…) if the calibration looks wrong"
        )
    f = f_guess.copy()
    f[a], f[b] = f1, f2
    # Cameras without a guess start from the first pair's focal lengths.
    f[np.isnan(f)] = np.sqrt(f1 * f2)
    rvec = np.zeros((C, 3))
    tvec = np.zeros((C, 3))
    placed = np.zeros(C, dtype=bool)
    placed[[a, b]] = True
    rvec[b] = Rotation.from_matrix(R).as_rotvec()
    tvec[b] = t
    cams = _Cams(rvec, tvec, f, centres.copy(), np.zeros((C, 2)))

    while not placed.all():
        X = _triangulate(uv, cams, np.flatnonzero(placed))
        have = np.isfinite(X).all(axis=1)
        counts = np.where(placed, -1, (have[:, None] & seen).sum(axis=0))
        k = int(np.argmax(counts))
        pose = None
        if counts[k] >= opts.min_pnp_points:
            pose = _pnp(X[have & seen[:, k]], uv[have & seen[:, k], k], cams, k, opts)
            if pose is not None:
                say(f"camera {k + 1}: placed by PnP on {counts[k]} points")
        if pose is None:
            # Chain through the placed camera this one shares most complete frames with.
            pair = np.where(placed[:, None] & ~placed[None, :], shared, -1)
            j, k = np.unravel_index(np.argmax(pair), pair.shape)
            if pair[j, k] < opts.min_pair_frames:
                lonely = ", ".join(str(i + 1) for i in np.flatnonzero(~placed))
                raise WandDataError(
                    "wand",
                    f"camera(s) {lonely} share fewer than {opts.min_pair_frames} wand frames "
                    f"(both ends seen) with the cameras already placed, and see fewer than "
                    f"{opts.min_pnp_points} points those cameras triangulate",
                )
            fr = np.flatnonzero(wand_seen[:, j] & wand_seen[:, k])
            e = uv[: 2 * n_wand].reshape(n_wand, 2, C, 2)[fr]
            fk = None if np.isnan(f_guess[k]) else f_guess[k]
            got = _search_focal(
                e[:, :, j], e[:, :, k], cams.f[j], fk, cams.c[j], cams.c[k], length, grid, opts
            )
            if got is None:
                raise WandDataError(
                    "wand",
                    f"cameras {j + 1} and {k + 1}: no consistent relative pose from their "
                    f"{len(fr)} shared wand frames",
                )
            _, _, fk_best, R_kj, t_kj, _ = got
            R_j = Rotation.from_rotvec(cams.rvec[j]).as_matrix()
            # x_k = R_kj x_j + t_kj and x_j = R_j X + t_j.
            pose = (Rotation.from_matrix(R_kj @ R_j).as_rotvec(), R_kj @ cams.t[j] + t_kj, fk_best)
            say(f"camera {k + 1}: placed from {len(fr)} wand frames shared with camera {j + 1}")
        cams.rvec[k], cams.t[k], cams.f[k] = pose
        placed[k] = True
    return cams, notes


def _pnp(X: np.ndarray, uv: np.ndarray, cams: _Cams, k: int, opts: WandOptions):
    """Pose (rvec, t, f) of camera k from 3D–2D pairs, or None when PnP fails."""
    K = np.array([[cams.f[k], 0, cams.c[k, 0]], [0, cams.f[k], cams.c[k, 1]], [0, 0, 1.0]])
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        X, uv, K, None, reprojectionError=2 * opts.ransac_px, confidence=0.999,
        iterationsCount=2000, flags=cv2.SOLVEPNP_EPNP,
    )  # fmt: skip
    if not ok or inl is None or len(inl) < opts.min_pnp_points:
        return None
    inl = inl.ravel()
    ok, rvec, tvec = cv2.solvePnP(
        X[inl], uv[inl], K, None, rvec=rvec, tvec=tvec, useExtrinsicGuess=True,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )  # fmt: skip
    if not ok:
        return None
    return rvec.ravel(), tvec.ravel(), cams.f[k]


# --------------------------------------------------------------------------------------
# Bundle adjustment
# --------------------------------------------------------------------------------------
@dataclass
class _Obs:
    """Point observations: point index (into wand ends 2j + e, then background), camera,
    measured pixels. n observations."""

    point: np.ndarray  # (n,)
    cam: np.ndarray  # (n,)
    uv: np.ndarray  # (n, 2)


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3, 3) cross-product matrices [v]× of v (n, 3)."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def _right_jacobian(phi: np.ndarray) -> np.ndarray:
    """(n, 3, 3) right Jacobians of SO(3) at rotation vectors phi (n, 3):
    R(φ + δ) ≈ R(φ) exp([J_r δ]×)."""
    th = np.linalg.norm(phi, axis=1)[:, None, None]
    K = _skew(phi)
    small = th < 1e-6
    t = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1 - np.cos(t)) / t**2)  # series: 1/2 − θ²/24
    b = np.where(small, 1.0 / 6.0, (t - np.sin(t)) / t**3)  # series: 1/6 − θ²/120
    return np.eye(3) - a * K + b * (K @ K)


def _tangent_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (Fw, 3) completing the directions d (Fw, 3) to orthonormal bases."""
    helper = np.where(np.abs(d[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(d, e1)


class _Bundle:
    """Parameter layout, residuals and Jacobian structure of one adjustment.

    x = [poses of cameras 2…C (rvec, t) | intrinsics of every camera (f, [cx, cy],
    [k1, k2]) | wand frames (centre, a, b) | background points (X)]. A wand frame's
    direction is unit(d0 + a e1 + b e2) about its starting direction d0 (tangent-plane
    chart: no pole in the working range), its ends centre ± L/2 · direction.
    """

    def __init__(self, cams: _Cams, centre, direction, bg, obs: _Obs, length, opts):
        self.C = cams.f.size
        self.n_wand = len(centre)
        self.n_bg = len(bg)
        self.obs = obs
        self.half = 0.5 * length
        self.fit_pp = not opts.fix_principal_point
        self.n_k = {"none": 0, "radial1": 1, "radial2": 2}[opts.distortion]
        self.fit_k = self.n_k > 0
        self.c_fixed = cams.c.copy()
        self.n_int = 1 + 2 * self.fit_pp + self.n_k
        self.d0 = direction / np.linalg.norm(direction, axis=1, keepdims=True)
        self.e1, self.e2 = _tangent_basis(self.d0)
        self.off_int = 6 * (self.C - 1)
        self.off_fr = self.off_int + self.n_int * self.C
        self.off_bg = self.off_fr + 5 * self.n_wand
        self.size = self.off_bg + 3 * self.n_bg
        intr = [cams.f[:, None]]
        if self.fit_pp:
            intr.append(cams.c)
        if self.fit_k:
            intr.append(cams.k[:, : self.n_k])
        self.x0 = np.concatenate(
            [
                np.column_stack([cams.rvec[1:], cams.t[1:]]).ravel(),
                np.concatenate(intr, axis=1).ravel(),
                np.column_stack([centre, np.zeros((self.n_wand, 2))]).ravel(),
                np.asarray(bg, dtype=float).ravel(),
            ]
        )

    def unpack(self, x):
        C = self.C
        pose = np.vstack([np.zeros((1, 6)), x[: self.off_int].reshape(C - 1, 6)])
        intr = x[self.off_int : self.off_fr].reshape(C, self.n_int)
        f = intr[:, 0]
        c = intr[:, 1:3] if self.fit_pp else self.c_fixed
        k = np.zeros((C, 2))
        k[:, : self.n_k] = intr[:, self.n_int - self.n_k :]
        cams = _Cams(pose[:, :3].copy(), pose[:, 3:].copy(), f.copy(), c.copy(), k.copy())
        fr = x[self.off_fr : self.off_bg].reshape(self.n_wand, 5)
        d = self.d0 + fr[:, 3:4] * self.e1 + fr[:, 4:5] * self.e2
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        centre = fr[:, :3]
        bg = x[self.off_bg :].reshape(self.n_bg, 3)
        return cams, centre, d, bg

    def points(self, centre, d, bg):
        ends = np.stack([centre - self.half * d, centre + self.half * d], axis=1)
        return np.vstack([ends.reshape(-1, 3), bg])

    def predict(self, x):
        cams, centre, d, bg = self.unpack(x)
        X = self.points(centre, d, bg)[self.obs.point]
        return _project(cams.R, cams.t, cams.f, cams.c, cams.k, X, self.obs.cam)

    def residuals(self, x):
        return (self.predict(x) - self.obs.uv).ravel()

    @functools.cached_property
    def _blocks(self) -> list[tuple[np.ndarray, np.ndarray, int]]:
        """(observations, first column, width) of each block of parameters a residual
        depends on: pose (cameras 2…), intrinsics, wand frame, background point."""
        n = len(self.obs.cam)
        cam, pt = self.obs.cam, self.obs.point
        moved = np.flatnonzero(cam > 0)
        wand = np.flatnonzero(pt < 2 * self.n_wand)
        bgo = np.flatnonzero(pt >= 2 * self.n_wand)
        return [
            (moved, 6 * (cam[moved] - 1), 6),
            (np.arange(n), self.off_int + self.n_int * cam, self.n_int),
            (wand, self.off_fr + 5 * (pt[wand] // 2), 5),
            (bgo, self.off_bg + 3 * (pt[bgo] - 2 * self.n_wand), 3),
        ]

    @functools.cached_property
    def _pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of every block entry, in the order ``_sparse`` takes its values
        (fixed for the adjustment: built once, not per Jacobian)."""
        rows, cols = [], []
        for i, start, width in self._blocks:
            c = start[:, None] + np.arange(width)  # (n_b, width)
            rows.append(np.repeat(2 * i[:, None] + np.arange(2), width, axis=1).ravel())
            cols.append(np.repeat(c[:, None, :], 2, axis=1).ravel())
        return np.concatenate(rows), np.concatenate(cols)

    def _sparse(self, values: list[np.ndarray]) -> scipy.sparse.csr_matrix:
        """The (2n, size) matrix with the blocks' entries: values[b] (n_b, 2, width_b)."""
        data = [
            np.broadcast_to(v, (len(i), 2, width)).ravel()
            for (i, _, width), v in zip(self._blocks, values, strict=True)
        ]
        return scipy.sparse.csr_matrix(
            (np.concatenate(data), self._pattern), shape=(2 * len(self.obs.cam), self.size)
        )

    def sparsity(self) -> scipy.sparse.csr_matrix:
        """Which parameters each residual (2 per observation: u, v) depends on."""
        return self._sparse([np.ones((1, 2, w)) for _, _, w in self._blocks])

    def jacobian(self, x) -> scipy.sparse.csr_matrix:
        """d residuals / d x (2n, size), analytic: the chain through ``_project``.

        Per observation of point X in camera (R, t, f, c, k): Xc = R X + t, x = Xc[:2]/Xc[2],
        uv = f x (1 + k1 r² + k2 r⁴) + c. The rotation-vector derivative is
        d(R X)/dφ = −R [X]× J_r(φ), J_r the right Jacobian of SO(3).
        """
        cams, centre, d, bg = self.unpack(x)
        cam, pt = self.obs.cam, self.obs.point
        R = cams.R
        X = self.points(centre, d, bg)[pt]  # (n, 3)
        RX = np.einsum("nij,nj->ni", R[cam], X)
        Xc = RX + cams.t[cam]
        z = Xc[:, 2]
        xn = Xc[:, :2] / z[:, None]
        r2 = np.sum(xn * xn, axis=1)
        k1, k2 = cams.k[cam, 0], cams.k[cam, 1]
        rad = 1.0 + k1 * r2 + k2 * r2 * r2
        f = cams.f[cam]
        # d uv / d xn (n, 2, 2) and d xn / d Xc (n, 2, 3) → A = d uv / d Xc = d uv / d t
        D = (f * rad)[:, None, None] * np.eye(2) + (2 * f * (k1 + 2 * k2 * r2))[:, None, None] * (
            xn[:, :, None] * xn[:, None, :]
        )
        P = np.zeros((len(z), 2, 3))
        P[:, 0, 0] = P[:, 1, 1] = 1.0 / z
        P[:, :, 2] = -xn / z[:, None]
        A = D @ P
        B = A @ R[cam]  # d uv / d X
        blocks = self._blocks
        # pose of cameras 2…: [d/dφ | d/dt]
        mv = blocks[0][0]
        Jr = _right_jacobian(cams.rvec[cam[mv]])
        dphi = -(B[mv] @ _skew(X[mv])) @ Jr  # A R [X]x: A (−R [X]× J_r)
        pose = np.concatenate([dphi, A[mv]], axis=2)
        intr = [(xn * rad[:, None])[:, :, None]]  # d / d f
        if self.fit_pp:
            intr.append(np.broadcast_to(np.eye(2), (len(z), 2, 2)))
        if self.n_k:
            intr.append((f[:, None] * xn * r2[:, None])[:, :, None])
        if self.n_k == 2:
            intr.append((f[:, None] * xn * (r2 * r2)[:, None])[:, :, None])
        intr = np.concatenate(intr, axis=2)
        # wand frame: X = centre ± L/2 · unit(d0 + a e1 + b e2)
        wd = blocks[2][0]
        j = pt[wd] // 2
        sign = np.where(pt[wd] % 2 == 1, 1.0, -1.0)
        ab = self.fr_ab(x)[j]
        v = self.d0[j] + ab[:, :1] * self.e1[j] + ab[:, 1:] * self.e2[j]
        dn = d[j]
        proj = (np.eye(3) - dn[:, :, None] * dn[:, None, :]) / np.linalg.norm(v, axis=1)[
            :, None, None
        ]
        s = (sign * self.half)[:, None, None]
        dX = s * (proj @ np.stack([self.e1[j], self.e2[j]], axis=2))  # (m, 3, 2)
        frame = np.concatenate([B[wd], B[wd] @ dX], axis=2)
        return self._sparse([pose, intr, frame, B[blocks[3][0]]])

    def fr_ab(self, x) -> np.ndarray:
        """(n_wand, 2) tangent-plane coordinates (a, b) of the wand directions in x."""
        return x[self.off_fr : self.off_bg].reshape(self.n_wand, 5)[:, 3:]

    def solve(self, opts: WandOptions, f_scale: float):
        """The bundle adjustment from x0 → least_squares' result, in x (``jac`` included).

        least_squares runs in whitened coordinates z, x = x_k + T_k z with T_kᵀ JᵀJ T_k = I
        at x_k (``_whitening``): its LSMR steps then see a Jacobian near orthonormal instead
        of the ill-conditioned camera block (rotation, principal point and focal length
        nearly trade off for narrow lenses), and take 15–40 iterations instead of 100–200
        (the standard synthetic trials' wands: 730–830 LSMR iterations in all, from
        5,500–5,900). The cost and its minimum are those of x. Far from the minimum (the
        initial rig's focal lengths come from a coarse grid) the Jacobian changes a lot,
        and the whitening with it: so short fits of ``_WHITENED_NFEV`` evaluations, each
        whitened afresh where the last one stopped, until one converges or ``max_nfev`` is
        spent. least_squares starts its trust region at |z0|, so each fit starts at a z0 of
        the length the previous fit moved.
        """
        x, radius = self.x0, 1.0
        nfev, budget = 0, opts.max_nfev
        while True:
            J0 = self.jacobian(x)
            T, T_inv = _whitening(J0, self)
            z0 = np.zeros(self.size)
            z0[0] = radius

            def to_x(z, x=x, T=T, z0=z0):
                return x + T @ (z - z0)

            def jac(z, T=T, z0=z0, J0=J0):
                # least_squares starts at z0, i.e. at x, whose Jacobian is already known
                return (J0 if np.array_equal(z, z0) else self.jacobian(to_x(z))) @ T

            res = least_squares(
                lambda z: self.residuals(to_x(z)),
                z0,
                jac=jac,
                method="trf",
                loss=opts.loss,
                f_scale=f_scale,
                ftol=opts.tol,
                xtol=opts.tol,
                gtol=opts.tol,
                max_nfev=min(_WHITENED_NFEV, budget - nfev),
                tr_options={"atol": opts.lsmr_tol, "btol": opts.lsmr_tol},
            )
            nfev += res.nfev
            radius = max(float(np.linalg.norm(res.x - z0)), 1e-6)
            x = to_x(res.x)
            if res.status != 0 or nfev >= budget:
                break
        res.x = x
        res.nfev = nfev
        res.jac = scipy.sparse.csr_matrix(res.jac) @ T_inv
        return res


# Function evaluations of one whitened fit before T is computed again (see _Bundle.solve).
_WHITENED_NFEV = 6


def _whitening(J: scipy.sparse.csr_matrix, bundle: _Bundle):
    """(T, T⁻¹), sparse (size, size), with Tᵀ (JᵀJ) T = I: a change of variables x = T z.

    With the camera block c (the first ``off_fr`` parameters) and the point block p
    (5 per wand frame, 3 per background point; block diagonal in JᵀJ, D = L Lᵀ by blocks),
    Y = L⁻¹ Bᵀ (B = Jcᵀ Jp, A = Jcᵀ Jc) and the Schur complement S = A − Yᵀ Y = V Λ Vᵀ:
    x_c = V Λ^-½ z_c and x_p = L⁻ᵀ (z_p − Y x_c), so that xᵀ JᵀJ x = |z|². Eigenvalues of S
    are floored at 1e-12 of the largest (a camera parameter the wand leaves unobserved keeps
    a finite scale).
    """
    nc = bundle.off_fr
    Jc = J[:, :nc].toarray()
    Jp = scipy.sparse.csc_matrix(J[:, nc:])
    blocks = _point_blocks(Jp, bundle)
    L_blocks = []
    for D in blocks.values:
        # A tiny ridge keeps a barely observed frame direction factorable.
        ridge = 1e-12 * np.trace(D, axis1=1, axis2=2)[:, None, None] * np.eye(D.shape[1])
        L_blocks.append(np.linalg.cholesky(D + ridge))
    Lt = blocks.matrix([np.swapaxes(L, 1, 2) for L in L_blocks])  # Lᵀ
    Lt_inv = blocks.matrix([np.linalg.inv(np.swapaxes(L, 1, 2)) for L in L_blocks])  # L⁻ᵀ
    L_inv = Lt_inv.T.tocsr()
    Bt = np.asarray(Jp.T @ Jc)  # (n, nc)
    Y = np.asarray(L_inv @ Bt)
    # S = A − YᵀY, taken as |Jc − Jp D⁻¹ B|² (Jc with each point's part projected out) to
    # avoid the cancellation of the difference when S is ill-conditioned.
    Jc_free = Jc - np.asarray(Jp @ (Lt_inv @ Y))
    S = Jc_free.T @ Jc_free
    w, V = np.linalg.eigh(0.5 * (S + S.T))
    w = np.maximum(w, 1e-12 * max(float(w[-1]), np.finfo(float).tiny))
    Tc = V / np.sqrt(w)
    Tc_inv = (V * np.sqrt(w)).T
    coupling = -np.asarray(Lt_inv @ (Y @ Tc))  # x_p from z_c
    T = scipy.sparse.bmat(
        [[scipy.sparse.csr_matrix(Tc), None], [scipy.sparse.csr_matrix(coupling), Lt_inv]],
        format="csr",
    )
    T_inv = scipy.sparse.bmat(
        [[scipy.sparse.csr_matrix(Tc_inv), None], [scipy.sparse.csr_matrix(Y), Lt]],
        format="csr",
    )
    return T, T_inv


# --------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------
def _check_uv(name: str, a, ndim_pre: int, C: int | None, shape_txt: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != ndim_pre + 2 or a.shape[-1] != 2 or (C is not None and a.shape[-2] != C):
        raise ValueError(f"{name} must have shape {shape_txt}, got {a.shape}")
    return a


def calibrate_wand(
    wand_uv,
    wand_length: float,
    image_sizes,
    *,
    axes_uv=None,
    gravity_uv=None,
    background_uv=None,
    options: WandOptions | None = None,
    progress: Callable[[str], None] | None = None,
    camera_names: Sequence[str] | None = None,
) -> WandResult:
    """Calibrate C cameras from a wand of known length (top-left pixels).

    Parameters
    ----------
    wand_uv : (F, 2, C, 2) pixels of the wand's two ends per frame; NaN = not seen.
    wand_length : distance between the ends, trial units (> 0).
    image_sizes : C × (width, height) px.
    axes_uv : (R, 3, C, 2) origin, a point on +x, a point on +y (triangulated per row,
        averaged over rows); optional.
    gravity_uv : (R, K, C, 2), K ≥ 2 points down a plumb line, top first; optional.
    background_uv : (N, C, 2) static points of unknown position (≥ 2 cameras each); extra
        constraints for the fit; optional.
    options : WandOptions.
    progress : called with short messages during the work.
    camera_names : names for the rig (default cam1…camC).

    Returns
    -------
    WandResult. Raises ValueError for input that cannot give a calibration.
    """
    opts = options if options is not None else WandOptions()
    say = progress if progress is not None else (lambda msg: None)
    warnings: list[str] = []

    wand_uv = _check_uv("wand_uv", wand_uv, 2, None, "(F, 2, C, 2)")
    if wand_uv.shape[1] != 2:
        raise ValueError(f"wand_uv must have shape (F, 2, C, 2) (two ends), got {wand_uv.shape}")
    F, _, C, _ = wand_uv.shape
    if C < 2:
        raise ValueError(f"a wand calibration needs at least 2 cameras, got {C}")
    sizes = np.asarray(image_sizes, dtype=float)
    if sizes.shape != (C, 2) or not (np.isfinite(sizes).all() and (sizes > 0).all()):
        raise ValueError(
            f"image_sizes must be {C} × (width, height) > 0, got {np.shape(image_sizes)}"
        )
    length = float(wand_length)
    if not (np.isfinite(length) and length > 0):
        raise ValueError(f"wand_length must be a positive length, got {wand_length}")
    names = list(camera_names) if camera_names is not None else [f"cam{i + 1}" for i in range(C)]
    if len(names) != C:
        raise ValueError(f"camera_names must name {C} cameras, got {len(names)}")
    f_guess = np.full(C, np.nan)
    if opts.focal_px is not None:
        f_guess[:] = np.broadcast_to(np.asarray(opts.focal_px, dtype=float), (C,))
        if not (f_guess > 0).all():
            raise ValueError(f"focal_px must be > 0 for every camera, got {opts.focal_px}")
    if axes_uv is not None:
        axes_uv = _check_uv("axes_uv", axes_uv, 2, C, f"(R, 3, {C}, 2)")
        if axes_uv.shape[1] != 3:
            raise ValueError(f"axes_uv must have shape (R, 3, {C}, 2), got {axes_uv.shape}")
    if gravity_uv is not None:
        gravity_uv = _check_uv("gravity_uv", gravity_uv, 2, C, f"(R, K ≥ 2, {C}, 2)")
        if gravity_uv.shape[1] < 2:
            raise ValueError(f"gravity_uv needs K ≥ 2 points per row, got {gravity_uv.shape}")
    if background_uv is None:
        background_uv = np.zeros((0, C, 2))
    background_uv = _check_uv("background_uv", background_uv, 1, C, f"(N, {C}, 2)")
    bg_views = np.isfinite(background_uv).all(axis=-1).sum(axis=1)
    if np.any(bg_views < 2):
        warnings.append(
            f"{int(np.sum(bg_views < 2))} background point(s) seen by < 2 cameras: unused"
        )
        background_uv = background_uv[bg_views >= 2]
    centres = sizes / 2.0  # principal point guess (and value when fixed): the image centre

    # A wand frame is usable when each end is seen by two or more cameras.
    seen = np.isfinite(wand_uv).all(axis=-1)  # (F, 2, C)
    usable = (seen.sum(axis=2) >= 2).all(axis=1)
    if usable.sum() < opts.min_pair_frames:
        raise WandDataError(
            "wand",
            f"wand: need at least {opts.min_pair_frames} frames with each end seen by 2+ "
            f"cameras, got {int(usable.sum())} of {F}",
        )
    frames = np.flatnonzero(usable)
    per_cam = seen[frames].any(axis=1).sum(axis=0)
    if np.any(per_cam == 0):
        lonely = ", ".join(str(i + 1) for i in np.flatnonzero(per_cam == 0))
        raise WandDataError(
            "wand", f"camera(s) {lonely} see no wand end in any frame that other cameras also see"
        )

    # Points: ends of the usable wand frames (2j + e), then background points.
    uv_all = np.concatenate([wand_uv[frames].reshape(-1, C, 2), background_uv], axis=0)
    n_wand = len(frames)
    say(f"wand: {n_wand} usable frames of {F}, {len(background_uv)} background points")
    cams, notes = _initial_rig(
        uv_all, n_wand, f_guess, centres, sizes.astype(int), length, opts, say
    )
    warnings += notes

    # Starting 3D points: triangulated with the initial rig, moved into camera 1's gauge.
    X = _triangulate(uv_all, cams)
    cams, X = _to_camera1_gauge(cams, X)
    ends = X[: 2 * n_wand].reshape(n_wand, 2, 3)
    centre = ends.mean(axis=1)
    direction = ends[:, 1] - ends[:, 0]
    bg = X[2 * n_wand :]
    keep = np.isfinite(centre).all(axis=1) & (np.linalg.norm(direction, axis=1) > 0)
    bg_keep = np.isfinite(bg).all(axis=1)

    n_rejected = 0
    for rnd in range(opts.max_rejection_rounds + 1):
        kept_fr, kept_bg = np.flatnonzero(keep), np.flatnonzero(bg_keep)
        uv_kept = np.concatenate(
            [uv_all[: 2 * n_wand].reshape(n_wand, 2, C, 2)[kept_fr].reshape(-1, C, 2),
             uv_all[2 * n_wand :][kept_bg]]
        )  # fmt: skip
        obs = _observations(uv_kept)
        _check_cameras(obs, C)
        bundle = _Bundle(cams, centre[kept_fr], direction[kept_fr], bg[kept_bg], obs, length, opts)
        say(f"bundle adjustment pass {rnd + 1}: {kept_fr.size} frames, {len(obs.cam)} observations")
        sol = bundle.solve(opts, opts.f_scale_px)
        cams, centre[kept_fr], direction[kept_fr], bg[kept_bg] = bundle.unpack(sol.x)
        J = scipy.sparse.csc_matrix(sol.jac)
        r = sol.fun.reshape(-1, 2)
        dist = np.hypot(r[:, 0], r[:, 1])
        bad, rule = _outliers(r, J, bundle, opts)
        bad_frames = kept_fr[bad[: kept_fr.size]]
        bad_bg = kept_bg[bad[kept_fr.size :]]
        if rnd == opts.max_rejection_rounds or (bad_frames.size == 0 and bad_bg.size == 0):
            break
        keep[bad_frames] = False
        bg_keep[bad_bg] = False
        n_rejected += bad_frames.size
        if bad_bg.size:
            warnings.append(f"{bad_bg.size} background point(s) rejected as outliers ({rule})")
        say(f"rejected {bad_frames.size} wand frame(s), {bad_bg.size} background point(s): {rule}")
        if keep.sum() < opts.min_pair_frames:
            raise WandDataError(
                "wand", f"wand: only {int(keep.sum())} frames left after outlier rejection ({rule})"
            )
    intr_std = _intrinsics_std(J, bundle, sol)
    if not sol.success:
        warnings.append(f"bundle adjustment stopped before convergence: {sol.message}")

    # Per-camera reprojection statistics of the final fit.
    n_points = np.bincount(obs.cam, minlength=C)
    reproj = np.sqrt(np.bincount(obs.cam, weights=dist**2, minlength=C) / np.maximum(n_points, 1))

    X_wand = np.stack([centre - 0.5 * length * direction, centre + 0.5 * length * direction], 1)
    rig, lab_frame = _align_rig(
        cams, X_wand[keep], axes_uv, gravity_uv, sizes, names, opts.distortion != "none"
    )
    if lab_frame.startswith("camera1"):
        warnings.append(
            "no axis points: the lab frame has camera 1's axes"
            + (" turned so +z is against gravity" if "gravity" in lab_frame else "")
            + " and its origin at the centre of the wand volume"
        )

    used = np.zeros(F, dtype=bool)
    used[frames[keep]] = True
    tri = rig.triangulate(wand_uv[frames[keep]])
    lengths = np.linalg.norm(tri.xyz[:, 1] - tri.xyz[:, 0], axis=1)
    lengths = lengths[np.isfinite(lengths)]
    mean, std = float(lengths.mean()), float(lengths.std(ddof=1))
    if opts.fix_principal_point is False:
        off = np.linalg.norm(cams.c - centres, axis=1) / sizes.max(axis=1)
        for i in np.flatnonzero(off > 0.15):
            warnings.append(
                f"camera {i + 1}: principal point {cams.c[i].round(1).tolist()} is far from the "
                "image centre; consider WandOptions(fix_principal_point=True)"
            )
    say(
        f"wand calibration done: reprojection RMS {np.round(reproj, 3).tolist()} px, "
        f"wand score {100 * std / mean:.3f} %"
    )
    return WandResult(
        rig=rig,
        reproj_rms_px=reproj,
        n_points=n_points,
        wand_length_mean=mean,
        wand_length_std=std,
        wand_score_pct=100.0 * std / mean,
        n_frames_used=int(keep.sum()),
        n_frames_rejected=int(n_rejected),
        lab_frame=lab_frame,
        warnings=tuple(warnings),
        frame_used=used,
        focal_px=cams.f.copy(),
        principal_point_px=cams.c.copy(),
        distortion_k=cams.k.copy(),
        focal_std_px=intr_std[0],
        principal_point_std_px=intr_std[1],
        distortion_k_std=intr_std[2],
    )


def _intrinsics_std(J, bundle: _Bundle, sol) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Standard errors of f (C,), (cx, cy) (C, 2) and (k1, k2) (C, 2); NaN where not fitted.

    From the Gauss–Newton covariance σ̂² (JᵀJ)⁻¹ at the final fit, σ̂² = Σ r² / (m − p).
    """
    C = bundle.C
    sigma2 = float(sol.fun @ sol.fun) / max(sol.fun.size - sol.x.size, 1)
    cov = _camera_covariance(J, bundle, sigma2)
    sd = np.sqrt(np.clip(np.diag(cov)[bundle.off_int :], 0.0, None)).reshape(C, bundle.n_int)
    nan2 = np.full((C, 2), np.nan)
    return (
        sd[:, 0],
        sd[:, 1:3] if bundle.fit_pp else nan2,
        np.column_stack([sd[:, bundle.n_int - bundle.n_k :], nan2[:, bundle.n_k :]]),
    )


def _align_rig(
    cams: _Cams, X_wand, axes_uv, gravity_uv, sizes, names, with_dist
) -> tuple[Rig, str]:
    """The fitted cameras (camera 1's gauge) exported as a Rig in the lab frame.

    X_wand : (F, 2, 3) wand ends of the kept frames, gauge frame. Axis and plumb points are
    triangulated with the exported rig itself (DLT triangulation), so that a user
    re-triangulating them with the result finds the origin at 0 and the plumb line along −z
    to rounding. DLT triangulation weights the cameras by their DLT scale, which depends on
    the frame, so: find the frame, move the rig into it, and repeat the (tiny) correction
    until it vanishes (two or three rounds).
    """
    volume_centre = np.mean(X_wand.reshape(-1, 3), axis=0)
    extent = float(np.max(np.linalg.norm(X_wand - volume_centre, axis=-1)))
    # Start in camera 1's gauge moved to the volume centre (the DLTs need the origin off
    # every camera's focal plane).
    R_lab_g, t_lab_g = np.eye(3), -volume_centre
    for _ in range(6):
        rig = _export(cams, R_lab_g, t_lab_g, sizes, names, with_dist)
        R1 = R_lab_g.T  # camera 1's rotation in the current frame (R_cam1_g = I)
        R, t, lab_frame = _lab_frame(
            rig, axes_uv, gravity_uv, R1, -R1 @ t_lab_g, R_lab_g @ volume_centre + t_lab_g
        )
        R_lab_g, t_lab_g = R @ R_lab_g, R @ t_lab_g + t
        # Converged when the correction moves points of the volume by ~rounding.
        if np.linalg.norm(t) + np.linalg.norm(R - np.eye(3)) * extent < 1e-12 * extent:
            break
    return _export(cams, R_lab_g, t_lab_g, sizes, names, with_dist), lab_frame


def _observations(uv: np.ndarray) -> _Obs:
    """Every finite observation of points uv (P, C, 2), as flat arrays."""
    p, c = np.nonzero(np.isfinite(uv).all(axis=-1))
    return _Obs(p, c, uv[p, c])


def _outliers(r: np.ndarray, J, bundle: _Bundle, opts: WandOptions) -> tuple[np.ndarray, str]:
    """Which points (wand frames, then background points) are outliers, and the rule used.

    r : (n, 2) residuals (px) of the fit. With ``outlier_px`` a point is an outlier when any
    of its observations is farther than that from its reprojection. Otherwise each point's
    χ² = Σ r² / σ² is compared with the χ² quantile, at its degrees of freedom (2 × its
    observations − 5 for a wand frame, − 3 for a background point), that a two-sided
    ``outlier_sigmas`` deviation of one Gaussian variable has (5σ: p = 5.7e-7). σ is the
    MAD-based scale of the residuals, each first divided by sqrt(1 − h), h its leverage on its
    own point: that undoes the shrinking by the point's fit, so frames seen by two cameras
    (3 degrees of freedom left) and by three (7) are judged alike. A per-point χ², unlike a
    per-observation distance, stays right when the few residuals of a point are strongly
    correlated (a background point seen twice has one degree of freedom). σ is at least
    ``sigma_floor_px``, so that rounding in noise-free data is no outlier.
    """
    pt = bundle.obs.point
    group = np.where(pt < 2 * bundle.n_wand, pt // 2, pt - bundle.n_wand)
    n_groups = bundle.n_wand + bundle.n_bg
    if opts.outlier_px is not None:
        far = np.hypot(r[:, 0], r[:, 1]) > opts.outlier_px
        return np.bincount(group, weights=far, minlength=n_groups) > 0, f"> {opts.outlier_px} px"
    std = r / np.sqrt(1.0 - _point_leverage(J, bundle)).reshape(-1, 2)
    sigma = max(_mad(std.ravel(), 0.0), opts.sigma_floor_px)
    chi2 = np.bincount(group, weights=np.sum(r * r, axis=1), minlength=n_groups) / sigma**2
    n_params = np.r_[np.full(bundle.n_wand, 5), np.full(bundle.n_bg, 3)]
    dof = 2 * np.bincount(group, minlength=n_groups) - n_params
    # Two-sided normal tail at outlier_sigmas, and the χ² quantile with that upper tail:
    # scipy.stats.norm.sf and chi2.isf are these special functions.
    p = 2 * scipy.special.ndtr(-opts.outlier_sigmas)
    limit = scipy.special.chdtri(np.maximum(dof, 1), p)
    return (chi2 > limit) & (
        dof > 0
    ), f"χ² above the {opts.outlier_sigmas:g}σ level, σ = {sigma:.3f} px"


@dataclass(frozen=True)
class _Blocks:
    """The diagonal blocks of J_pᵀ J_p (J_p: the point-parameter columns): one (count, w, w)
    array per kind (wand frames w = 5, background points w = 3), and their entries' places."""

    values: list[np.ndarray]
    rows: np.ndarray
    cols: np.ndarray
    n: int

    def matrix(self, mats: list[np.ndarray]) -> scipy.sparse.csr_matrix:
        """The sparse (n, n) block-diagonal matrix with blocks ``mats`` (shaped as values)."""
        vals = np.concatenate([m.ravel() for m in mats])
        return scipy.sparse.csr_matrix((vals, (self.rows, self.cols)), shape=(self.n, self.n))


def _point_blocks(Jp, bundle: _Bundle) -> _Blocks:
    """J_pᵀ J_p by blocks: J_p couples no two points (wand frames, background points)."""
    D = (Jp.T @ Jp).tocsr()
    rows, cols, values = [], [], []
    for first, count, width in ((0, bundle.n_wand, 5), (5 * bundle.n_wand, bundle.n_bg, 3)):
        if count == 0:
            continue
        base = first + width * np.arange(count)
        r = np.broadcast_to(base[:, None, None] + np.arange(width)[:, None], (count, width, width))
        c = np.broadcast_to(base[:, None, None] + np.arange(width)[None, :], (count, width, width))
        values.append(np.asarray(D[r.ravel(), c.ravel()]).reshape(count, width, width))
        rows.append(r.ravel())
        cols.append(c.ravel())
    return _Blocks(values, np.concatenate(rows), np.concatenate(cols), Jp.shape[1])


def _point_block_inverse(J: scipy.sparse.csc_matrix, bundle: _Bundle):
    """(J_pᵀ J_p)⁺ of the point parameters, a sparse block-diagonal matrix.

    J_p, the columns of the wand-frame and background-point parameters, couples no two
    points, so J_pᵀ J_p is block diagonal (5 × 5 per wand frame, 3 × 3 per background point)
    and is inverted block by block (batched pseudo-inverse: a frame whose direction is
    barely observed stays finite).
    """
    Jp = J[:, bundle.off_fr :]
    blocks = _point_blocks(Jp, bundle)
    Dinv = blocks.matrix([np.linalg.pinv(D) for D in blocks.values])
    return Jp, Dinv


def _point_leverage(J: scipy.sparse.csc_matrix, bundle: _Bundle) -> np.ndarray:
    """Leverage h (2n,) of each residual on the parameters of its own point.

    h_i = J_p,i (J_pᵀ J_p)⁻¹ J_p,iᵀ with J_p the point-parameter columns: the share of the
    residual's noise absorbed by its point's fit. Camera parameters (9 per camera over
    thousands of residuals) are neglected.
    """
    Jp, Dinv = _point_block_inverse(J, bundle)
    h = np.asarray((Jp @ Dinv).multiply(Jp).sum(axis=1)).ravel()
    return np.clip(h, 0.0, 0.99)


def _camera_covariance(J: scipy.sparse.csc_matrix, bundle: _Bundle, sigma2: float) -> np.ndarray:
    """Covariance of the camera parameters (the first ``off_fr`` entries of x).

    The Gauss–Newton covariance σ² (JᵀJ)⁻¹ restricted to the camera block is σ² S⁻¹ with the
    Schur complement S = A − B D⁻¹ Bᵀ (A, B, D the camera–camera, camera–point and
    point–point blocks of JᵀJ), which never forms the large point block densely.
    """
    Jc = J[:, : bundle.off_fr].toarray()
    Jp, Dinv = _point_block_inverse(J, bundle)
    B = np.asarray(Jp.T @ Jc).T  # (n_cam_params, n_point_params)
    S = Jc.T @ Jc - B @ np.asarray(Dinv @ B.T)
    return sigma2 * np.linalg.pinv(S)


def _check_cameras(obs: _Obs, C: int) -> None:
    n = np.bincount(obs.cam, minlength=C)
    for i in np.flatnonzero(n < 6):
        raise WandDataError(
            "wand", f"camera {i + 1}: only {n[i]} wand/background observations left; need ≥ 6"
        )


def _to_camera1_gauge(cams: _Cams, X: np.ndarray) -> tuple[_Cams, np.ndarray]:
    """Re-express rig and points so camera 1 sits at the origin with identity rotation."""
    R = cams.R
    R1, t1 = R[0], cams.t[0]
    # x_c = R_c X + t_c, X = R1ᵀ (X' − t1) → x_c = (R_c R1ᵀ) X' + (t_c − R_c R1ᵀ t1).
    Rn = R @ R1.T
    tn = cams.t - np.einsum("cij,j->ci", Rn, t1)
    out = _Cams(
        Rotation.from_matrix(Rn).as_rotvec(), tn, cams.f.copy(), cams.c.copy(), cams.k.copy()
    )
    return out, X @ R1.T + t1


def _lab_frame(rig: Rig, axes_uv, gravity_uv, R_cam1, t_cam1, volume_centre):
    """(R_new_cur, t_new_cur, name): the lab frame in the rig's current frame.

    rig : the cameras in the current frame, whose ``triangulate`` places the axis and plumb
    points; R_cam1, t_cam1 : camera 1's pose (current → camera 1); volume_centre : (3,) the
    centre of the wand ends, current frame.
    """
    down = None
    if gravity_uv is not None:
        P = rig.triangulate(gravity_uv).xyz  # (R, K, 3)
        try:
            down = align.gravity_down(P)
        except ValueError as exc:
            raise WandDataError("gravity", f"plumb line: {exc}") from exc
    if axes_uv is not None:
        A = rig.triangulate(axes_uv).xyz  # (R, 3, 3)
        ok = np.isfinite(A).all(axis=-1).sum(axis=0)  # (3,)
        if np.any(ok == 0):
            missing = [n for n, k in zip(("origin", "+x", "+y"), ok, strict=True) if k == 0]
            raise WandDataError(
                "axes", f"{', '.join(missing)} point not seen by 2+ cameras in any row"
            )
        mean = np.nanmean(A, axis=0)
        try:
            R, t = align.frame_from_axes(mean[0], mean[1], mean[2], down=down)
        except ValueError as exc:
            raise WandDataError("axes", str(exc)) from exc
        return R, t, "axes" if down is None else "axes+gravity"
    R, t = align.frame_from_camera(R_cam1, t_cam1, down=down)
    # Origin at the centre of the wand volume (the DLT of camera 1 needs it off camera 1).
    return R, -R @ volume_centre, "camera1" if down is None else "camera1+gravity"


def _export(cams: _Cams, R_lab_g, t_lab_g, sizes, names, with_distortion) -> Rig:
    """Cameras as DLTs in the lab frame (+ Radial2)."""
    R = cams.R
    # x_c = R_c X_g + t_c and X_g = R_lab_gᵀ (X_lab − t_lab_g).
    R_cam_lab = R @ R_lab_g.T
    t_cam_lab = cams.t - np.einsum("cij,j->ci", R_cam_lab, t_lab_g)
    K = np.zeros((len(R), 3, 3))
    K[:, 0, 0] = K[:, 1, 1] = cams.f
    K[:, :2, 2] = cams.c
    K[:, 2, 2] = 1.0
    L = from_krt(K, R_cam_lab, t_cam_lab)
    out = []
    for i in range(len(R)):
        dist = Radial2(cams.f[i], cams.f[i], *cams.c[i], *cams.k[i]) if with_distortion else None
        out.append(Camera(names[i], L[i], (int(sizes[i, 0]), int(sizes[i, 1])), dist))
    return Rig(tuple(out))
