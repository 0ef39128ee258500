"""Body stage adapter: points3d + anatomy + centre-of-mass files → body.parquet.

Reads the y-frame tracks from points3d.parquet, puts the anatomy and hang files in the lab
frame (``triangulation.lab_points``), and hands arrays to ``dfpipe.pipeline.body``:

1. the template (y-frame and landmarks in the y-frame's own frame) from the anatomy frames;
2. the centre of mass in the y-frame from the hangs, or ``com_in_yframe``;
3. the raw per-frame pose (rigid fit of the template to the y-frame points);
4. the wingbeat frequency when ``[trial] wingbeat_hz`` is absent (``wingbeat``), from the
   wing markers in the y-frame (their motion relative to the body) or, without wings or
   when they give no estimate (every wing marker NaN, say; a warning and the summary's
   ``wingbeat_wing_markers_failed`` say why), from the body's own oscillation (its angular
   velocity);
5. the pose series smoothed → body.parquet: by default (``[smoothing] body_method =
   "wingbeat"``) local fits of a cubic plus wingbeat harmonics (``harmonic``), window and
   harmonics chosen by GCV on the raw quaternion (orientation) and the raw centre of mass;
   ``"lowess"``: the thesis's LOWESS over ``body_window`` wingbeats.

Skipped when the trial has no y-frame or no ``[anatomy]``. Without ``[center_of_mass]``
the orientation is still reported, and com_* are NaN (with a warning).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from .. import angular
from ..angular import continuous_quaternion, omega_quaternion
from ..body import (
    COLLINEAR_RTOL,
    BodyKinematics,
    ComFit,
    Template,
    WingbeatSmoothing,
    anatomy_template,
    body_kinematics,
    body_pose,
    com_from_hangs,
    fit_rigid,
    landmarks_spread,
)
from ..config import TrialConfig
from ..errors import TrialError
from ..harmonic import (
    HARMONICS,
    WINDOWS_WINGBEATS,
    Choice,
    choose,
    choose_many,
    release_solvers,
)
from ..parallel import release_memory
from ..runner import Context, Stage, StageResult, Table
from ..smoothing import lowess, window_samples
from ..wingbeat import BAND_HZ, WingbeatEstimate, estimate_wingbeat
from .triangulation import lab_points, nan_runs

__all__ = ["STAGE", "Measured", "load_points", "measure", "points_array"]

# The median of χ² with 3 degrees of freedom over 3: a 3-point rigid fit leaves 3K − 6 = 3
# residual degrees of freedom, so rms² = σ² χ²₃ / 3 per frame (K = 3 points).
_CHI2_3_MEDIAN_OVER_3 = 2.36597 / 3.0

COLUMNS = (
    "frame",
    "time_s",
    "com_x",
    "com_y",
    "com_z",
    "com_vx",
    "com_vy",
    "com_vz",
    "com_ax",
    "com_ay",
    "com_az",
    "yaw_deg",
    "pitch_deg",
    "roll_deg",
    "euler_branch",
    "qw",
    "qx",
    "qy",
    "qz",
    "omega_x",
    "omega_y",
    "omega_z",
    "omega_source",
    "alpha_x",
    "alpha_y",
    "alpha_z",
)


def _units(length: str) -> dict[str, str]:
    xyz = "xyz"
    return {
        "frame": "frame",
        "time_s": "s",
        **{f"com_{a}": length for a in xyz},
        **{f"com_v{a}": f"{length}/s" for a in xyz},
        **{f"com_a{a}": f"{length}/s^2" for a in xyz},
        **{f"{a}_deg": "deg" for a in ("yaw", "pitch", "roll")},
        **{f"q{a}": "1" for a in "wxyz"},
        **{f"omega_{a}": "rad/s" for a in xyz},
        **{f"alpha_{a}": "rad/s^2" for a in xyz},
    }


POINT_COLUMNS = ("frame", "time_s", "point", "x", "y", "z")
"""The columns of points3d.parquet that ``points_array`` needs."""


def load_points(ctx: Context) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """points3d.parquet → ``points_array``'s frames, time_s and xyz, the table itself
    dropped (read uncached, ``keep=False``) and its memory, which Arrow's pool and glibc's
    heap would keep, handed back before returning: at 100,000 frames it is 190 MB beside
    the 94 MB of xyz."""
    out = points_array(ctx.table("points3d.parquet", POINT_COLUMNS, keep=False))
    release_memory()
    return out


def points_array(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """points3d.parquet (frame × marker rows) → frames (F,), time_s (F,), xyz (F, P, 3).

    Point p (1-based) is xyz[:, p − 1]; a point missing from a frame's rows is NaN.
    """
    fr = df["frame"].to_numpy()
    if len(fr) and (fr[1:] >= fr[:-1]).all():  # as the stage writes it: no sort needed
        new = np.r_[True, fr[1:] != fr[:-1]]
        frames, fi = fr[new], np.cumsum(new) - 1
    else:
        frames, fi = np.unique(fr, return_inverse=True)
    pt = df["point"].to_numpy() - 1
    P = int(pt.max()) + 1 if len(df) else 0
    xyz = np.full((len(frames), P, 3), np.nan)
    for a, axis in enumerate("xyz"):  # column by column: no (rows, 3) copy of the table
        xyz[fi, pt, a] = df[axis].to_numpy(dtype=float)
    time_s = np.full(len(frames), np.nan)
    time_s[fi] = df["time_s"].to_numpy(dtype=float)
    return frames, time_s, xyz


@dataclass(frozen=True)
class Measured:
    """Everything before smoothing: the template, the centre of mass and the raw pose.

    frames, time_s : (F,); points : (F, P, 3) every tracks point (lab; point p is index
    p − 1); yframe : (F, 3, 3) the observed y-frame points; template : from the anatomy
    frames; com_yframe (3,) or None; com_fit : the hang fit (hangs only); R_LB (F, 3, 3),
    com (F, 3) lab, fit_rms (F,): the raw pose, NaN in frames without one.
    """

    frames: np.ndarray
    time_s: np.ndarray
    points: np.ndarray
    yframe: np.ndarray
    template: Template
    com_yframe: np.ndarray | None
    com_fit: ComFit | None
    R_LB: np.ndarray
    com: np.ndarray
    fit_rms: np.ndarray


def _template(ctx: Context) -> Template:
    an = ctx.config.anatomy
    pts, _ = lab_points(ctx, an.file, an.is_3d)
    idx = np.array([*an.yframe, an.front_left, an.front_right, an.rear]) - 1
    try:
        template = anatomy_template(pts[:, idx[:3]], pts[:, idx[3:]])
    except ValueError as exc:
        raise TrialError(an.file, "[anatomy]", str(exc)) from exc
    spread = landmarks_spread(*template.landmarks[:3])
    if not spread >= COLLINEAR_RTOL:
        raise TrialError(
            an.file,
            "[anatomy] front_left, front_right, rear",
            f"the landmarks are (nearly) on one line (rear point {spread:.2g} of their size "
            f"from the line front_left–front_right, need ≥ {COLLINEAR_RTOL:g}): they define "
            "no body axes; check the point numbers",
        )
    return template


def _com(ctx: Context, template: Template) -> tuple[np.ndarray | None, ComFit | None]:
    com = ctx.config.center_of_mass
    if com is None:
        ctx.warn("no [center_of_mass] in trial.toml: com_* are NaN")
        return None, None
    if com.com_in_yframe is not None:
        return np.asarray(com.com_in_yframe, dtype=float), None
    pts, _ = lab_points(ctx, com.file, com.is_3d)
    yf = pts[:, np.array(com.yframe) - 1]
    hangs = [(yf[h.frames[0] - 1 : h.frames[1]], h.hang_from) for h in com.hangs]
    try:
        fit = com_from_hangs(template.yframe, hangs)
    except ValueError as exc:
        raise TrialError(com.file, "[center_of_mass] hangs", str(exc)) from exc
    return fit.com, fit


def measure(ctx: Context) -> Measured:
    """The raw pose of every flight frame (no smoothing), from the trial and points3d."""
    cfg = ctx.config
    frames, time_s, pts = load_points(ctx)
    yframe = pts[:, np.array(cfg.yframe) - 1]
    template = _template(ctx)
    com_yframe, com_fit = _com(ctx, template)
    R_LB, com, rms = body_pose(yframe, template, com_yframe)
    return Measured(frames, time_s, pts, yframe, template, com_yframe, com_fit, R_LB, com, rms)


_FROM_WINGS = "wing markers relative to the body"
_FROM_BODY = "the body's angular velocity"


def _wing_motion(m: Measured, wing_pts: list[int]) -> np.ndarray:
    """(F, M, 3) wing markers in the y-frame: the flapping without the flight's own motion."""
    R_LY, t, _ = fit_rigid(m.template.yframe, m.yframe)
    return np.einsum("fji,fkj->fki", R_LY, m.points[:, np.array(wing_pts) - 1] - t[:, None])


