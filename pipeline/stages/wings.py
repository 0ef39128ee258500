"""Wings stage adapter: points3d + body pose → hinges, stroke planes, wing angles.

Reads ``points3d.parquet`` (the wing markers in the lab) and ``body.parquet`` (per frame the
centre of mass com_x/y/z and R_LB as the quaternion qw, qx, qy, qz), and writes

- ``hinges.parquet``: one row per wing, the hinge in the real body frame (a right hinge has
  y < 0), the sphere fit's RMS, and how well the motion determines it;
- ``stroke_planes.parquet``: one row per pair (fore, hind) with a wing in trial.toml;
- ``wings.parquet``: frame × wing × station, stroke/deviation/pitch (deg, unwrapped) and
  their rates (deg/s) from the local-cubic LOWESS over ``[smoothing] wing_window``
  wingbeats; the wingbeat is ``[trial] wingbeat_hz`` or, when absent, estimated from the
  stroke angles (``wingbeat.estimate_wingbeat``).

The math is in ``dfpipe.pipeline.hinge``, ``.wings`` and ``.strokeplane``; this module only
moves tables in and out and turns per-frame trouble into manifest warnings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..config import STATIONS, WINGS, TrialConfig, WingConfig
from ..hinge import MIN_SPREAD, HingeFit, fit_hinge
from ..io import string_column
from ..parallel import thread_map
from ..runner import Context, Stage, StageResult, Table
from ..smoothing import lowess, window_samples
from ..strokeplane import StrokePlaneFit, fit_stroke_plane
from ..wingbeat import estimate_wingbeat
from ..wings import lab_to_body, mirror, pose_from_quaternion, unwrap, wing_angles, wing_frames
from . import body as body_stage
from .triangulation import nan_runs

__all__ = ["PAIRS", "STAGE", "WingsResult", "compute_wings"]

PAIRS = {"fore": ("LF", "RF"), "hind": ("LH", "RH")}
ANGLES = ("stroke", "deviation", "pitch")


@dataclass(frozen=True)
class WingsResult:
    """Everything the stage computes, as arrays (the tables are built from it).

    hinges : wing → HingeFit in the wing's own (mirrored, for right wings) coordinates.
    planes : pair → StrokePlaneFit. frames : wing → station → (F, 3, 3) first wing frames.
    angles : wing → station → (F, 3) unwrapped (stroke, deviation, pitch), deg.
    """

    hinges: dict[str, HingeFit]
    planes: dict[str, StrokePlaneFit]
    frames: dict[str, dict[str, np.ndarray]]
    angles: dict[str, dict[str, np.ndarray]]


def _layout(wing: WingConfig) -> tuple[list[int], dict, tuple | None, list[int]]:
    """Point numbers of a wing → (points, stations as columns, span columns, anchor columns)."""
    if wing.span is not None:
        return list(wing.span), {}, (0, 1), [1]
    points, stations = [], {}
    for st in STATIONS:
        if st in wing.stations:
            stations[st] = tuple(range(len(points), len(points) + 3))
            points += list(wing.stations[st])
    return points, stations, None, [ix[0] for ix in stations.values()]


def _pair_hinges(
    present: list[str], wings: dict[str, WingConfig], own: dict[str, np.ndarray], symmetry: bool
) -> dict[str, HingeFit]:
    """wing → HingeFit for the wings of one pair, in their own (mirrored, for right wings)
    coordinates.

    own : wing → (F, K, 3) markers, right wings already mirrored. With ``symmetry`` and both
    wings present the pair is fitted as one: the left markers and the mirrored right ones
    share one centre (each marker keeps its own radius), so both hinges are that centre,
    mirror images of each other about the body x–z plane.
    """
    if symmetry and len(present) == 2:
        K = own[present[0]].shape[1]
        anchor = _layout(wings[present[0]])[3]
        joint = fit_hinge(
            np.concatenate([own[w] for w in present], axis=1),
            anchor=[*anchor, *(K + a for a in _layout(wings[present[1]])[3])],
        )
        return dict.fromkeys(present, joint)
    return {w: fit_hinge(own[w], anchor=_layout(wings[w])[3]) for w in present}


def _hinge_note(name: str, fit: HingeFit) -> str | None:
    if not fit:
        return f"{name}: no hinge fit ({fit.reason}) → NaN"
    if fit.planar:
        axis = mirror(fit.weak_axis) if name[0] == "R" else fit.weak_axis
        return (
            f"{name}: wing motion too planar to fix the hinge along the stroke axis "
            f"(spread {fit.spread:.3f} < {MIN_SPREAD}, weak axis "
            f"{np.round(axis, 3).tolist()} in body coordinates); along that axis the "
            "hinge is placed where the leading-edge line meets it"
        )
    return None


def _pair(
    present: list[str], wings: dict[str, WingConfig], own: dict[str, np.ndarray], symmetry: bool
) -> tuple[dict[str, HingeFit], StrokePlaneFit, dict, dict]:
    """One pair's hinges, stroke plane, first wing frames and angles (see compute_wings)."""
    hinges = _pair_hinges(present, wings, own, symmetry)
    frames: dict[str, dict[str, np.ndarray]] = {}
    for name in present:
        _, stations, span, _ = _layout(wings[name])
        frames[name] = wing_frames(
            own[name],
            hinges[name].centre,
            stations=stations or None,
            span=span if not stations else None,
        )
    plane = fit_stroke_plane([R for w in present for R in frames[w].values()])
    angles = {
        w: {
            st: np.degrees(unwrap(wing_angles(R, plane.gamma, plane.beta, plane.eta)))
            for st, R in frames[w].items()
        }
        for w in present
    }
    return hinges, plane, frames, angles


