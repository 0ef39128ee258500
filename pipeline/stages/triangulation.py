"""Triangulation stage adapter: tracks + calibration → points3d.parquet.

2D tracks go through the calibrated rig (undistortion, linear DLT, one-camera outlier
drop). A 3D track file (motion capture) is taken as it is: it bypasses calibration and
triangulation, and its rows carry ``n_cams = 0`` and ``residual_px = NaN``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd

from dfpipe.calibration.triangulate import AUTO, AUTO_FLOOR_PX, AUTO_K

from ..config import TrialConfig
from ..formats import read_tracks, source, track_files
from ..formats.cache import release
from ..formats.dltdv import read_xypts, read_xyz
from ..io import string_column
from ..parallel import thread_budget, thread_map
from ..runner import Context, Stage, StageResult, Table
from .calibration import load_rig

__all__ = ["STAGE", "lab_points", "long_table", "nan_runs"]

UNITS_2D = {"time_s": "s", "residual_px": "px", "n_cams": "count", "frame": "frame"}


def nan_runs(missing: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) index pairs of the True runs of a 1-D boolean array (stop exclusive)."""
    d = np.diff(np.concatenate([[0], missing.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def long_table(cfg: TrialConfig, xyz: np.ndarray, file_names: tuple[str, ...]) -> pd.DataFrame:
    """(F, P, 3) points → the frame × marker table of points3d.parquet."""
    F, P, _ = xyz.shape
    k = np.repeat(np.arange(F), P)
    named = cfg.marker_names()
    names = [named.get(p + 1, file_names[p]) for p in range(P)]
    return pd.DataFrame(
        {
            "frame": (cfg.first_frame + k).astype("int64"),
            "time_s": k / cfg.fps,
            "point": np.tile(np.arange(1, P + 1), F).astype("int64"),
            "name": string_column(names, np.tile(np.arange(P), F)),
            # Strided views of xyz (reshape, unlike ravel, does not copy them).
            "x": xyz[..., 0].reshape(-1),
            "y": xyz[..., 1].reshape(-1),
            "z": xyz[..., 2].reshape(-1),
        },
        copy=False,  # the columns as they are, not consolidated into a copied 2D block
    )


def _gap_warnings(ctx: Context, seen: np.ndarray, names: list[str], limit: int = 20) -> None:
    """One warning per named marker with frames it cannot be triangulated in."""
    cfg = ctx.config
    named = cfg.marker_names()
    count = 0
    for p in range(seen.shape[1]):
        if p + 1 not in named:
            continue
        runs = nan_runs(~seen[:, p])
        if not runs:
            continue
        count += 1
        if count > limit:
            continue
        n = sum(b - a for a, b in runs)
        a, b = max(runs, key=lambda r: r[1] - r[0])
        ctx.warn(
            f"{names[p]} seen by < 2 cameras in {n} frames ({len(runs)} "
            f"gap{'s' if len(runs) > 1 else ''}, longest frames "
            f"{cfg.first_frame + a}–{cfg.first_frame + b - 1}) → NaN"
        )
    if count > limit:
        ctx.warn(f"… and {count - limit} more markers with gaps")


def dltdv_texts(xyz: np.ndarray, residual_px: np.ndarray) -> dict[str, Iterator[memoryview]]:
    """DLTdv 8's xyzpts.csv and xyzres.csv of (F, P, 3) points and (F, P) residuals.

    Headers ``pt1_X,pt1_Y,pt1_Z,…`` and ``pt1_dltres,…`` in point order, one row per frame,
    ``NaN`` where missing (as DLTdv writes); floats in their shortest round-trip form
    (pyarrow's CSV writer: ``100`` for 100.0, ``1e-05`` as ``0.00001``). Each file is an
    iterator of its parts, formatted as they are consumed (100,000 frames × 39 points are
    220 MB of text: the runner writes each part and drops it, so that never sits in memory).
    """
    F, P, _ = xyz.shape
    return {
        "xyzpts.csv": _csv_bytes(
            xyz.reshape(F, 3 * P), [f"pt{p}_{a}" for p in range(1, P + 1) for a in "XYZ"]
        ),
        "xyzres.csv": _csv_bytes(
            residual_px.reshape(F, P), [f"pt{p}_dltres" for p in range(1, P + 1)]
        ),
    }


def _csv_bytes(values: np.ndarray, names: list[str], block: int = 4096) -> Iterator[memoryview]:
    """(R, K) floats → the parts of a CSV file with header ``names``, NaN as ``NaN``.

    Blocks of rows are formatted one per core at a time, in threads (pyarrow's writer
    releases the GIL), and yielded in order, as views of pyarrow's buffers (not copied into
    bytes). A block of 4,096 rows × 117 columns is ~9 MB of text.
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv

    def text(start: int) -> memoryview:
        # Columns contiguous first (numpy's copy releases the GIL): pyarrow converts a
        # strided column element by element, holding it (a fifth of the formatting time).
        cols = np.ascontiguousarray(values[start : start + block].T)
        table = pa.table([pa.array(v, from_pandas=True) for v in cols], names=names)
        out = pa.BufferOutputStream()
        opts = pacsv.WriteOptions(
            include_header=start == 0,
            null_string="NaN",
            quoting_style="none",
            quoting_header="none",
            eol="\n",
        )
        pacsv.write_csv(table, out, opts)
        return memoryview(out.getvalue())

    starts = range(0, max(len(values), 1), block)
    step = thread_budget()
    for i in range(0, len(starts), step):
        yield from thread_map(text, starts[i : i + step])


def lab_points(ctx: Context, path: Path, is_3d: bool) -> tuple[np.ndarray, tuple[str, ...]]:
    """The points of one trial file in the lab frame: (N, P, 3) and the P point labels.

    A 3D file (``file3d``) is taken as it is; a 2D xypts file is triangulated through the
    calibrated rig (``load_rig``) like the tracks (same ``outlier_px``), NaN for points seen
    by fewer than two cameras. For the still files (anatomy, centre of mass).
    """
    if is_3d:
        pts = read_xyz(path)
        return pts.data, pts.names
    cfg = ctx.config
    pts = read_xypts(path, cfg.cameras.n)
    tri = load_rig(ctx).triangulate(pts.data, outlier_px=cfg.outlier_px, time_axis=0)
    return tri.xyz, pts.names


def compute(ctx: Context) -> StageResult:
    cfg = ctx.config
    if cfg.tracks_3d:
        pts = read_xyz(cfg.tracks)
        df = long_table(cfg, pts.data, pts.names)
        df["residual_px"] = np.nan
        df["n_cams"] = np.zeros(len(df), dtype="int64")
        df["dropped_cam"] = string_column([], np.full(len(df), -1), nullable=True)
        summary = {"source": "3D track file", "frames": pts.n_frames, "points": pts.n_points}
        units = {**UNITS_2D, **dict.fromkeys("xyz", cfg.units)}
        texts = dltdv_texts(pts.data, np.full(pts.data.shape[:2], np.nan))
        return StageResult({"points3d.parquet": Table(df, units)}, summary=summary, texts=texts)

    rig = load_rig(ctx)
    pts = read_tracks(cfg)
    tri = rig.triangulate(pts.data, outlier_px=cfg.outlier_px, time_axis=0)  # rows: frames
    names_in_file, n_frames, n_points = pts.names, pts.n_frames, pts.n_points
    del pts  # no later stage reads the tracks: their memory goes before the tables are built
    release(track_files(cfg))
    # What the tables and texts need; the per-camera distances (94 MB at 100k frames) go.
    xyz, residual_px, thresholds = tri.xyz, tri.residual_px, tri.thresholds_px
    n_cams, dropped, n_dropped = tri.n_cams.reshape(-1), tri.dropped.reshape(-1), tri.n_dropped
    del tri
    df = long_table(cfg, xyz, names_in_file)
    df["residual_px"] = residual_px.reshape(-1)
    df["n_cams"] = n_cams.astype("int64", copy=False)
    # A string column even when no camera was dropped (all null), so that the schema of
    # points3d.parquet does not depend on the data.
    df["dropped_cam"] = string_column(list(cfg.cameras.names), dropped, nullable=True)

    named = cfg.marker_names()
    names = [named.get(p + 1, names_in_file[p]) for p in range(n_points)]
    ok3d = np.isfinite(xyz).all(axis=-1)
    _gap_warnings(ctx, ok3d, names)
    per_cam = np.bincount(dropped[dropped >= 0], minlength=cfg.cameras.n)
    if n_dropped:
        ctx.progress(f"{n_dropped} outlier camera observations dropped")
    valid = np.isfinite(residual_px)
    summary = {
        "frames": n_frames,
        "points": n_points,
        "triangulated": int(np.count_nonzero(ok3d)),
        "not_triangulated": int(np.count_nonzero(~ok3d)),
        "outlier_drops": n_dropped,
        "outlier_drops_per_camera": dict(zip(cfg.cameras.names, per_cam.tolist(), strict=True)),
        "residual_px_median": float(np.median(residual_px[valid])) if valid.any() else None,
    }
    if thresholds is not None:
        summary["outlier_threshold_px"] = dict(
            zip(cfg.cameras.names, np.round(thresholds, 4).tolist(), strict=True)
        )
    units = {**UNITS_2D, **dict.fromkeys("xyz", cfg.units)}
    texts = dltdv_texts(xyz, residual_px)
    return StageResult({"points3d.parquet": Table(df, units)}, summary=summary, texts=texts)


def _outlier_rule(outlier_px: float | str | None) -> dict | None:
    """The constants behind ``"auto"`` (so that a change of them reruns the stage)."""
    if outlier_px != AUTO:
        return None
    return {"k_sigma": AUTO_K, "floor_px": AUTO_FLOOR_PX, "tie_break": "neighbouring frames"}


def _inputs(cfg: TrialConfig) -> list:
    if cfg.tracks is None:
        return []
    return [cfg.tracks] if cfg.tracks_3d else track_files(cfg)


def _params(cfg: TrialConfig) -> dict:
    # The keys of other tools' files, where given (a DLTdv CSV's parameters stay as
    # before, so the results of earlier runs stay valid); the files themselves are hashed.
    fmt: dict = {}
    if cfg.tracks is not None and not cfg.tracks_3d:
        src = source(cfg)
        given = {
            "format": src.format if src.format != "dltdv" else None,
            "likelihood_min": src.likelihood_min if src.format == "dlc" else None,
            "bodyparts": src.bodyparts,
            "frame_offsets": src.frame_offsets,
            "pixel_offsets": None if src.offsets_file else src.pixel_offsets,
        }
        fmt = {k: v for k, v in given.items() if v is not None}
    return {
        **fmt,
        "outlier_px": cfg.outlier_px,
        "outlier_rule": _outlier_rule(cfg.outlier_px),
        "fps": cfg.fps,
        "first_frame": cfg.first_frame,
        "marker_names": {str(k): v for k, v in sorted(cfg.marker_names().items())},
        "tracks_3d": cfg.tracks_3d,
    }


def _skip(cfg: TrialConfig) -> str | None:
    return None if cfg.tracks is not None else "no [tracks] in trial.toml (calibration only)"


STAGE = Stage(
    version=3,
    name="triangulation",
    outputs=("points3d.parquet", "xyzpts.csv", "xyzres.csv"),
    compute=compute,
    inputs=_inputs,
    params=_params,
    skip=_skip,
    requires=("calibration",),
)