def _body_rate(cfg: TrialConfig, m: Measured) -> np.ndarray:
    """(F, 3) the body's angular velocity, rad/s, for the wingbeat of its oscillation.

    Differentiating lifts the wingbeat above the manoeuvre. ω from the quaternion under a
    light LOWESS that passes the whole band (0.8 periods of its top), so the noise above it
    goes.
    """
    hi = min(BAND_HZ[1], 0.45 * cfg.fps)
    n = 0.8 * cfg.fps / hi
    q = continuous_quaternion(m.R_LB)
    if n >= 7:
        sm = lowess(q, 1.0 / cfg.fps, window_samples(0.8, cfg.fps, hi))
        return omega_quaternion(sm.value, sm.d1)
    return omega_quaternion(q[:-1], np.diff(q, axis=0) * cfg.fps)


def _wingbeat(ctx: Context, m: Measured) -> tuple[float, str, WingbeatEstimate | None, str | None]:
    """(Hz, source, estimate or None, why the wing markers gave no estimate or None).

    ``[trial] wingbeat_hz`` when given; else estimated from the wing markers when the trial
    has wings, and from the body's angular velocity without wings or when the wing markers
    give no estimate (every wing marker NaN, say): a warning then says why, and the source
    says "(the wing markers gave none)". TrialError when neither gives one.
    """
    cfg = ctx.config
    if cfg.wingbeat_hz is not None:
        return cfg.wingbeat_hz, "trial.toml", None, None
    wing_pts = sorted(p for w in cfg.wings.values() for p in w.marker_names())
    est, source, wings_failed = None, _FROM_WINGS, None
    if wing_pts:
        est = estimate_wingbeat(_wing_motion(m, wing_pts), cfg.fps)
        if not est:
            wings_failed = est.reason
            ctx.warn(
                f"wingbeat: no estimate from the {_FROM_WINGS} ({wings_failed}); "
                f"estimating it from {_FROM_BODY} instead"
            )
    if not est:  # no wings (None), or they gave no estimate
        est, source = estimate_wingbeat(_body_rate(cfg, m), cfg.fps), _FROM_BODY
    if not est:
        tried = f"from {_FROM_BODY}: {est.reason}"
        if wings_failed is not None:
            tried = f"from the {_FROM_WINGS} ({wings_failed}) nor {tried}"
        raise TrialError(
            cfg.toml_path,
            "[trial] wingbeat_hz",
            f"absent, and it could not be estimated {tried}; give it",
        )
    how = f"estimated from {source}"
    if wings_failed is not None:
        how += " (the wing markers gave none)"
    ctx.progress(
        f"wingbeat {est.hz:.3f} Hz {how} "
        f"({est.explained:.0%} of the variance, {est.n_periods:.1f} wingbeats)"
    )
    return est.hz, how, est, wings_failed