def compute_wings(
    wings: dict[str, WingConfig], markers: dict[str, np.ndarray], *, hinge_symmetry: bool = False
) -> tuple[WingsResult, list[str]]:
    """Hinges, stroke planes and wing angles from body-frame markers (pure: arrays in, out).

    wings : the trial's wings (name → WingConfig); markers : name → (F, K, 3) the wing's
    markers in the real body frame, in ``_layout`` order. hinge_symmetry : fit each pair's
    hinges as one, mirrored about the body x–z plane (``[wings] hinge_symmetry``). Returns
    the result and warnings. The pairs are independent and are computed in threads (numpy
    releases the GIL in their array work).
    """
    own = {n: markers[n] if n[0] == "L" else mirror(markers[n]) for n in wings}
    pairs = {
        pair: present
        for pair, members in PAIRS.items()
        if (present := [w for w in members if w in wings])
    }
    done = dict(
        zip(
            pairs,
            thread_map(
                lambda present: _pair(present, wings, own, hinge_symmetry), list(pairs.values())
            ),
            strict=True,
        )
    )
    # Every per-wing result in the order of ``wings`` (the order of the tables' rows).
    hinges_of, frames_of, angles_of = {}, {}, {}
    for pair_hinges, _, pair_frames, pair_angles in done.values():
        hinges_of |= pair_hinges
        frames_of |= pair_frames
        angles_of |= pair_angles
    hinges = {w: hinges_of[w] for w in wings}
    frames = {w: frames_of[w] for w in wings}
    angles = {w: angles_of[w] for w in wings}
    planes = {pair: plane for pair, (_, plane, _, _) in done.items()}
    warnings = [note for w in wings if (note := _hinge_note(w, hinges[w]))]
    warnings += [
        f"{p} stroke plane: no fit ({pl.reason}) → NaN" for p, pl in planes.items() if not pl
    ]
    return WingsResult(hinges, planes, frames, angles), warnings


def _lab_points(
    pts_frames: np.ndarray, xyz: np.ndarray, frames: np.ndarray, points: list[int]
) -> np.ndarray:
    """points3d as ``body.points_array`` gives it (frames (F'), xyz (F', P, 3), point p at
    p − 1) → (F, max point, 3) lab positions at ``frames``, NaN where absent."""
    if np.array_equal(pts_frames, frames) and xyz.shape[1] >= max(points, default=0):
        return xyz  # the body's frames are the points' (as the stages write them)
    out = np.full((len(frames), max(xyz.shape[1], *points, 0), 3), np.nan)
    i = np.searchsorted(pts_frames, frames)
    inside = i < len(pts_frames)
    inside[inside] = pts_frames[i[inside]] == frames[inside]
    out[inside, : xyz.shape[1]] = xyz[i[inside]]
    return out


