"""Calibration stage adapter: trial files → ``Rig`` → calibration.parquet.

Four sources (trial-format.md): a DLT coefficient file, control points, a wand, or an
anipose calibration; a camera profile (a fixed lens) may join the first three. The math
lives in ``dfpipe.calibration``; this module reads the files, converts pixel origins where
OpenCV needs top-left pixels (wand only), and turns failures into ``TrialError`` naming
the file.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from dfpipe.calibration.camera import DLT_COLUMNS, Camera, Rig
from dfpipe.calibration.distortion import Radial2
from dfpipe.calibration.dlt import decompose, flip_v, project
from dfpipe.calibration.triangulate import triangulate
from dfpipe.calibration.wand import WandDataError

from ..camfiles import read_anipose, read_profile
from ..config import TrialConfig
from ..errors import TrialError
from ..formats import read_tracks, track_files
from ..formats.dltdv import read_control, read_dlt, read_xypts
from ..runner import Context, Stage, StageResult, Table

__all__ = ["STAGE", "load_rig"]

UNITS = {
    **dict.fromkeys(DLT_COLUMNS, "DLT"),
    "reproj_rms_px": "px",
    "n_points": "count",
    "fx": "px",
    "fy": "px",
    "cx": "px",
    "cy": "px",
    "k1": "1",
    "k2": "1",
    "t1": "1",
    "t2": "1",
    "k3": "1",
}


MIN_DISTORTION_RADIUS = 0.3  # focal lengths: below it k1 and k2 are not separately determined


def load_rig(ctx: Context) -> Rig:
    """The trial's calibrated rig from calibration.parquet (trial pixel origin)."""
    cams = ctx.config.cameras
    df = ctx.table("calibration.parquet")
    if cams is None or list(df["camera"]) != list(cams.names):
        raise TrialError(
            ctx.out_dir / "calibration.parquet",
            "camera",
            f"cameras {list(df['camera'])} do not match [cameras] names "
            f"{list(cams.names) if cams else []}: rerun the calibration stage",
        )
    return Rig.from_frame(df, cams.image_size)


def _sample_tracks(cfg: TrialConfig, max_points: int = 5000) -> np.ndarray | None:
    """Up to max_points tracks observations (N, C, 2) seen by ≥ 2 cameras, for checks."""
    if cfg.tracks is None or cfg.tracks_3d:
        return None
    uv = read_tracks(cfg).data.reshape(-1, cfg.cameras.n, 2)
    seen = np.isfinite(uv).all(axis=-1).sum(axis=-1) >= 2
    uv = uv[seen]
    if len(uv) > max_points:
        uv = uv[np.linspace(0, len(uv) - 1, max_points).astype(int)]
    return uv


