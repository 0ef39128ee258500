"""Body kinematics: y-frame → anatomy, centre of mass, pose, smoothed rates (thesis §4.1.4–4.1.9).

Frames (conventions.md): L the lab, Y the y-frame's own frame (origin y-frame point 1, x
toward point 2, z normal to the three points), B the anatomical body frame (x to the head,
y to the left, z dorsal, origin at the centre of mass). ``R_AB`` maps B-coordinates to A, so
``R_LB = R_LY @ R_YB``; a pose is ``(R_LY, t)`` with ``p_L = R_LY p_Y + t``.

The chain, each step a pure function of arrays:

1. ``anatomy_template``: from the anatomy frames (y-frame points and the landmarks FL, FR,
   R seen together) the template, i.e. every point in Y-coordinates, averaged over frames by
   a small Procrustes (each frame rigidly fitted on its y-frame points to the mean).
2. ``fit_rigid``: per flight frame, the least-squares rigid fit of the y-frame template to
   the observed y-frame points (Kabsch with the reflection guard, batched; the same solution
   as ``Rotation.align_vectors``). A frame missing any y-frame point has no pose (NaN).
3. ``body_axes``: the landmarks → R_YB by conventions.md; ``com_from_hangs``: the centre of
   mass as the least-squares intersection of the vertical hang lines in Y-coordinates.
4. ``body_pose``: per frame R_LB and the centre of mass in the lab.
5. ``body_kinematics``: the raw pose series smoothed by LOWESS (``smoothing.lowess``,
   local cubic, the body window) — the pose series is smoothed, not the markers, see there;
   the Euler branch is decided on the smoothed rotation (``continuous_euler_guided``).

Shapes: F flight frames, N rows of a still file, L landmarks. Lengths in the trial's unit
(mm or m), angles rad, time s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from . import angular
from .angular import continuous_euler, continuous_quaternion, omega_euler, omega_quaternion
from .euler import alpha_from_euler, matrix_to_zyx, mirrored
from .harmonic import harmonic_smooth
from .smoothing import Smoothed, lowess
from .so3 import gate_by_pitch, nearest_rotation

__all__ = [
    "GIMBAL_COS_MIN",
    "BodyKinematics",
    "ComFit",
    "Template",
    "WingbeatSmoothing",
    "alpha_quaternion",
    "anatomy_template",
    "body_axes",
    "body_kinematics",
    "body_pose",
    "com_from_hangs",
    "continuous_euler_guided",
    "fit_rigid",
    "gated_omega",
    "intersect_lines",
    "landmarks_spread",
    "template_rotation_se",
    "to_yframe",
    "yframe_axes",
]

DOWN = np.array([0.0, 0.0, -1.0])  # gravity in the lab frame (+z up)
#: Wingbeat smoothing: ω from the quaternion fit wherever |cos pitch| falls below this
#: within a quarter window. Eq. 4.13 divides the angle rates by cos θ; the Euler fit's
#: rates grow as 1/cos θ near the pole and its errors with them. Tuned on seeds 100–105
#: (small arena and Immelmann, workflows/bench_accuracy.py's flights): any bound from 0.5
#: to 0.9 takes the Immelmann's ω_y from 6.4 % (no gate) to 3.6 % and leaves level flight
#: (pitch ~30°) as it is; 0.7 (pitch within ~45° of the pole) is in the middle.
GIMBAL_COS_MIN = 0.7
MIN_HANG_SPREAD_DEG = 5.0  # hang lines closer to parallel than this do not locate a point


def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def yframe_axes(Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The y-frame's own frame of three points.

    Y : (..., 3, 3) points 1, 2, 3 (rows) in some frame A.
    Returns R_AY (..., 3, 3) (columns x, y, z of Y in A) and the origin (..., 3) = point 1:
    x = unit(p2 − p1), z = unit((p2 − p1) × (p3 − p1)), y = z × x (conventions.md).
    """
    Y = np.asarray(Y, dtype=float)
    if Y.shape[-2:] != (3, 3):
        raise ValueError(f"y-frame points need shape (..., 3, 3), got {Y.shape}")
    a, b = Y[..., 1, :] - Y[..., 0, :], Y[..., 2, :] - Y[..., 0, :]
    x = _unit(a)
    z = _unit(np.cross(a, b))
    return np.stack([x, np.cross(z, x), z], axis=-1), Y[..., 0, :]