def _gap_note(frames: np.ndarray, label: str, missing: np.ndarray) -> str:
    runs = nan_runs(missing)
    a, b = max(runs, key=lambda r: r[1] - r[0])
    return (
        f"{label}: NaN in {int(missing.sum())} of {len(missing)} frames (markers or body pose "
        f"missing; longest gap frames {frames[a]}–{frames[b - 1]})"
    )


def _wingbeat(ctx: Context, stroke: np.ndarray) -> tuple[float | None, str]:
    cfg = ctx.config
    if cfg.wingbeat_hz is not None:
        return cfg.wingbeat_hz, "trial.toml"
    est = estimate_wingbeat(stroke, cfg.fps)
    if not est:
        ctx.warn(f"no wingbeat frequency from the stroke angle ({est.reason}); rates NaN")
        return None, "none"
    ctx.progress(f"wingbeat {est.hz:.2f} Hz from the stroke angle")
    return est.hz, "stroke angle"


def _hinge_table(res: WingsResult) -> pd.DataFrame:
    rows = []
    for w, h in res.hinges.items():
        c = mirror(h.centre) if w[0] == "R" else h.centre  # back to the real body frame
        rows.append(
            {
                "wing": w,
                "x": float(c[0]),
                "y": float(c[1]),
                "z": float(c[2]),
                "rms": h.rms,
                "n_samples": h.n_samples,
                "spread": h.spread,
                "planar": bool(h.planar),
            }
        )
    return pd.DataFrame(rows)


def _plane_table(res: WingsResult) -> pd.DataFrame:
    return pd.DataFrame(
        [
            {
                "pair": pair,
                "gamma_deg": float(np.degrees(p.gamma)),
                "beta_deg": float(np.degrees(p.beta)),
                "eta_deg": float(np.degrees(p.eta)),
                "rms_deviation_deg": float(np.degrees(p.rms_deviation)),
                "n_samples": p.n_samples,
            }
            for pair, p in res.planes.items()
        ]
    )


def _wing_table(
    frames: np.ndarray, time_s: np.ndarray, series: list, deg: np.ndarray, rates: np.ndarray
) -> pd.DataFrame:
    """frame × wing × station rows, frame-major, wings in LF, RF, LH, RH order (stations in
    the order of ``series`` within a wing). frames ascending; deg, rates (F, S, 3)."""
    order = {w: i for i, w in enumerate(WINGS)}
    perm = sorted(range(len(series)), key=lambda j: order[series[j][0]])  # stable
    F, S = len(frames), len(perm)
    wings = list(dict.fromkeys(series[j][0] for j in perm))
    stations = list(dict.fromkeys(series[j][1] for j in perm))
    cols = {
        "frame": np.repeat(frames, S),
        "time_s": np.repeat(time_s, S),
        "wing": string_column(wings, np.tile([wings.index(series[j][0]) for j in perm], F)),
        "station": string_column(
            stations, np.tile([stations.index(series[j][1]) for j in perm], F)
        ),
    }
    cols |= {f"{n}_deg": deg[:, perm, i].ravel() for i, n in enumerate(ANGLES)}
    cols |= {f"{n}_rate": rates[:, perm, i].ravel() for i, n in enumerate(ANGLES)}
    return pd.DataFrame(cols)