def _per_camera_rms(rig: Rig, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RMS reprojection distance per camera over triangulated points, in undistorted
    pixels (the DLT's own, as residual_px)."""
    tri = rig.triangulate(uv)
    proj = project(rig.dlt, tri.xyz)
    d = np.sqrt(np.sum((proj - rig.undistort(uv)) ** 2, axis=-1))  # (N, C)
    ok = np.isfinite(d)
    n = ok.sum(axis=0)
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.nansum(d**2, axis=0) / n)
    return rms, n


def _profile(cfg: TrialConfig) -> tuple[Radial2, ...] | None:
    """The lenses of ``[calibration] profile`` (trial pixel origin), or None."""
    path = cfg.calibration.profile
    return None if path is None else read_profile(path, cfg.cameras.n)


def _undistorted(uv: np.ndarray | None, lenses: tuple[Radial2, ...] | None) -> np.ndarray | None:
    """(…, C, 2) measured pixels → undistorted with each camera's profile lens."""
    if uv is None or lenses is None:
        return uv
    out = np.empty_like(uv)
    for c, lens in enumerate(lenses):
        out[..., c, :] = lens.undistort(uv[..., c, :])
    return out


def _from_dlt(ctx: Context) -> tuple[Rig, pd.DataFrame, dict]:
    cfg = ctx.config
    cams = cfg.cameras
    L = read_dlt(cfg.calibration.dlt, cams.n)
    sizes = cams.image_size or (None,) * cams.n
    lenses = _profile(cfg) or (None,) * cams.n
    rig = Rig(tuple(Camera(n, L[c], sizes[c], lenses[c]) for c, n in enumerate(cams.names)))

    # Handedness: with a right-handed lab frame, a top-left camera decomposes to a proper
    # rotation (det +1) and a bottom-left one to det −1.
    flip = -1.0 if cams.origin == "bottom-left" else 1.0
    dets = np.array([np.linalg.det(decompose(c.dlt)[1]) * flip for c in rig.cameras])
    if np.all(dets < 0):
        ctx.warn(
            f"{cfg.rel(cfg.calibration.dlt)}: the DLT coefficients describe a left-handed lab "
            "frame; body and wing angles assume a right-handed one"
        )

    return (
        rig,
        _given_rig_stats(ctx, rig, "DLT coefficients"),
        {"lab_frame": "given by the DLT coefficients"},
    )


def _given_rig_stats(ctx: Context, rig: Rig, what: str) -> pd.DataFrame:
    """reproj_rms_px / n_points of a given (not fitted) rig on the trial's tracks, and a
    warning when the tracks fit the other pixel origin markedly better."""
    cfg = ctx.config
    cams = cfg.cameras
    stats = pd.DataFrame({"reproj_rms_px": np.nan, "n_points": 0}, index=range(cams.n))
    uv = _sample_tracks(cfg)
    if uv is not None and len(uv):
        rms, n = _per_camera_rms(rig, uv)
        stats["reproj_rms_px"], stats["n_points"] = rms, n
        if cams.image_size is not None:
            # The other pixel origin, applied to the same points: a markedly better fit
            # means the coefficients and the points disagree about the origin.
            H = np.array([h for _, h in cams.image_size], dtype=float)
            und = rig.undistort(uv)
            other = und.copy()
            other[..., 1] = H - other[..., 1]
            med = np.nanmedian(triangulate(rig.dlt, und).residual_px)
            med_other = np.nanmedian(triangulate(rig.dlt, other).residual_px)
            if med_other < 0.5 * med and med > 1.0:
                alt = "top-left" if cams.origin == "bottom-left" else "bottom-left"
                ctx.warn(
                    f"the tracks fit the {what} markedly better with a {alt} pixel "
                    f"origin (median residual {med_other:.2f} px vs {med:.2f} px with "
                    f"[cameras] origin = {cams.origin!r}): check the origin"
                )
    return stats


def _from_anipose(ctx: Context) -> tuple[Rig, pd.DataFrame, dict]:
    cfg = ctx.config
    cams = cfg.cameras
    path = cfg.calibration.anipose
    found = read_anipose(path, cams.names, cams.origin)
    if cams.image_size is not None:
        for c, cam in enumerate(found):
            if tuple(cams.image_size[c]) != cam.size:
                ctx.warn(
                    f"{cfg.rel(path)}: camera {cam.name} is {cam.size[0]} × {cam.size[1]} px "
                    f"there, {cams.image_size[c][0]} × {cams.image_size[c][1]} in [cameras] "
                    "image_size (the pixel origin conversion uses anipose's height)"
                )
    rig = Rig(tuple(Camera(c.name, c.dlt, c.size, c.lens) for c in found))
    stats = _given_rig_stats(ctx, rig, "anipose cameras")
    return rig, stats, {"lab_frame": "given by the anipose calibration (its unit too)"}


def _from_control(ctx: Context) -> tuple[Rig, pd.DataFrame, dict]:
    from dfpipe.calibration.control import calibrate_control

    cfg = ctx.config
    cams = cfg.cameras
    path = cfg.calibration.control
    X, uv = read_control(path, cams.n)
    sizes = cams.image_size or (None,) * cams.n
    lenses = _profile(cfg)
    uv = _undistorted(uv, lenses)  # a profile's lens is fixed: fit the DLT to undistorted px
    out, rows = [], []
    for c, name in enumerate(cams.names):
        try:
            res = calibrate_control(
                name, X, uv[:, c], distortion=cfg.calibration.distortion, image_size=sizes[c]
            )
        except ValueError as exc:
            raise TrialError(path, f"camera {name} (cam{c + 1}_X/Y)", str(exc)) from exc
        cam = res.camera
        if res.n_rejected:
            rows_bad = np.flatnonzero(res.rejected) + 1  # data rows from 1 (line = row + 1)
            ctx.warn(
                f"{cfg.rel(path)}: {res.n_rejected} control points of {name} dropped as "
                f"outliers (rows {', '.join(map(str, rows_bad[:10]))}"
                f"{', …' if len(rows_bad) > 10 else ''}; "
                f"{np.nanmax(res.rejected_px):.2f} px at worst)"
            )
        out.append(Camera(name, cam.dlt, sizes[c], lenses[c] if lenses else cam.distortion))
        rows.append({"reproj_rms_px": res.reproj_rms_px, "n_points": res.n_points})
        ctx.progress(f"{name}: {res.n_points} control points, RMS {res.reproj_rms_px:.3f} px")
    return Rig(tuple(out)), pd.DataFrame(rows), {"lab_frame": "given by the control points"}


def _to_top_left(uv: np.ndarray | None, heights: np.ndarray, origin: str) -> np.ndarray | None:
    """(…, C, 2) pixels in the trial's origin → top-left (OpenCV) pixels."""
    if uv is None or origin == "top-left":
        return uv
    out = uv.copy()
    out[..., 1] = heights - out[..., 1]
    return out


def _from_wand(ctx: Context) -> tuple[Rig, pd.DataFrame, dict]:
    from dfpipe.calibration.wand import WandOptions, calibrate_wand

    cfg = ctx.config
    cal, cams = cfg.calibration, cfg.cameras
    C = cams.n
    H = np.array([h for _, h in cams.image_size], dtype=float)
    # A profile's lens is held fixed: the wand fits a pinhole camera to undistorted pixels,
    # starting from the profile's focal length.
    lenses = _profile(cfg)

    def points(path, n_pts: int | None, what: str) -> np.ndarray | None:
        if path is None:
            return None
        tab = read_xypts(path, C)
        if n_pts is not None and tab.n_points != n_pts:
            raise TrialError(path, "header", f"{what}: expected {n_pts} points, got {tab.n_points}")
        if n_pts is None and tab.n_points < 2:
            raise TrialError(path, "header", f"{what}: expected 2 or more points")
        return _to_top_left(_undistorted(tab.data, lenses), H, cams.origin)

    wand = points(cal.wand, 2, "a wand file holds the wand's two ends")
    axes = points(cal.axes, 3, "axis points are origin, +x, +y")
    grav = points(cal.gravity, None, "a plumb line")
    bg = points(cal.background, 1, "background points: one per row")
    focal = cal.focal_px
    if focal is None and lenses is not None:
        focal = tuple(float(np.sqrt(d.fx * d.fy)) for d in lenses)
    opts = WandOptions(
        focal_px=focal if focal is None or len(focal) > 1 else focal[0],
        distortion=cal.distortion,
    )
    try:
        res = calibrate_wand(
            wand,
            cal.wand_length,
            list(cams.image_size),
            axes_uv=axes,
            gravity_uv=grav,
            background_uv=None if bg is None else bg[:, 0],
            options=opts,
            progress=ctx.progress,
        )
    except WandDataError as exc:
        path = {"wand": cal.wand, "axes": cal.axes, "gravity": cal.gravity}[exc.source]
        raise TrialError(path, None, str(exc)) from exc
    for w in res.warnings:
        ctx.warn(w)
    for c, cam in enumerate(res.rig.cameras):
        d = cam.distortion
        if d is None:
            continue
        # How far out the wand reaches, in focal lengths: k2·r⁴ is only seen beyond ~0.3.
        uv = wand[:, :, c].reshape(-1, 2)
        r = np.hypot((uv[:, 0] - d.cx) / d.fx, (uv[:, 1] - d.cy) / d.fy)
        r_max = float(np.nanmax(r)) if np.isfinite(r).any() else 0.0
        if r_max < MIN_DISTORTION_RADIUS:
            ctx.warn(
                f"{cams.names[c]}: the wand reaches only r = {r_max:.2f} focal lengths from the "
                f"image centre, where k1 and k2 trade off against each other (k1 = {d.k1:.3g}, "
                f"k2 = {d.k2:.3g}): they model the calibrated region, not the lens; do not "
                "compare them across sessions or use them outside it"
            )

    # Back to the trial's pixel origin: v = H − v_top for the DLT and the distortion centre.
    out = []
    for c, cam in enumerate(res.rig.cameras):
        dlt, dist = cam.dlt, cam.distortion
        if cams.origin == "bottom-left":
            dlt = flip_v(dlt, H[c])
            if dist is not None:
                dist = dist.flipped(H[c])
        if lenses is not None:
            dist = lenses[c]  # already in the trial's origin
        out.append(Camera(cams.names[c], dlt, cams.image_size[c], dist))
    stats = pd.DataFrame(
        {
            "reproj_rms_px": res.reproj_rms_px,
            "n_points": res.n_points,
            "wand_length_mean": res.wand_length_mean,
            "wand_length_std": res.wand_length_std,
        }
    )
    ctx.progress(
        f"wand: {res.n_frames_used} frames used, {res.n_frames_rejected} rejected, "
        f"wand score {res.wand_score_pct:.3f} %, lab frame from {res.lab_frame}"
    )
    summary = {
        "wand_score_pct": res.wand_score_pct,
        "wand_frames_used": res.n_frames_used,
        "wand_frames_rejected": res.n_frames_rejected,
        "lab_frame": res.lab_frame,
    }
    return Rig(tuple(out)), stats, summary


def compute(ctx: Context) -> StageResult:
    cfg = ctx.config
    source = cfg.calibration.source
    ctx.progress(f"from {source} ({cfg.cameras.n} cameras)")
    sources = {
        "dlt": _from_dlt,
        "control": _from_control,
        "wand": _from_wand,
        "anipose": _from_anipose,
    }
    rig, stats, summary = sources[source](ctx)
    df = pd.concat([rig.to_frame(), stats.reset_index(drop=True)], axis=1)
    df["n_points"] = df["n_points"].astype("int64")
    # The spec's column order: camera, L1…L11, reproj_rms_px, n_points, then the distortion
    # and wand columns when present.
    first = ["camera", *DLT_COLUMNS, "reproj_rms_px", "n_points"]
    df = df[first + [c for c in df.columns if c not in first]]
    units = dict(UNITS)
    if "wand_length_mean" in df:
        units["wand_length_mean"] = units["wand_length_std"] = cfg.units
    summary = {
        "source": source,
        "reproj_rms_px": dict(zip(df["camera"], df["reproj_rms_px"].round(4), strict=True)),
        **summary,
    }
    # The spec's outputs only; `dfpipe export-dlt` writes the coefficients as a DLTdv file.
    return StageResult({"calibration.parquet": Table(df, units)}, summary=summary)


def _inputs(cfg: TrialConfig) -> list:
    cal = cfg.calibration
    if cal is None:
        return []
    files = [cal.dlt, cal.wand, cal.control, cal.axes, cal.gravity, cal.background, cal.profile]
    files.append(cal.anipose)
    # The DLT-file checks read the tracks, so they are an input there.
    if cal.source in ("dlt", "anipose"):
        files.extend(track_files(cfg))
    return [f for f in files if f is not None]


def _params(cfg: TrialConfig) -> dict:
    if cfg.calibration is None:
        return {}
    cal = cfg.calibration
    return {
        "source": cal.source,
        "wand_length": cal.wand_length,
        "distortion": cal.distortion,
        "focal_px": cal.focal_px,
        "cameras": list(cfg.cameras.names),
        "origin": cfg.cameras.origin,
        "image_size": cfg.cameras.image_size,
        "units": cfg.units,
    }


def _skip(cfg: TrialConfig) -> str | None:
    if cfg.calibration is None:
        return "no [calibration] in trial.toml" + (
            " (3D tracks need none)" if cfg.tracks_3d else ""
        )
    return None


STAGE = Stage(
    version=3,
    name="calibration",
    outputs=("calibration.parquet",),
    compute=compute,
    inputs=_inputs,
    params=_params,
    skip=_skip,
)