def to_yframe(points: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Points (..., P, 3) → coordinates in the own frame of the y-frame points Y (..., 3, 3)."""
    R, o = yframe_axes(Y)
    return np.einsum("...ji,...pj->...pi", R, np.asarray(points, dtype=float) - o[..., None, :])


def fit_rigid(
    template: np.ndarray, observed: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares rigid fits ``observed ≈ R @ template + t``, one per frame.

    Kabsch with the reflection guard (det R = +1), batched over frames: per frame the
    rotation ``Rotation.align_vectors(observed − centroid, template − centroid)`` gives.

    template : (K, 3) or (F, K, 3), K ≥ 3 points not on one line.
    observed : (F, K, 3); a frame with any NaN point has no fit.
    Returns R (F, 3, 3), t (F, 3) and rms (F,) (RMS distance of the fitted points), NaN
    for frames without a fit (a missing point, or collinear points).
    """
    obs = np.asarray(observed, dtype=float)
    tmp = np.broadcast_to(np.asarray(template, dtype=float), obs.shape)
    if obs.ndim != 3 or obs.shape[-1] != 3 or obs.shape[1] < 3:
        raise ValueError(f"observed points need shape (F, K ≥ 3, 3), got {obs.shape}")
    F = obs.shape[0]
    R = np.full((F, 3, 3), np.nan)
    t = np.full((F, 3), np.nan)
    rms = np.full(F, np.nan)
    ok = np.isfinite(obs).all(axis=(1, 2)) & np.isfinite(tmp).all(axis=(1, 2))
    if not ok.any():
        return R, t, rms
    a, b = tmp[ok], obs[ok]
    ca, cb = a.mean(axis=1), b.mean(axis=1)
    A, B = a - ca[:, None], b - cb[:, None]
    Rk, S = nearest_rotation(np.einsum("fki,fkj->fij", B, A))  # Σ b aᵀ
    good = S[:, 1] > 1e-9 * S[:, 0]  # rank 2 at least: the points span a plane
    idx = np.flatnonzero(ok)[good]
    R[idx] = Rk[good]
    t[idx] = (cb - np.einsum("fij,fj->fi", Rk, ca))[good]
    resid = B - np.einsum("fij,fkj->fki", Rk, A)
    rms[idx] = np.sqrt(np.mean(np.sum(resid**2, axis=-1), axis=1))[good]
    return R, t, rms


@dataclass(frozen=True)
class Template:
    """The y-frame points and landmarks in Y-coordinates (the y-frame's own frame).

    yframe : (3, 3) points 1–3 (rows); landmarks : (L, 3), in the order given (FL, FR, R);
    n_frames : anatomy frames used; rms : RMS distance of those frames' points from the
    template after the rigid fit (the digitising scatter plus any non-rigidity).
    rotation_se : (3,) rad, the standard error of the body orientation the template gives
    (R_LB of every flight frame shares this one error), as a rotation about x_B, y_B, z_B,
    from the frames' scatter (``template_rotation_se``); NaN from one frame or without
    landmarks FL, FR, R.
    """

    yframe: np.ndarray
    landmarks: np.ndarray
    n_frames: int
    rms: float
    rotation_se: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))