def _choices(cfg: TrialConfig, m: Measured, hz: float) -> tuple[Choice, Choice | None]:
    """GCV's window and harmonics for the orientation (raw sign-continuous quaternion)
    and the centre of mass (None without one). ValueError when no candidate fits."""
    dt = 1.0 / cfg.fps
    wins = np.maximum(np.round(np.asarray(WINDOWS_WINGBEATS) * cfg.fps / hz), 7)
    q = continuous_quaternion(m.R_LB)
    if not np.isfinite(m.com).any():
        return choose(q, dt, hz, wins, HARMONICS), None
    orient, com = choose_many([q, m.com], dt, hz, wins, HARMONICS)
    return orient, com


def _smooth(
    ctx: Context, m: Measured, hz: float
) -> tuple[BodyKinematics, int, dict[str, Any], dict[str, Any]]:
    """The smoothed kinematics, the orientation window (samples), and what the summary
    and the settled params record of the method."""
    cfg = ctx.config
    dt = 1.0 / cfg.fps
    lowess_window = window_samples(cfg.body_window, cfg.fps, hz)
    method = cfg.body_method
    info: dict[str, Any] = {"body_method": method}
    if method == "wingbeat":
        try:
            orient, com = _choices(cfg, m, hz)
        except ValueError as exc:
            ctx.warn(f"wingbeat smoothing: {exc}; the pose is smoothed by LOWESS instead")
            method = info["body_method"] = "lowess"
    if method == "lowess":
        kin = body_kinematics(m.R_LB, m.com, dt, lowess_window)
        info["body_window_samples"] = lowess_window
        return kin, lowess_window, info, dict(info)
    com = com or orient
    ws = WingbeatSmoothing(hz, orient.window, orient.harmonics, com.window, com.harmonics)
    kin = body_kinematics(m.R_LB, m.com, dt, lowess_window, wingbeat=ws)
    settled = {
        "body_method": "wingbeat",
        "body_window_samples": ws.window,
        "body_harmonics": ws.harmonics,
        "com_window_samples": ws.com_window,
        "com_harmonics": ws.com_harmonics,
    }
    info |= settled
    info["body_window_wingbeats_chosen"] = round(ws.window * hz / cfg.fps, 3)
    info["com_window_wingbeats_chosen"] = round(ws.com_window * hz / cfg.fps, 3)
    # The noise GCV saw: the residual of the chosen fit. Per-component quaternion noise n
    # is a rotation noise of 4n rad per frame (3 tangent dof of 2·δq over 4 components).
    info["pose_noise_deg_estimated"] = round(float(np.degrees(4.0 * orient.noise)), 4)
    if np.isfinite(m.com).any():
        info["com_noise_estimated"] = round(float(com.noise), 6)
    return kin, ws.window, info, settled


