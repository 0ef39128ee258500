"""``dfpipe bench angular-velocity``: the thesis's angular-velocity benchmark, reproduced, beaten.

Thesis §4.1.9 recovers ω from noisy markers on five synthetic motions (eqs 4.19–4.23) with
five estimators and reports the errors in Tables 4.1 (no noise) and 4.2 (marker noise, 500
repeats). This module rebuilds that experiment from dfpipe's own code (the LOWESS of
``smoothing`` and the estimators of ``angular``, exactly as ``dfpipe run`` calls them) and
reports it against two references:

- ``thesis``: configured to match the published tables — the "analytical" ω is itself the
  5-sample (robust) LOWESS derivative of the motion's parametrisation (Euler angles through eq. 4.13
  for motions 1–3, the integrated quaternion for 4–5), Table 4.2 at half the stated noise;
- ``true``: the exact analytic ω. The thesis's five keep their configuration; dfpipe's own
  estimators (``so3``) stand beside them.

Every reading of the thesis is in ``docs/bench-angular-velocity.md``. All repeats of a
motion are one array (time on axis 0, repeats on axis 1): no loop over repeats or frames.

Shapes: F frames, N repeats, M = 4 markers (origin, then 10 mm along body x, y, z).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.integrate import solve_ivp

from . import angular, so3
from .body import gated_omega
from .euler import omega_from_euler, zyx_to_matrix
from .harmonic import HARMONICS, WINDOWS_WINGBEATS, choose_each, harmonic_smooth
from .io import write_table
from .parallel import default_jobs
from .smoothing import lowess

__all__ = [
    "AXES",
    "DFPIPE_METHODS",
    "FLAGGED_CELLS",
    "PUBLISHED",
    "THESIS_METHODS",
    "TUNED",
    "BenchConfig",
    "Motion",
    "format_report",
    "make_motion",
    "marker_tracks",
    "mean_abs_difference",
    "run_bench",
    "run_tables",
    "true_mode_summary",
    "tune",
    "wingbeat_omega",
]

AXES = ("X", "Y", "Z")
THESIS_METHODS = ("euler", "rotation_matrix", "quaternion", "markers4", "markers3")
DFPIPE_METHODS = (
    "dual",
    "tangent",
    "euler_spline",
    "quaternion_spline",
    "dual_spline",
    "gated_spline",
    "wingbeat",
)
METHOD_NOTES = {
    "euler": "Euler rates, eq. 4.13 (LOWESS)",
    "rotation_matrix": "antisymmetric part of RᵀṘ (LOWESS of R)",
    "quaternion": "2 vec(q̄ ⊗ q̇) (LOWESS of q)",
    "markers4": "least squares on 4 marker velocities (LOWESS)",
    "markers3": "eq. 4.16 on the x, y, z markers (LOWESS)",
    "dual": "dfpipe run's rule: Euler where it agrees with quaternion (LOWESS)",
    "tangent": "local polynomial of log(R_cᵀR) in a moving tangent space",
    "euler_spline": "quintic smoothing spline (GCV) on Euler angles, eq. 4.13",
    "quaternion_spline": "quintic smoothing spline (GCV) on quaternions",
    "dual_spline": "dfpipe run's agreement rule on the two splines",
    "gated_spline": "Euler spline where |cos θ| > 0.9 nearby, else quaternion spline",
    "wingbeat": "dfpipe run's default body smoother: cubic + harmonics of f, GCV per repeat",
}

# Published cells, percent: PUBLISHED[table][motion] is (3 axes X, Y, Z) × (5 methods in
# THESIS_METHODS order), as printed (rows X/Y/Z, columns Euler, rotation matrix,
# quaternions, 4 markers, 3 markers; 26.8 is printed with one decimal).
PUBLISHED: dict[str, dict[int, np.ndarray]] = {
    "4.1": {
        1: np.array([[0.13, 15.07, 12.61, 15.07, 15.05], [0.12, 25.11, 23.43, 25.11, 33.12],
                     [0.15, 16.45, 7.25, 16.45, 16.94]]),
        2: np.array([[0.15, 6.29, 4.10, 6.29, 8.09], [0.14, 20.03, 18.72, 20.03, 20.61],
                     [0.15, 8.39, 5.83, 8.39, 10.06]]),
        3: np.array([[5.62, 7.90, 5.49, 7.90, 9.21], [36.14, 15.86, 15.25, 15.86, 25.92],
                     [0.13, 8.85, 9.15, 8.85, 11.01]]),
        4: np.array([[39.99, 4.65, 0.70, 4.65, 9.39], [35.76, 4.80, 0.68, 4.79, 9.94],
                     [15.72, 5.83, 0.89, 5.83, 11.41]]),
        5: np.array([[11.17, 6.03, 0.91, 6.03, 9.01], [93.85, 9.13, 1.29, 9.15, 35.56],
                     [10.26, 3.47, 0.49, 5.83, 11.41]]),
    },
    "4.2": {
        1: np.array([[7.27, 16.55, 14.61, 16.09, 16.55], [10.00, 26.8, 25.56, 26.18, 35.08],
                     [4.97, 17.11, 8.41, 16.68, 17.74]]),
        2: np.array([[7.00, 8.89, 7.75, 8.48, 11.19], [13.32, 22.93, 22.20, 21.97, 24.09],
                     [10.59, 11.91, 10.75, 10.98, 14.03]]),
        3: np.array([[7.94, 9.41, 7.61, 9.05, 11.14], [39.11, 20.28, 20.47, 18.90, 29.47],
                     [10.58, 12.10, 12.79, 11.44, 14.71]]),
        4: np.array([[34.66, 9.34, 8.73, 8.38, 13.19], [30.60, 9.54, 8.76, 8.57, 13.73],
                     [17.05, 10.08, 8.72, 9.08, 14.96]]),
        5: np.array([[13.28, 8.15, 5.70, 7.73, 11.33], [100.79, 26.89, 27.49, 22.67, 44.41],
                     [14.68, 8.92, 8.88, 8.02, 14.70]]),
    },
}  # fmt: skip
# Table 4.1, motion 5, Z, marker methods: 5.83 % and 11.41 % are motion 4's Z cells
# repeated (a copy slip: every other motion-5 cell differs from motion 4's). Reported and
# flagged, left out of the mean absolute difference.
FLAGGED_CELLS = frozenset({("4.1", 5, "Z", "markers4"), ("4.1", 5, "Z", "markers3")})

# Settings of dfpipe's estimators per marker-noise level (half-width, % of the spacing),
# chosen by ``tune()`` on separate random motions and seeds (never the five motions):
# window/degree of the tangent fit, LOWESS window of ``dual``, GCV factors of the Euler and
# quaternion splines, and the |cos θ| gate. ``tune`` reproduces this table.
TUNED: dict[float, dict[str, float]] = {
    0.0: {"dual_window": 5, "tangent_window": 5, "tangent_degree": 4,
          "scale_euler": 0.25, "scale_quat": 0.1, "cos_min": 0.9},
    5.0: {"dual_window": 5, "tangent_window": 5, "tangent_degree": 4,
          "scale_euler": 0.5, "scale_quat": 4.0, "cos_min": 0.9},
    10.0: {"dual_window": 5, "tangent_window": 5, "tangent_degree": 3,
           "scale_euler": 1.0, "scale_quat": 2.0, "cos_min": 0.9},
}  # fmt: skip
TUNE_SEED = 20_251  # the tuning set's seed: its motions and noise share nothing with runs


@dataclass(frozen=True)
class BenchConfig:
    """The benchmark's setup; defaults are the thesis-mode readings (see the docs page).

    f_hz, fps, n_frames : motion frequency, sampling rate and length (30 Hz, 200 Hz, 1 s).
    spacing_mm : origin-to-marker distance along each body axis.
    window : LOWESS window (samples) of the thesis's five, and of the thesis reference.
    robust_iters, min_points : passed to that LOWESS: Cleveland's robust LOWESS with three
        bisquare iterations (R's and statsmodels' default), every sample fitted on its
        full window (the ends on asymmetric ones), a reweighted fit needing 4 samples of
        nonzero weight (a cubic's minimum) and otherwise keeping its previous fit.
    noise_pct : per table, the half-width of the uniform noise cube, % of the spacing
        (stated in the thesis: 10 %; Table 4.2 is matched by 5 %).
    psi_offset : the constant added to ψ in motions 2–3 (printed π/2; the tables match 0).
    """

    f_hz: float = 30.0
    fps: float = 200.0
    n_frames: int = 200
    spacing_mm: float = 10.0
    window: int = 5
    robust_iters: int = 3
    min_points: int = 4
    noise_pct: Mapping[str, float] = field(
        default_factory=lambda: {"4.1": 0.0, "4.2": 5.0, "4.2-stated": 10.0}
    )
    psi_offset: float = 0.0
    repeats: int = 500
    seed: int = 0

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    @property
    def lowess_kw(self) -> dict:
        """The thesis-mode LOWESS settings besides the window."""
        return {"robust_iters": self.robust_iters, "min_points": self.min_points}

    @property
    def body_markers(self) -> np.ndarray:
        """(4, 3) body-frame markers: the origin, then ``spacing_mm`` along x, y, z."""
        return np.vstack([np.zeros(3), self.spacing_mm * np.eye(3)])


# --- the five motions -------------------------------------------------------------------


@dataclass(frozen=True)
class Motion:
    """One test motion sampled at F frames.

    R : (F, 3, 3) R_LB; omega : (F, 3) exact body-frame ω, rad/s; thesis_ref : (F, 3) the
    thesis's "analytical" ω (the parametrisation differentiated by the 5-sample LOWESS).
    """

    number: int
    R: np.ndarray
    omega: np.ndarray
    thesis_ref: np.ndarray


def _euler_angles(m: int, t: np.ndarray, f: float, psi_offset: float):
    """Eqs 4.19–4.21, reading wπft and 2πf5 as 2πft (and 4πf5 as 4πft): angles, rates."""
    w = 2.0 * np.pi * f
    s, c = np.sin(w * t), np.cos(w * t)
    if m == 1:
        amp = np.array([np.pi / 3, np.pi / 10, np.pi / 5])
        return amp * s[:, None], amp * w * c[:, None]
    n_theta = 1.0 if m == 2 else 2.0  # motion 3: θ at twice the frequency
    phi, dphi = np.pi / 6 * s, np.pi / 6 * w * c
    theta = np.pi / 18 * np.sin(n_theta * w * t)
    dtheta = np.pi / 18 * n_theta * w * np.cos(n_theta * w * t)
    psi, dpsi = np.pi / 4 * c + psi_offset, -np.pi / 4 * w * s
    return np.stack([phi, theta, psi], axis=-1), np.stack([dphi, dtheta, dpsi], axis=-1)


def _omega_motion(m: int, f: float) -> Callable[[np.ndarray], np.ndarray]:
    """Eqs 4.22 (motion 4) and 4.23 (motion 5): body-frame ω(t), rad/s."""
    w = 2.0 * np.pi * f
    if m == 4:
        return lambda t: np.stack(
            [100 * np.sin(w * t), 100 * np.cos(w * t), 100 * np.sin(w * t + np.pi / 4)], axis=-1
        )
    k = np.pi**2 * f
    return lambda t: np.stack(
        [-k / 2 * np.sin(w * t), -k / 9 * np.sin(w * t), k / 3 * np.cos(w * t)], axis=-1
    )


def integrate_body_omega(omega: Callable[[np.ndarray], np.ndarray], t: np.ndarray) -> np.ndarray:
    """Unit quaternions (F, 4), scalar first, from q(t0) = 1 and q̇ = ½ q ⊗ (0, ω(t)).

    8th-order Dormand–Prince with relative tolerance 1e-12 (the rotation is then exact to
    ~1e-10 rad, far below anything the benchmark resolves), renormalised at the samples.
    """

    def rhs(tt, q):  # scalar arithmetic: called ~10⁴ times with one sample
        wx, wy, wz = omega(np.asarray(tt)).tolist()
        q0, q1, q2, q3 = q.tolist()
        return np.array(
            [
                -0.5 * (q1 * wx + q2 * wy + q3 * wz),
                0.5 * (q0 * wx + q2 * wz - q3 * wy),
                0.5 * (q0 * wy + q3 * wx - q1 * wz),
                0.5 * (q0 * wz + q1 * wy - q2 * wx),
            ]
        )

    sol = solve_ivp(
        rhs, (t[0], t[-1]), [1.0, 0, 0, 0], t_eval=t, method="DOP853", rtol=1e-12, atol=1e-13
    )
    q = sol.y.T
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def make_motion(m: int, cfg: BenchConfig = BenchConfig()) -> Motion:
    """Motion ``m`` (1–5) at cfg's sampling, with its exact and its thesis-mode reference."""
    t = np.arange(cfg.n_frames) / cfg.fps
    lw = cfg.lowess_kw
    if m in (1, 2, 3):
        ang, rates = _euler_angles(m, t, cfg.f_hz, cfg.psi_offset)
        R = zyx_to_matrix(*ang.T)
        s = lowess(ang, cfg.dt, cfg.window, **lw)
        return Motion(m, R, omega_from_euler(ang, rates), omega_from_euler(s.value, s.d1))
    if m in (4, 5):
        omega = _omega_motion(m, cfg.f_hz)
        q = integrate_body_omega(omega, t)
        s = lowess(q, cfg.dt, cfg.window, **lw)
        return Motion(m, _quat_to_matrix(q), omega(t), angular.omega_quaternion(s.value, s.d1))
    raise ValueError(f"motion must be 1–5, got {m}")


def marker_tracks(
    R: np.ndarray, body: np.ndarray, repeats: int, halfwidth: float, rng: np.random.Generator
) -> np.ndarray:
    """Lab tracks (F, N, M, 3) of body markers (M, 3) on R (F, 3, 3), with noise uniform in
    a cube of ``halfwidth`` (mm) about each marker, independently per frame and repeat."""
    clean = np.einsum("fij,mj->fmi", R, body)[:, None]
    shape = (R.shape[0], repeats) + body.shape
    if halfwidth <= 0:
        return np.broadcast_to(clean, shape).copy()
    return clean + rng.uniform(-halfwidth, halfwidth, shape)


# --- the estimators -----------------------------------------------------------------------


def _flat(a: np.ndarray, keep: int) -> np.ndarray:
    """(F, N, *tail) → (F·N, *tail): the per-frame estimators of ``angular`` take (F, ...)."""
    return a.reshape((-1,) + a.shape[a.ndim - keep :])


def thesis_estimators(r: np.ndarray, body: np.ndarray, dt: float, window: int, **lw) -> dict:
    """The thesis's five, ω (F, N, 3) each, from tracks r (F, N, 4, 3).

    The pose is the rotation nearest to the three origin-to-marker offsets (orthogonal
    Procrustes on the offsets, as ``Rotation.align_vectors`` would give); every series is
    smoothed by LOWESS over ``window`` samples, ``lw`` its other settings.
    """
    F, N = r.shape[:2]
    R = so3.procrustes(body[1:] - body[0], r[:, :, 1:] - r[:, :, :1], center=False)
    out = {}
    angles, _ = angular.continuous_euler(R)
    s = lowess(angles, dt, window, **lw)
    out["euler"] = angular.omega_euler(s.value, s.d1)
    s = lowess(R, dt, window, **lw)
    out["rotation_matrix"] = angular.omega_rotation_matrix(_flat(R, 2), _flat(s.d1, 2))
    s = lowess(angular.continuous_quaternion(R), dt, window, **lw)
    out["quaternion"] = angular.omega_quaternion(_flat(s.value, 1), _flat(s.d1, 1))
    s = lowess(r, dt, window, **lw)
    out["markers4"] = angular.omega_markers(_flat(r, 2), _flat(s.d1, 2), _flat(R, 2))
    xyz = [1, 2, 3]  # eq. 4.16 with r1, r2, r3 the markers on x, y, z
    out["markers3"] = angular.omega_markers(
        _flat(r[:, :, xyz], 2), _flat(s.d1[:, :, xyz], 2), _flat(R, 2)
    )
    return {k: v.reshape(F, N, 3) for k, v in out.items()}


def wingbeat_omega(R: np.ndarray, dt: float, hz: float) -> np.ndarray:
    """ω (F, N, 3) by ``dfpipe run``'s default body smoother, each repeat on its own.

    R : (F, N, 3, 3); hz : the motion's frequency (the wingbeat's part). Per repeat, GCV
    picks the window and harmonics on the quaternion (``harmonic.choose_each``, the body
    stage's candidates); the quaternion and the Euler angles are smoothed at that choice,
    and ω follows ``body.gated_omega``.
    """
    q = angular.continuous_quaternion(R)
    angles, _ = angular.continuous_euler(R)
    wins = np.maximum(np.round(np.asarray(WINDOWS_WINGBEATS) / (hz * dt)), 7)
    win, harm = choose_each(q, dt, hz, wins, HARMONICS)
    out = np.full(q.shape[:2] + (3,), np.nan)
    for n, H in sorted(set(zip(win.tolist(), harm.tolist(), strict=True))):
        idx = np.flatnonzero((win == n) & (harm == H))
        sq = harmonic_smooth(q[:, idx], dt, n, hz, H)
        se = harmonic_smooth(angles[:, idx], dt, n, hz, H)
        w_q = angular.omega_quaternion(_flat(sq.value, 1), _flat(sq.d1, 1))
        w_e = angular.omega_euler(_flat(se.value, 1), _flat(se.d1, 1))
        shape = (q.shape[0], len(idx), 3)
        out[:, idx] = gated_omega(w_e.reshape(shape), w_q.reshape(shape), se.value[..., 1], n)[0]
    return out


def dfpipe_estimators(
    r: np.ndarray, body: np.ndarray, dt: float, tuned: Mapping, hz: float = 30.0
) -> dict:
    """dfpipe's estimators, ω (F, N, 3) each, from tracks r (F, N, 4, 3).

    The pose is the least-squares (Kabsch) fit of all four markers. ``tuned``: one row of
    ``TUNED``; hz: the motions' frequency (for ``wingbeat``).
    """
    F, N = r.shape[:2]
    R = so3.procrustes(body, r)
    angles, _ = angular.continuous_euler(R)
    q = angular.continuous_quaternion(R)
    out = {}
    win = int(tuned["dual_window"])
    se = lowess(angles, dt, win, min_points=win)
    sq = lowess(q, dt, win, min_points=win)
    w_e = angular.omega_euler(se.value, se.d1)
    w_q = angular.omega_quaternion(_flat(sq.value, 1), _flat(sq.d1, 1)).reshape(F, N, 3)
    out["dual"] = angular.choose_omega(_flat(w_e, 1), _flat(w_q, 1))[0].reshape(F, N, 3)
    out["tangent"] = so3.omega_tangent(
        q, dt, int(tuned["tangent_window"]), int(tuned["tangent_degree"])
    )
    w_es, _ = so3.omega_euler_spline(angles, dt, gcv_scale=tuned["scale_euler"])
    w_qs, _ = so3.omega_quaternion_spline(q, dt, gcv_scale=tuned["scale_quat"])
    out["euler_spline"], out["quaternion_spline"] = w_es, w_qs
    out["dual_spline"] = angular.choose_omega(_flat(w_es, 1), _flat(w_qs, 1))[0].reshape(F, N, 3)
    out["gated_spline"] = so3.gate_by_pitch(w_es, w_qs, angles[..., 1], cos_min=tuned["cos_min"])[0]
    out["wingbeat"] = wingbeat_omega(R, dt, hz)
    return out


def axis_errors(w: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per repeat and axis, 100 · RMS_t(ω̂ − ω) / RMS_t(ω): w (F, N, 3), ref (F, 3) → (N, 3).

    Frames where either is NaN (none with the default settings; a sample the smoother
    could not fit) are left out of both RMS.
    """
    ref = np.broadcast_to(ref[:, None, :], w.shape)
    ok = np.isfinite(w) & np.isfinite(ref)
    num = np.sum(np.where(ok, (w - ref) ** 2, 0.0), axis=0)
    den = np.sum(np.where(ok, ref**2, 0.0), axis=0)
    return 100.0 * np.sqrt(num / den)


# --- the tables ---------------------------------------------------------------------------


def _rows(table, reference, motion, method, errs, halfwidth_pct, window, published=None):
    """Three rows (one per axis) of the output table from per-repeat errors (N, 3)."""
    n = errs.shape[0]
    std = errs.std(axis=0, ddof=1) if n > 1 else np.zeros(3)
    return [
        {
            "table": table,
            "reference": reference,
            "motion": motion,
            "method": method,
            "axis": AXES[a],
            "error_pct": float(errs[:, a].mean()),
            "error_pct_std": float(std[a]),
            "published_pct": None if published is None else float(published[a]),
            "noise_halfwidth_pct": float(halfwidth_pct),
            "repeats": n,
            "window": window,
            "flagged": reference == "thesis" and (table, motion, AXES[a], method) in FLAGGED_CELLS,
        }
        for a in range(3)
    ]


def _tuned_for(pct: float) -> Mapping:
    key = min(TUNED, key=lambda k: abs(k - pct))
    return TUNED[key]


def _table_rows(table: str, pct: float, table_index: int, motions, cfg: BenchConfig) -> list:
    """All rows of one table: the thesis's five against both references, dfpipe's own
    against the exact ω, for every motion, from one array of repeats per motion."""
    body = cfg.body_markers
    tuned = _tuned_for(pct)
    n = 1 if pct == 0 else cfg.repeats
    published = PUBLISHED.get(table.split("-")[0])
    windows = {"dual": int(tuned["dual_window"]), "tangent": int(tuned["tangent_window"])}
    rows = []
    for mo in motions:
        rng = np.random.default_rng([cfg.seed, table_index, mo.number])
        r = marker_tracks(mo.R, body, n, pct / 100 * cfg.spacing_mm, rng)
        five = thesis_estimators(r, body, cfg.dt, cfg.window, **cfg.lowess_kw)
        for j, k in enumerate(THESIS_METHODS):
            pub = None if published is None else published[mo.number][:, j]
            err_thesis = axis_errors(five[k], mo.thesis_ref)
            rows += _rows(table, "thesis", mo.number, k, err_thesis, pct, cfg.window, pub)
            rows += _rows(table, "true", mo.number, k, axis_errors(five[k], mo.omega), pct,
                          cfg.window)  # fmt: skip
        own = dfpipe_estimators(r, body, cfg.dt, tuned, cfg.f_hz)
        for k in DFPIPE_METHODS:
            rows += _rows(table, "true", mo.number, k, axis_errors(own[k], mo.omega), pct,
                          windows.get(k))  # fmt: skip
    return rows


_MOTIONS: dict[tuple[int, str], Motion] = {}


def _motion(m: int, cfg: BenchConfig) -> Motion:
    """Motion m, built once per process and configuration (a worker reuses it across
    tables; a configuration is known by its repr, as it holds a dict)."""
    key = (m, repr(cfg))
    if key not in _MOTIONS:
        if len(_MOTIONS) >= 5:
            _MOTIONS.clear()
        _MOTIONS[key] = make_motion(m, cfg)
    return _MOTIONS[key]


def _cell_rows(cfg: BenchConfig, ti: int, m: int) -> list:
    """The rows of table ``ti`` (its position in ``cfg.noise_pct``) for motion m."""
    table, pct = list(cfg.noise_pct.items())[ti]
    return _table_rows(table, pct, ti, [_motion(m, cfg)], cfg)


def run_tables(
    cfg: BenchConfig = BenchConfig(),
    *,
    log: Callable[[str], None] | None = None,
    jobs: int = 1,
):
    """Every table × reference × motion × method × axis as a DataFrame (see the module doc).

    Noise is drawn per (table, motion) from ``np.random.default_rng([seed, table, motion])``
    (table: its position in ``cfg.noise_pct``). The noise-free table has one repeat: it is
    deterministic. jobs : worker processes (``parallel.process_pool``) over the (table,
    motion) cells; the result does not depend on it (each cell draws its own noise).
    """
    cells = [(ti, m) for ti in range(len(cfg.noise_pct)) for m in range(1, 6)]
    t0 = time.perf_counter()
    if jobs <= 1:
        done = {c: _cell_rows(cfg, *c) for c in cells}
    else:
        from .parallel import process_pool

        with process_pool(jobs) as pool:
            # the costly (noisy) cells first, so that the last ones to finish are short
            order = sorted(cells, key=lambda c: -list(cfg.noise_pct.values())[c[0]])
            futures = {c: pool.submit(_cell_rows, cfg, *c) for c in order}
            done = {c: futures[c].result() for c in cells}
    if log:
        for table, pct in cfg.noise_pct.items():
            n = 1 if pct == 0 else cfg.repeats
            log(f"table {table}: {n} repeat(s), noise ±{pct:g} %")
        log(f"{len(cells)} table × motion cells in {time.perf_counter() - t0:.1f} s "
            f"({jobs} process{'es' if jobs > 1 else ''})")  # fmt: skip
    df = pd.DataFrame([row for c in cells for row in done[c]])
    df["window"] = df["window"].astype("Int64")
    df["published_pct"] = df["published_pct"].astype("float64")
    return df


def mean_abs_difference(df: pd.DataFrame, table: str) -> float:
    """Mean |ours − published| over a table's thesis-mode cells, flagged cells left out."""
    d = df[(df["table"] == table) & (df["reference"] == "thesis") & ~df["flagged"]]
    return float(np.mean(np.abs(d["error_pct"].to_numpy() - d["published_pct"].to_numpy())))


# --- the report ---------------------------------------------------------------------------

SHORT = {
    "euler": "Euler",
    "rotation_matrix": "RotMat",
    "quaternion": "Quat",
    "markers4": "4 mark",
    "markers3": "3 mark",
}


def true_mode_summary(df: pd.DataFrame, table: str) -> dict:
    """Mean error over motions and axes against the exact ω, per method, for one table, and
    the comparisons the issue asks for: the best dfpipe estimator, the best single thesis
    estimator, and the mean of the best thesis estimator picked per motion."""
    d = df[(df["table"] == table) & (df["reference"] == "true")]
    per_motion = d.groupby(["method", "motion"])["error_pct"].mean().unstack()
    mean = per_motion.mean(axis=1)
    thesis, own = mean[list(THESIS_METHODS)], mean[list(DFPIPE_METHODS)]
    return {
        "mean": mean.to_dict(),
        "best_dfpipe": (own.idxmin(), float(own.min())),
        "best_thesis": (thesis.idxmin(), float(thesis.min())),
        "best_thesis_per_motion": float(per_motion.loc[list(THESIS_METHODS)].min(axis=0).mean()),
    }


def _cell(text: str) -> str:
    return f"{text:>15}"


def format_report(df: pd.DataFrame) -> str:
    """Side-by-side published / ours for the thesis mode, then the true-mode summary."""
    lines = []
    cell = _cell
    for table in [t for t in df["table"].unique() if t in ("4.1", "4.2")]:
        d = df[(df["table"] == table) & (df["reference"] == "thesis")]
        pct = d["noise_halfwidth_pct"].iloc[0]
        lines.append(
            f"Table {table} (thesis mode, noise ±{pct:g} % of the spacing, "
            f"{d['repeats'].iloc[0]} repeat(s)): published / ours, %"
        )
        for m in sorted(d["motion"].unique()):
            lines.append(f"  Motion {m}   " + "".join(cell(SHORT[k]) for k in THESIS_METHODS))
            for ax in AXES:
                parts = []
                for k in THESIS_METHODS:
                    row = d[(d["motion"] == m) & (d["axis"] == ax) & (d["method"] == k)].iloc[0]
                    mark = "*" if row["flagged"] else " "
                    parts.append(cell(f"{row['published_pct']:6.2f}{mark}/{row['error_pct']:6.2f}"))
                lines.append(f"    {ax}        " + "".join(parts))
        mad = mean_abs_difference(df, table)
        n_cells = int((~d["flagged"]).sum())
        lines.append(f"  mean absolute cell difference: {mad:.2f} points over {n_cells} cells")
        if d["flagged"].any():
            lines.append("  * published cell repeats motion 4's (flagged, not in the mean)")
        lines.append("")
    if "4.2-stated" in set(df["table"]):
        lines.append(
            "Table 4.2 at the stated ±10 % noise against the published 4.2: mean absolute "
            f"cell difference {mean_abs_difference(df, '4.2-stated'):.2f} points"
        )
        lines.append("")
    for table in df["table"].unique():
        d = df[(df["table"] == table) & (df["reference"] == "true")]
        pct = d["noise_halfwidth_pct"].iloc[0]
        lines.append(
            f"True mode, table {table} (noise ±{pct:g} %): error against the exact ω, %, "
            "mean over axes"
        )
        lines.append(f"  {'method':<18}" + "".join(f"{'m' + str(m):>8}" for m in range(1, 6))
                     + f"{'mean':>8}")  # fmt: skip
        piv = d.groupby(["method", "motion"])["error_pct"].mean().unstack()
        for k in THESIS_METHODS + DFPIPE_METHODS:
            v = piv.loc[k]
            lines.append(f"  {k:<18}" + "".join(f"{x:8.2f}" for x in v) + f"{v.mean():8.2f}")
        best = piv.loc[list(THESIS_METHODS)].min(axis=0)
        lines.append(
            f"  {'best thesis/motion':<18}" + "".join(f"{x:8.2f}" for x in best)
            + f"{best.mean():8.2f}"
        )  # fmt: skip
        summ = true_mode_summary(df, table)
        (bo, bov), (bt, btv) = summ["best_dfpipe"], summ["best_thesis"]
        lines.append(
            f"  best dfpipe estimator {bo} {bov:.2f} %; best single thesis estimator {bt} "
            f"{btv:.2f} %; best thesis estimator per motion {summ['best_thesis_per_motion']:.2f} %"
        )
        lines.append("")
    return "\n".join(lines)


# --- tuning on separate data ----------------------------------------------------------------


def _tuning_motions(rng: np.random.Generator, n_each: int, cfg: BenchConfig):
    """Random motions of the thesis's two kinds, none of them one of the five: Euler-angle
    tones (f in 27–33 Hz, θ at f or 2f, ψ about 0 or π/2) and body-ω tones (f in 27–33 Hz,
    amplitudes 30–150 rad/s, random phases and start)."""
    t = np.arange(cfg.n_frames) / cfg.fps
    out = []
    for _ in range(n_each):
        f = rng.uniform(27, 33)
        w = 2 * np.pi * f
        amp = rng.uniform([np.pi / 8, np.pi / 20, np.pi / 8], [np.pi / 3, np.pi / 8, np.pi / 4])
        mult = np.array([1.0, rng.choice([1.0, 2.0]), 1.0])
        ph = rng.uniform(0, 2 * np.pi, 3)
        off = np.array([0.0, 0.0, rng.choice([0.0, np.pi / 2])])
        ang = amp * np.sin(mult * w * t[:, None] + ph) + off
        rates = amp * mult * w * np.cos(mult * w * t[:, None] + ph)
        out.append((zyx_to_matrix(*ang.T), omega_from_euler(ang, rates)))
    for _ in range(n_each):
        f = rng.uniform(27, 33)
        a, ph = rng.uniform(30, 150, 3), rng.uniform(0, 2 * np.pi, 3)

        def omega(tt, a=a, ph=ph, f=f):
            return a * np.sin(2 * np.pi * f * np.asarray(tt)[..., None] + ph)

        q = integrate_body_omega(omega, t)
        q0 = rng.normal(size=4)  # a random start: R = R0 · R(t)
        q0 /= np.linalg.norm(q0)
        out.append((_quat_to_matrix(q0) @ _quat_to_matrix(q), omega(t)))
    return out


def tune(
    cfg: BenchConfig = BenchConfig(),
    *,
    n_each: int = 12,
    repeats: int = 30,
    seed: int = TUNE_SEED,
    log: Callable[[str], None] | None = None,
) -> dict[float, dict[str, float]]:
    """Choose dfpipe's estimator settings per noise level on separate data (→ ``TUNED``).

    2·``n_each`` random motions (``_tuning_motions``) with their own noise seeds; for each
    noise level and each estimator, the setting with the least mean error against the
    exact ω over motions, repeats and axes. Also logs the best agreement tolerances of
    ``angular.choose_omega`` for ``dual`` beside those of ``angular.OMEGA_AGREE_ABS/REL``.
    """
    body = cfg.body_markers
    rng = np.random.default_rng([seed, 0])
    motions = _tuning_motions(rng, n_each, cfg)
    grid_tangent = [(5, 2), (5, 3), (5, 4), (7, 3), (7, 4), (7, 5), (9, 4), (9, 5)]
    scales = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0)
    cos_mins = (0.8, 0.9, 0.95)
    result = {}
    for li, pct in enumerate(sorted(set(cfg.noise_pct.values()))):
        n = 1 if pct == 0 else repeats
        acc: dict[tuple, list] = {}
        for mi, (R0, w) in enumerate(motions):
            nrng = np.random.default_rng([seed, 1, li, mi])
            r = marker_tracks(R0, body, n, pct / 100 * cfg.spacing_mm, nrng)
            R = so3.procrustes(body, r)
            angles, _ = angular.continuous_euler(R)
            q = angular.continuous_quaternion(R)
            F, N = R.shape[:2]
            for win in (5, 7, 9):
                se = lowess(angles, cfg.dt, win, min_points=win)
                sq = lowess(q, cfg.dt, win, min_points=win)
                w_e = _flat(angular.omega_euler(se.value, se.d1), 1)
                w_q = angular.omega_quaternion(_flat(sq.value, 1), _flat(sq.d1, 1))
                wd = angular.choose_omega(w_e, w_q)[0].reshape(F, N, 3)
                acc.setdefault(("dual", win), []).append(axis_errors(wd, w).mean())
                if win == 5:  # the agreement tolerances of angular.choose_omega
                    for tol in itertools.product((0.5, 1.0, 2.0, 5.0), (0.05, 0.1, 0.15, 0.25)):
                        wd = angular.choose_omega(w_e, w_q, abs_tol=tol[0], rel_tol=tol[1])[0]
                        err = axis_errors(wd.reshape(F, N, 3), w).mean()
                        acc.setdefault(("agree",) + tol, []).append(err)
            for g in grid_tangent:
                wt = so3.omega_tangent(q, cfg.dt, *g)
                acc.setdefault(("tangent", g), []).append(axis_errors(wt, w).mean())
            we = {s: so3.omega_euler_spline(angles, cfg.dt, gcv_scale=s)[0] for s in scales}
            wq = {s: so3.omega_quaternion_spline(q, cfg.dt, gcv_scale=s)[0] for s in scales}
            for se_, sq_, c in itertools.product(scales, scales, cos_mins):
                wg = so3.gate_by_pitch(we[se_], wq[sq_], angles[..., 1], cos_min=c)[0]
                acc.setdefault(("gated", se_, sq_, c), []).append(axis_errors(wg, w).mean())
        score = {k: float(np.mean(v)) for k, v in acc.items()}

        def best(kind, score=score):
            return min((k for k in score if k[0] == kind), key=score.get)

        d, tg, ga, ag = best("dual"), best("tangent"), best("gated"), best("agree")
        current = ("agree", angular.OMEGA_AGREE_ABS, angular.OMEGA_AGREE_REL)
        if log:
            log(
                f"noise ±{pct:g} %: dual's best tolerances abs {ag[1]:g} rad/s, rel {ag[2]:g} "
                f"({score[ag]:.2f} %; angular's {current[1]:g}, {current[2]:g}: "
                f"{score.get(current, float('nan')):.2f} %)"
            )
        result[pct] = {
            "dual_window": d[1],
            "tangent_window": tg[1][0],
            "tangent_degree": tg[1][1],
            "scale_euler": ga[1],
            "scale_quat": ga[2],
            "cos_min": ga[3],
        }
        if log:
            log(f"noise ±{pct:g} %: {result[pct]} (gated mean {score[ga]:.2f} %)")
    return result


# --- command line -------------------------------------------------------------------------

UNITS = {
    "error_pct": "%",
    "error_pct_std": "%",
    "published_pct": "%",
    "noise_halfwidth_pct": "% of marker spacing",
    "repeats": "1",
    "window": "samples",
}


def run_bench(args: argparse.Namespace) -> int:
    """``dfpipe bench angular-velocity``: run, print the report, write the table; exit code."""
    if args.which != "angular-velocity":
        print(f"dfpipe: error: unknown benchmark {args.which!r}", file=sys.stderr)
        return 2
    if args.repeats < 2:
        print("dfpipe: error: --repeats must be at least 2", file=sys.stderr)
        return 2
    cfg = replace(BenchConfig(), repeats=int(args.repeats), seed=int(args.seed))
    t0 = time.perf_counter()
    jobs = default_jobs() if args.jobs is None else int(args.jobs)
    if jobs < 1:
        print("dfpipe: error: --jobs must be at least 1", file=sys.stderr)
        return 2
    df = run_tables(cfg, log=lambda msg: print(msg, file=sys.stderr), jobs=jobs)
    elapsed = time.perf_counter() - t0
    print(format_report(df))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    params = {k: v for k, v in asdict(cfg).items()}
    params["tuned"] = {str(k): v for k, v in TUNED.items()}
    params["methods"] = METHOD_NOTES
    params["seconds"] = round(elapsed, 2)
    write_table(
        out / "angular_velocity.parquet",
        df,
        units=UNITS,
        stage="bench-angular-velocity",
        params=params,
        extra={
            "mean_abs_difference": {t: mean_abs_difference(df, t) for t in cfg.noise_pct},
            "true_mode": {t: true_mode_summary(df, t) for t in cfg.noise_pct},
        },
    )
    print(f"{len(df)} rows → {out / 'angular_velocity.parquet'} ({elapsed:.1f} s)")
    return 0