def anatomy_template(yframe: np.ndarray, landmarks: np.ndarray, *, iters: int = 3) -> Template:
    """The template from the anatomy frames.

    yframe : (N, 3, 3) y-frame points per anatomy frame; landmarks : (N, L, 3), same frames.
    Frames missing any point are left out. Each frame is expressed in its own y-frame frame
    and averaged; then, ``iters`` times, every frame is rigidly fitted on its three y-frame
    points to the mean (so all three count, not only points 1 and 2) and the mean is taken
    again and put back into its own frame.

    Raises ValueError when no frame holds every point.
    """
    yframe = np.asarray(yframe, dtype=float)
    landmarks = np.asarray(landmarks, dtype=float)
    if yframe.ndim != 3 or yframe.shape[1:] != (3, 3):
        raise ValueError(f"y-frame points need shape (N, 3, 3), got {yframe.shape}")
    if landmarks.ndim != 3 or landmarks.shape[0] != yframe.shape[0] or landmarks.shape[2] != 3:
        raise ValueError(f"landmarks need shape (N={yframe.shape[0]}, L, 3), got {landmarks.shape}")
    pts = np.concatenate([yframe, landmarks], axis=1)
    pts = pts[np.isfinite(pts).all(axis=(1, 2))]
    if len(pts) == 0:
        raise ValueError("no anatomy frame shows the three y-frame points and every landmark")
    ref = to_yframe(pts, pts[:, :3]).mean(axis=0)
    if not np.isfinite(ref).all():
        raise ValueError("the y-frame points of the anatomy frames lie on one line")
    rms = np.nan
    for _ in range(iters):
        R, t, _ = fit_rigid(ref[:3], pts[:, :3])
        local = np.einsum("fji,fkj->fki", R, pts - t[:, None])  # Rᵀ (p − t)
        rms = float(np.sqrt(np.mean(np.sum((local - ref) ** 2, axis=-1))))
        mean = local.mean(axis=0)
        ref = to_yframe(mean, mean[:3])
    se = template_rotation_se(local, ref) if landmarks.shape[1] >= 3 else np.full(3, np.nan)
    return Template(ref[:3], ref[3:], len(pts), rms, se)