def _marker_noise(m: Measured) -> float | None:
    """σ per coordinate of the y-frame markers, from the rigid fits' residuals (the
    median, for robustness against the odd bad frame)."""
    r2 = m.fit_rms[np.isfinite(m.fit_rms)] ** 2
    if r2.size == 0:
        return None
    return float(np.sqrt(np.median(r2) / _CHI2_3_MEDIAN_OVER_3))


def _rounded_deg(rad: np.ndarray) -> Any:
    """rad → degrees rounded for the manifest (None for NaN: one anatomy frame)."""
    deg = np.round(np.degrees(np.asarray(rad, dtype=float)), 4)
    if deg.ndim == 0:
        return float(deg) if np.isfinite(deg) else None
    return [float(d) if np.isfinite(d) else None for d in deg]


def _table(m: Measured, k: BodyKinematics) -> pd.DataFrame:
    deg = np.degrees(k.euler)
    has_pose = np.isfinite(k.euler).all(axis=1)
    has_omega = np.isfinite(k.omega).all(axis=1)
    cols: dict[str, Any] = {"frame": m.frames.astype("int64"), "time_s": m.time_s}
    for i, a in enumerate("xyz"):
        cols[f"com_{a}"] = k.com[:, i]
    for i, a in enumerate("xyz"):
        cols[f"com_v{a}"] = k.com_vel[:, i]
    for i, a in enumerate("xyz"):
        cols[f"com_a{a}"] = k.com_acc[:, i]
    cols |= {"yaw_deg": deg[:, 0], "pitch_deg": deg[:, 1], "roll_deg": deg[:, 2]}
    cols["euler_branch"] = np.where(
        has_pose, np.where(k.mirrored, "mirrored", "natural"), None
    ).astype(object)
    for i, a in enumerate("wxyz"):
        cols[f"q{a}"] = k.quat[:, i]
    for i, a in enumerate("xyz"):
        cols[f"omega_{a}"] = k.omega[:, i]
    cols["omega_source"] = np.where(
        has_omega, np.where(k.use_quaternion, "quaternion", "euler"), None
    ).astype(object)
    for i, a in enumerate("xyz"):
        cols[f"alpha_{a}"] = k.alpha[:, i]
    df = pd.DataFrame(cols)
    return df[list(COLUMNS)]


def _pose_gap_warnings(ctx: Context, m: Measured) -> int:
    missing = ~np.isfinite(m.R_LB).all(axis=(1, 2))
    runs = nan_runs(missing)
    if runs:
        a, b = max(runs, key=lambda r: r[1] - r[0])
        ctx.warn(
            f"no pose in {int(missing.sum())} frames ({len(runs)} "
            f"gap{'s' if len(runs) > 1 else ''}, longest frames {m.frames[a]}–{m.frames[b - 1]}):"
            " a y-frame point is missing → NaN"
        )
    return int(missing.sum())