def compute(ctx: Context) -> StageResult:
    cfg = ctx.config
    body = ctx.table("body.parquet").sort_values("frame", kind="stable")
    frames = body["frame"].to_numpy()
    time_s = body["time_s"].to_numpy()
    com = body[["com_x", "com_y", "com_z"]].to_numpy(dtype=float)
    R_LB = pose_from_quaternion(body[["qw", "qx", "qy", "qz"]].to_numpy(dtype=float))
    pts_frames, _, xyz = body_stage.load_points(ctx)
    if np.isfinite(R_LB).all(axis=(1, 2)).any() and not np.isfinite(com).any():
        ctx.warn(
            "no centre of mass (trial.toml has no [center_of_mass]): the body frame has no "
            "origin, so hinges and wing angles are NaN; give the hangs or com_in_yframe"
        )

    lab = _lab_points(
        pts_frames, xyz, frames, [p for w in cfg.wings.values() for p in _layout(w)[0]]
    )
    del xyz
    markers = {
        name: lab_to_body(lab[:, np.subtract(_layout(wing)[0], 1)], com, R_LB)
        for name, wing in cfg.wings.items()
    }
    del lab
    res, notes = compute_wings(dict(cfg.wings), markers, hinge_symmetry=cfg.hinge_symmetry)
    for n in notes:
        ctx.warn(n)

    series = [(w, st) for w, by_st in res.angles.items() for st in by_st]
    deg = np.stack([res.angles[w][st] for w, st in series], axis=1)  # (F, S, 3)
    hz, hz_source = _wingbeat(ctx, deg[..., 0])
    rates = np.full_like(deg, np.nan)
    window = None
    if hz is not None and len(frames) >= 7:
        window = window_samples(cfg.wing_window, cfg.fps, hz)
        if cfg.smooth_wing_markers:
            # The thesis's multi-scale scheme taken literally: the body-frame wing markers
            # smoothed at the wing window before any geometry (off by default: it biases
            # the pitch where the wing flips faster than the window, see the README).
            smoothed = {n: lowess(m, 1.0 / cfg.fps, window).value for n, m in markers.items()}
            res, _ = compute_wings(dict(cfg.wings), smoothed, hinge_symmetry=cfg.hinge_symmetry)
            deg = np.stack([res.angles[w][st] for w, st in series], axis=1)
        rates = lowess(deg, 1.0 / cfg.fps, window).d1
    missing = ~np.isfinite(deg).all(axis=2)  # (F, S)
    for j, (w, st) in enumerate(series):
        if missing[:, j].all():
            ctx.warn(f"{w} {st}: no frame could be computed → NaN")
        elif missing[:, j].any():
            ctx.warn(_gap_note(frames, f"{w} {st}", missing[:, j]))

    hinges, planes = _hinge_table(res), _plane_table(res)
    u = cfg.units
    units_h = {"x": u, "y": u, "z": u, "rms": u, "n_samples": "count", "spread": "1"}
    units_p = dict.fromkeys(("gamma_deg", "beta_deg", "eta_deg", "rms_deviation_deg"), "deg")
    units_p["n_samples"] = "count"
    units_w = {"frame": "frame", "time_s": "s"}
    units_w |= {f"{n}_deg": "deg" for n in ANGLES} | {f"{n}_rate": "deg/s" for n in ANGLES}
    summary = {
        "hinges": hinges.drop(columns="n_samples").set_index("wing").to_dict("index"),
        "stroke_planes": planes.drop(columns="n_samples").set_index("pair").to_dict("index"),
        "wingbeat_hz": hz,
        "wingbeat_source": hz_source,
        "rate_window_samples": window,
        "nan_frames": {f"{w} {st}": int(missing[:, j].sum()) for j, (w, st) in enumerate(series)},
    }
    return StageResult(
        {
            "hinges.parquet": Table(hinges, units_h),
            "stroke_planes.parquet": Table(planes, units_p),
            "wings.parquet": Table(_wing_table(frames, time_s, series, deg, rates), units_w),
        },
        summary=summary,
        params={"wingbeat_hz_used": hz, "wingbeat_source": hz_source, "rate_window": window},
    )


def _params(cfg: TrialConfig) -> dict:
    return {
        "fps": cfg.fps,
        "first_frame": cfg.first_frame,
        "units": cfg.units,
        "wingbeat_hz": cfg.wingbeat_hz,
        "wing_window": cfg.wing_window,
        "smooth_wing_markers": cfg.smooth_wing_markers,
        "hinge_symmetry": cfg.hinge_symmetry,
        "wings": {
            w: ({"span": list(c.span)} if c.span else {k: list(v) for k, v in c.stations.items()})
            for w, c in cfg.wings.items()
        },
    }


def _skip(cfg: TrialConfig) -> str | None:
    if not cfg.wings:
        return "no [wings] in trial.toml"
    reason = body_stage.STAGE.skip(cfg)
    return None if reason is None else f"no body frame for the wings: {reason}"


STAGE = Stage(
    name="wings",
    outputs=("hinges.parquet", "stroke_planes.parquet", "wings.parquet"),
    compute=compute,
    inputs=lambda cfg: [],
    params=_params,
    skip=_skip,
    requires=("triangulation", "body"),
)