def _rotvec(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_rotvec()


def template_rotation_se(frames: np.ndarray, template: np.ndarray) -> np.ndarray:
    """Standard error (3,) rad of the body orientation that a mean template gives.

    frames : (N, 6, 3) each anatomy frame's y-frame points 1–3 and landmarks FL, FR, R,
    rigidly aligned to ``template`` (6, 3) (Y-coordinates), their mean.

    Each frame alone is a template: its y-frame fitted onto the mean's (as a flight frame
    is fitted) and its landmarks' axes give the body orientation, off the mean's by a
    small rotation δ_f (about x_B, y_B, z_B). The mean template's own error is, to first
    order, the mean of the frames' δ_f, so its standard error is their standard deviation
    over √N. This is the noise floor of the anatomy frames: every flight frame's R_LB
    shares the error, and no smoothing removes it (it is ≈ σ√2 / |FL − FR| about x_B and
    z_B for σ of noise per coordinate of the mean landmarks). NaN for N < 2.
    """
    frames = np.asarray(frames, dtype=float)
    N = len(frames)
    if N < 2:
        return np.full(3, np.nan)
    R_fit, _, _ = fit_rigid(frames[:, :3], np.broadcast_to(template[:3], (N, 3, 3)))
    R_LB = R_fit @ body_axes(*np.moveaxis(frames[:, 3:6], 1, 0))
    R_ref = body_axes(*template[3:6])
    delta = _rotvec(np.einsum("ji,fjk->fik", R_ref, R_LB))  # R_refᵀ R_LB,f, body frame
    return np.std(delta, axis=0, ddof=1) / np.sqrt(N)


COLLINEAR_RTOL = 1e-3
"""Distance of R from the line FL–FR, relative to the landmarks' largest separation, below
which they define no body axes (a 50 mm dragonfly: R within 0.05 mm of the line)."""


def landmarks_spread(front_left: np.ndarray, front_right: np.ndarray, rear: np.ndarray) -> float:
    """How far the landmarks FL, FR, R (each (3,)) are from one line: the distance of R from
    the line FL–FR over their largest separation (0 collinear or coincident, ≈ 1 for a
    well-spread triangle; NaN points give NaN)."""
    FL, FR, Rr = (np.asarray(p, dtype=float) for p in (front_left, front_right, rear))
    base = np.linalg.norm(FL - FR)
    scale = max(base, np.linalg.norm(Rr - FR), np.linalg.norm(Rr - FL))
    if not np.isfinite(scale):
        return float("nan")
    if not base > 0:
        return 0.0
    return float(np.linalg.norm(np.cross(Rr - FR, FL - FR)) / base / scale)


def body_axes(front_left: np.ndarray, front_right: np.ndarray, rear: np.ndarray) -> np.ndarray:
    """The body axes of the landmarks FL, FR, R (each (..., 3), in a frame A) → R_AB (..., 3, 3).

    y_B = unit(FL − FR); x_B = unit(F − R) with F the foot of the perpendicular from R onto
    the line FR–FL (so x_B ⊥ y_B, pointing from the rear toward the head); z_B = x_B × y_B.
    """
    FL, FR, Rr = (np.asarray(p, dtype=float) for p in (front_left, front_right, rear))
    y = _unit(FL - FR)
    foot = FR + np.sum((Rr - FR) * y, axis=-1, keepdims=True) * y
    x = _unit(foot - Rr)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def intersect_lines(
    points: np.ndarray, directions: np.ndarray, *, min_spread_deg: float = MIN_HANG_SPREAD_DEG
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares intersection of H ≥ 2 lines (the point nearest all of them).

    points : (H, 3) a point of each line; directions : (H, 3) (any length).
    Minimises Σ_h |(I − d_h d_hᵀ)(x − p_h)|². Returns x (3,), the distance of x from each
    line (H,), and the spread: the angle θ with 1 − cos θ = 2 λ_min / H, λ_min the smallest
    eigenvalue of Σ (I − d dᵀ) (for two lines exactly the angle between them).

    Raises ValueError when the spread is below ``min_spread_deg``: near-parallel lines
    meet, if at all, at a point their noise decides.
    """
    p = np.asarray(points, dtype=float)
    d = _unit(np.asarray(directions, dtype=float))
    if p.ndim != 2 or p.shape[1] != 3 or p.shape != d.shape or len(p) < 2:
        raise ValueError(
            f"lines need points and directions of shape (H ≥ 2, 3), got {p.shape}, {d.shape}"
        )
    if not (np.isfinite(p).all() and np.isfinite(d).all()):
        raise ValueError("every line needs a finite point and direction")
    P = np.eye(3) - d[:, :, None] * d[:, None, :]  # (H, 3, 3) projectors across each line
    A = P.sum(axis=0)
    lam = np.linalg.eigvalsh(A)[0]
    spread = float(np.degrees(np.arccos(np.clip(1.0 - 2.0 * lam / len(p), -1.0, 1.0))))
    if spread < min_spread_deg:
        raise ValueError(
            f"the {len(p)} lines are near-parallel (spread {spread:.2f}°, need ≥ "
            f"{min_spread_deg:g}°): their intersection is not determined"
        )
    x = np.linalg.solve(A, np.einsum("hij,hj->i", P, p))
    dist = np.linalg.norm(np.einsum("hij,hj->hi", P, x - p), axis=1)
    return x, dist, spread


@dataclass(frozen=True)
class ComFit:
    """The centre of mass from hangs: com (3,) in Y-coordinates; per hang the line's
    distance from it (H,) and its frames used (H,); spread (deg, see ``intersect_lines``)."""

    com: np.ndarray
    distances: np.ndarray
    n_frames: np.ndarray
    spread_deg: float


def com_from_hangs(
    template_yframe: np.ndarray,
    hangs: list[tuple[np.ndarray, int]],
    *,
    down: np.ndarray = DOWN,
    min_spread_deg: float = MIN_HANG_SPREAD_DEG,
) -> ComFit:
    """The centre of mass in Y-coordinates from hangs (thesis §4.1.5).

    template_yframe : (3, 3) the y-frame points in Y-coordinates.
    hangs : per hang (points, vertex): points (n, 3, 3) the y-frame points (lab) in the
        hang's still frames, vertex 1, 2 or 3 the point it hangs from.
    down : the lab direction of gravity (the hang line runs from the vertex along it).

    Each hang frame is fitted with the template (``fit_rigid``); the line of a hang passes
    through its vertex (a template point) along R_LYᵀ·down averaged over its frames. The
    lines' least-squares intersection is the centre of mass.

    Raises ValueError for a hang without a usable frame or near-parallel lines.
    """
    tpl = np.asarray(template_yframe, dtype=float)
    pts, dirs, counts = [], [], []
    for i, (obs, vertex) in enumerate(hangs):
        if vertex not in (1, 2, 3):
            raise ValueError(f"hang {i + 1}: hang_from must be 1, 2 or 3, got {vertex}")
        R, _, _ = fit_rigid(tpl, np.asarray(obs, dtype=float))
        ok = np.isfinite(R).all(axis=(1, 2))
        if not ok.any():
            raise ValueError(f"hang {i + 1}: no frame shows all three y-frame points")
        d = _unit(np.einsum("fji,j->fi", R[ok], np.asarray(down, dtype=float)).mean(axis=0))
        pts.append(tpl[vertex - 1])
        dirs.append(d)
        counts.append(int(ok.sum()))
    com, dist, spread = intersect_lines(
        np.array(pts), np.array(dirs), min_spread_deg=min_spread_deg
    )
    return ComFit(com, dist, np.array(counts), spread)


def body_pose(
    yframe_obs: np.ndarray, template: Template, com_yframe: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw per-frame pose from the observed y-frame points.

    yframe_obs : (F, 3, 3) lab; template : from ``anatomy_template`` with landmarks
    (FL, FR, R); com_yframe : (3,) centre of mass in Y-coordinates, or None (unknown).
    Returns R_LB (F, 3, 3), com (F, 3) lab (NaN when com_yframe is None), and the rigid
    fit's rms (F,); NaN in frames without a pose (a y-frame point missing).
    """
    R_LY, t, rms = fit_rigid(template.yframe, yframe_obs)
    R_YB = body_axes(*template.landmarks[:3])
    R_LB = R_LY @ R_YB
    c = np.full(3, np.nan) if com_yframe is None else np.asarray(com_yframe, dtype=float)
    com = np.einsum("fij,j->fi", R_LY, c) + t
    return R_LB, com, rms


def alpha_quaternion(q: np.ndarray, q_dot: np.ndarray, q_ddot: np.ndarray) -> np.ndarray:
    """α = ω̇ (F, 3), body frame, from a (smoothed, not exactly unit) quaternion series.

    With ω = 2 vec(q̄ ⊗ q̇)/|q|² (``angular.omega_quaternion``), and vec(q̄̇ ⊗ q̇) = 0:
    α = 2 vec(q̄ ⊗ q̈)/|q|² − ω · 2 (q·q̇)/|q|². q, q̇, q̈ : (F, 4) scalar first, per s^k.
    """
    w, v = q[:, 0], q[:, 1:]
    wdd, vdd = q_ddot[:, 0], q_ddot[:, 1:]
    n2 = np.sum(q * q, axis=1)[:, None]
    vec = w[:, None] * vdd - wdd[:, None] * v - np.cross(v, vdd)
    omega = omega_quaternion(q, q_dot)
    return 2.0 * vec / n2 - omega * 2.0 * np.sum(q * q_dot, axis=1)[:, None] / n2


def continuous_euler_guided(
    R: np.ndarray, R_ref: np.ndarray, step: int
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous Z-Y-X angles of a noisy rotation series, their branch set by a smooth one.

    conventions.md's rule (start natural, at each next sample the branch closer to the
    previous one, then unwrap) is applied to the smooth reference ``R_ref`` sampled every
    ``step`` valid frames; between those samples the reference angles are interpolated
    linearly, and every frame of ``R`` takes the spelling (natural or mirrored, each angle
    plus a multiple of 2π) closest to the reference there.

    Why: near pitch ±90° the literal per-frame rule decides by noise. A path that misses
    the pole by a little (noise, or the template's small constant error) spells the pass
    as a fast 180° swing of yaw and roll over a few frames on the natural branch rather
    than a pass over the top onto the mirrored one; at a step of a fraction of the
    smoothing window the pass is a single step and the rule switches branch, as it does
    for an exact pass. Away from the pole the two agree.

    R, R_ref : (F, 3, 3), NaN for frames without a pose. step : ≥ 1, frames.
    Returns angles (F, 3) (φ, θ, ψ) rad and mirrored (F,) bool for R's frames.
    """
    R = np.asarray(R, dtype=float)
    R_ref = np.asarray(R_ref, dtype=float)
    F = R.shape[0]
    good = np.flatnonzero(np.isfinite(R_ref).all(axis=(1, 2)))
    if good.size == 0:
        return continuous_euler(R)
    coarse = good[:: max(int(step), 1)]
    if coarse[-1] != good[-1]:
        coarse = np.append(coarse, good[-1])
    ref_c, _ = continuous_euler(R_ref[coarse])
    frames = np.arange(F)
    ref = np.stack([np.interp(frames, coarse, ref_c[:, j]) for j in range(3)], axis=1)
    nat = np.stack(matrix_to_zyx(R), axis=-1)
    mir = np.stack(mirrored(*nat.T), axis=-1)
    with np.errstate(invalid="ignore"):
        d_mir = np.sum(angular.wrap_angle(mir - ref) ** 2, axis=1)
        use_mir = d_mir < np.sum(angular.wrap_angle(nat - ref) ** 2, axis=1)
    pick = np.where(use_mir[:, None], mir, nat)
    pick = pick + angular.TWO_PI * np.round((ref - pick) / angular.TWO_PI)
    return pick, use_mir & np.isfinite(pick).all(axis=1)


def gated_omega(
    omega_e: np.ndarray,
    omega_q: np.ndarray,
    pitch: np.ndarray,
    window: int,
    *,
    abs_tol: float = angular.OMEGA_AGREE_ABS,
    rel_tol: float = angular.OMEGA_AGREE_REL,
) -> tuple[np.ndarray, np.ndarray]:
    """The wingbeat smoother's ω rule: ``angular.choose_omega``'s dual rule, and the
    quaternion's wherever |cos pitch| < GIMBAL_COS_MIN within ±window/8 samples.

    omega_e, omega_q : (F, ..., 3) rad/s; pitch : (F, ...) rad (NaN: no pose); window :
    the smoothing window, samples. Returns ω (F, ..., 3) and use_quaternion (F, ...).
    """
    shape = omega_e.shape
    flat_e, flat_q = omega_e.reshape(-1, 3), omega_q.reshape(-1, 3)
    _, use_q = angular.choose_omega(flat_e, flat_q, abs_tol=abs_tol, rel_tol=rel_tol)
    use_q = use_q.reshape(shape[:-1])
    pitch = np.where(np.isfinite(pitch), pitch, 0.0)
    _, near_pole = gate_by_pitch(
        omega_e, omega_q, pitch, cos_min=GIMBAL_COS_MIN, halfwidth=max(int(window) // 8, 1)
    )
    use_q = (use_q | near_pole) & np.isfinite(omega_q).all(axis=-1)
    return np.where(use_q[..., None], omega_q, omega_e), use_q


@dataclass(frozen=True)
class WingbeatSmoothing:
    """The wingbeat-aware smoother's settings (``harmonic.harmonic_smooth``).

    hz : the wingbeat frequency, Hz; window, harmonics : of the orientation series (the
    quaternion and the Euler angles share them, so that their ω agree); com_window,
    com_harmonics : of the centre of mass. Windows in samples.
    """

    hz: float
    window: int
    harmonics: int
    com_window: int
    com_harmonics: int


@dataclass(frozen=True)
class BodyKinematics:
    """Smoothed body kinematics, per frame (F frames; NaN where there is no pose).

    com, com_vel, com_acc : (F, 3) lab, in the trial's length unit (mm or m), per s, per s².
    euler, euler_rate, euler_acc : (F, 3) (yaw φ, pitch θ, roll ψ), rad, rad/s, rad/s²:
        continuous and unwrapped; mirrored (F,) bool: the reported angles are on the
        mirrored branch (cos θ < 0).
    quat : (F, 4) unit quaternion of R_LB, scalar first, sign-continuous (qw ≥ 0 at the
        first frame with a pose).
    omega_euler, omega_quat : (F, 3) body-frame ω from each, rad/s; omega (F, 3) the one
        chosen per frame, use_quaternion (F,) bool which; alpha (F, 3) rad/s² from the same
        source as omega.
    window : LOWESS window, samples.
    """

    com: np.ndarray
    com_vel: np.ndarray
    com_acc: np.ndarray
    euler: np.ndarray
    euler_rate: np.ndarray
    euler_acc: np.ndarray
    mirrored: np.ndarray
    quat: np.ndarray
    omega_euler: np.ndarray
    omega_quat: np.ndarray
    omega: np.ndarray
    use_quaternion: np.ndarray
    alpha: np.ndarray
    window: int


def body_kinematics(
    R_LB: np.ndarray,
    com: np.ndarray,
    dt: float,
    window: int,
    *,
    robust_iters: int = 0,
    abs_tol: float | None = None,
    rel_tol: float | None = None,
    wingbeat: WingbeatSmoothing | None = None,
) -> BodyKinematics:
    """Smooth the raw pose series and take its rates (thesis §4.1.8, §4.1.9).

    What is smoothed: the pose series, not the markers. The raw per-frame pose (from the
    unsmoothed y-frame points) is turned into three series, each smoothed by local-cubic
    LOWESS over ``window`` samples, value and first two derivatives from the same fits:

    - the centre of mass in the lab → position, velocity, acceleration (lab frame, as the
      thesis takes every derivative of a position);
    - the sign-continuous quaternion → q, q̇, q̈ → ω = 2 vec(q̄ ⊗ q̇)/|q|² and α;
    - the continuous Z-Y-X angles → angles, rates and their rates → ω and α by eq. 4.13
      and its derivative. Each frame's spelling (natural or mirrored branch, multiples of
      2π) is the one nearest the angles of the smoothed quaternion's rotation, tracked by
      conventions.md's rule at a step of a quarter window (``continuous_euler_guided``).

    Smoothing the markers first and then fitting would need a second differentiation of
    the fitted pose; smoothing the pose series gives every rate from one fit. Per frame ω
    (and α with it) is the Euler result where it agrees with the quaternion result
    (``angular.choose_omega`` with ``angular.OMEGA_AGREE_ABS``/``_REL`` unless given),
    else the quaternion's.

    ``wingbeat`` (dfpipe's default through the body stage): every series is smoothed by
    ``harmonic.harmonic_smooth`` at its settings instead (``window`` and ``robust_iters``
    are then unused), and ω is also the quaternion's wherever |cos pitch| < GIMBAL_COS_MIN
    within a quarter window (the Z-Y-X chart is ill-conditioned there).

    R_LB : (F, 3, 3); com : (F, 3) lab (NaN allowed: gaps); dt : s; window : samples.
    """
    R_LB = np.asarray(R_LB, dtype=float)
    if R_LB.ndim != 3 or R_LB.shape[1:] != (3, 3):
        raise ValueError(f"R_LB needs shape (F, 3, 3), got {R_LB.shape}")
    abs_tol = angular.OMEGA_AGREE_ABS if abs_tol is None else abs_tol
    rel_tol = angular.OMEGA_AGREE_REL if rel_tol is None else rel_tol

    def smooth(y: np.ndarray, com_series: bool = False) -> Smoothed:
        if wingbeat is None:
            return lowess(y, dt, window, robust_iters=robust_iters)
        n, H = (
            (wingbeat.com_window, wingbeat.com_harmonics)
            if com_series
            else (wingbeat.window, wingbeat.harmonics)
        )
        return harmonic_smooth(y, dt, n, wingbeat.hz, H)

    c = smooth(np.asarray(com, dtype=float), com_series=True)
    q = smooth(continuous_quaternion(R_LB))
    # The Euler branch is decided on the smoothed rotation (see continuous_euler_guided).
    R_ref = np.full(R_LB.shape, np.nan)
    ok = np.isfinite(q.value).all(axis=1)
    if ok.any():
        R_ref[ok] = Rotation.from_quat(q.value[ok][:, [1, 2, 3, 0]]).as_matrix()
    n_orient = window if wingbeat is None else wingbeat.window
    angles, _ = continuous_euler_guided(R_LB, R_ref, max(n_orient // 4, 1))
    e = smooth(angles)

    w_e = omega_euler(e.value, e.d1)
    a_e = alpha_from_euler(e.value, e.d1, e.d2)
    w_q = omega_quaternion(q.value, q.d1)
    a_q = alpha_quaternion(q.value, q.d1, q.d2)
    if wingbeat is None:
        omega, use_q = angular.choose_omega(w_e, w_q, abs_tol=abs_tol, rel_tol=rel_tol)
    else:
        omega, use_q = gated_omega(
            w_e, w_q, e.value[:, 1], n_orient, abs_tol=abs_tol, rel_tol=rel_tol
        )
    alpha = np.where(use_q[:, None], a_q, a_e)
    with np.errstate(invalid="ignore"):
        mirrored = np.cos(e.value[:, 1]) < 0
    quat = q.value / np.linalg.norm(q.value, axis=1, keepdims=True)
    return BodyKinematics(
        com=c.value,
        com_vel=c.d1,
        com_acc=c.d2,
        euler=e.value,
        euler_rate=e.d1,
        euler_acc=e.d2,
        mirrored=mirrored,
        quat=quat,
        omega_euler=w_e,
        omega_quat=w_q,
        omega=omega,
        use_quaternion=use_q,
        alpha=alpha,
        window=int(n_orient),
    )