def compute(ctx: Context) -> StageResult:
    cfg = ctx.config
    m = measure(ctx)
    n_missing = _pose_gap_warnings(ctx, m)
    hz, hz_source, est, hz_fallback = _wingbeat(ctx, m)
    # Every tracks point was for the wingbeat estimate only (94 MB at 100k frames × 39).
    m = dataclasses.replace(m, points=m.points[:, :0])
    kin, window, info, smoothing = _smooth(ctx, m, hz)
    df = _table(m, kin)
    # The smoothed pose is NaN also where a window holds too few measured poses (next to
    # gaps): the count users see is that of the table, and the difference gets a warning.
    n_nan = int(df["yaw_deg"].isna().sum())
    if n_nan > n_missing:
        ctx.warn(
            f"pose NaN in {n_nan - n_missing} more frames next to gaps: fewer measured poses "
            f"than a fit needs in the {window}-sample smoothing window"
        )

    has_omega = np.isfinite(kin.omega).all(axis=1)
    n_quat = int(np.count_nonzero(kin.use_quaternion & has_omega))
    summary: dict[str, Any] = {
        "frames": len(df),
        "frames_without_pose": n_nan,
        "frames_without_measured_pose": n_missing,
        "wingbeat_hz": round(float(hz), 4),
        "wingbeat_source": hz_source,
        "body_window_wingbeats": cfg.body_window,
        **info,
        "anatomy_frames_used": m.template.n_frames,
        "template_rms": round(m.template.rms, 6),
        # The anatomy frames' noise floor: every frame's orientation shares this error.
        "template_rotation_se_deg": _rounded_deg(m.template.rotation_se),
        "template_orientation_se_deg": _rounded_deg(np.sqrt(np.sum(m.template.rotation_se**2))),
        "yframe_fit_rms_median": float(np.nanmedian(m.fit_rms)) if n_missing < len(df) else None,
        "marker_noise_estimated": _marker_noise(m),
        "com_source": (
            None if m.com_yframe is None else "hangs" if m.com_fit is not None else "com_in_yframe"
        ),
        "com_in_yframe": None if m.com_yframe is None else m.com_yframe.round(6).tolist(),
        "omega_source_frames": {
            "euler": int(np.count_nonzero(has_omega)) - n_quat,
            "quaternion": n_quat,
        },
        "omega_agree": {"abs_rad_s": angular.OMEGA_AGREE_ABS, "rel": angular.OMEGA_AGREE_REL},
        "mirrored_frames": int(np.count_nonzero(kin.mirrored)),
    }
    if hz_fallback is not None:
        summary["wingbeat_wing_markers_failed"] = hz_fallback
    if est is not None:
        summary["wingbeat_explained"] = round(est.explained, 4)
        summary["wingbeat_n_periods"] = round(est.n_periods, 2)
    if m.com_fit is not None:
        summary["hang_line_distances"] = m.com_fit.distances.round(6).tolist()
        summary["hang_frames_used"] = m.com_fit.n_frames.tolist()
        summary["hang_spread_deg"] = round(m.com_fit.spread_deg, 3)
    settled: dict[str, Any] = {
        "wingbeat_hz": float(hz),
        "wingbeat_source": hz_source,
        **smoothing,
    }
    if m.com_yframe is not None:
        settled["com_in_yframe"] = m.com_yframe.tolist()
    release_solvers()
    return StageResult(
        {"body.parquet": Table(df, _units(cfg.units))}, summary=summary, params=settled
    )


def _inputs(cfg: TrialConfig) -> list:
    files = []
    if cfg.anatomy is not None:
        files.append(cfg.anatomy.file)
    if cfg.center_of_mass is not None and cfg.center_of_mass.file is not None:
        files.append(cfg.center_of_mass.file)
    return files


def _params(cfg: TrialConfig) -> dict:
    an, com = cfg.anatomy, cfg.center_of_mass
    return {
        "fps": cfg.fps,
        "units": cfg.units,
        "wingbeat_hz": cfg.wingbeat_hz,
        "body_window": cfg.body_window,
        "body_method": cfg.body_method,
        "yframe": list(cfg.yframe),
        "wing_markers": sorted(p for w in cfg.wings.values() for p in w.marker_names()),
        "anatomy": None
        if an is None
        else {
            "yframe": list(an.yframe),
            "front_left": an.front_left,
            "front_right": an.front_right,
            "rear": an.rear,
            "is_3d": an.is_3d,
        },
        "center_of_mass": None
        if com is None
        else {
            "yframe": list(com.yframe),
            "hangs": [{"frames": list(h.frames), "hang_from": h.hang_from} for h in com.hangs],
            "com_in_yframe": None if com.com_in_yframe is None else list(com.com_in_yframe),
            "is_3d": com.is_3d,
        },
        "outlier_px": cfg.outlier_px,
        # The dual-ω rule's tolerances are tuned elsewhere: a change must invalidate reuse.
        "omega_agree_abs": angular.OMEGA_AGREE_ABS,
        "omega_agree_rel": angular.OMEGA_AGREE_REL,
    }


def _skip(cfg: TrialConfig) -> str | None:
    if cfg.tracks is None:
        return "no [tracks] in trial.toml"
    if not cfg.yframe:
        return "no y-frame ([markers] yframe absent or empty)"
    if cfg.anatomy is None:
        return "no [anatomy] in trial.toml (the body axes come from its landmarks)"
    return None


STAGE = Stage(
    version=3,
    name="body",
    outputs=("body.parquet",),
    compute=compute,
    inputs=_inputs,
    params=_params,
    skip=_skip,
    requires=("triangulation",),
)
