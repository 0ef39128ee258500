"""Point files of other tools: one module per tool, and the trial's tracks from any of them.

``[tracks] format`` (trial-format.md, "Files of other tools") names the reader:

====================  =====================================================  ==============
format                files                                                  module
====================  =====================================================  ==============
``"dltdv"`` (default) DLTdv 5–8 ``xypts.csv`` (``pt1_cam1_X`` / ``NAME_cam1_U``)  ``dltdv``
``"dltdv-tsv"``       DLTdv 8 sparse ``xypts.tsv``                           ``dltdv_tsv``
``"argus"``           Argus ``-xypts.csv`` (``<track>_cam_<c>_x``)           ``argus``
``"dlc"``             DeepLabCut ``.csv`` / ``.h5``, one per camera           ``dlc``
====================  =====================================================  ==============

``read_tracks`` turns them into one (F, P, C, 2) array in the trial's pixel origin, in
this order (each camera's own rows first, then time):

1. ``pixel_offsets``: the crop's corner, added to every point of that camera, row k of
   the offsets file to row k of the camera's file (or one constant pair per camera). The
   offsets are in the file's own pixel origin (top-left for DeepLabCut).
2. DeepLabCut's top-left pixels → bottom-left when the trial is (v = H − v, H from
   ``image_size``).
3. ``frame_offsets``: row k of camera c's file is frame ``first_frame + k − offset_c``.
   The trial's rows are the frames ``first_frame, first_frame + 1, …`` up to the last
   frame any camera has (the union's end); rows of a camera before ``first_frame`` (a
   camera that started earlier) are left out, and frames a camera has no row for are
   missing (NaN) in it. Without offsets every camera's row k is row k of the trial.

The other point files of a trial (wand, axes, plumb line, background, anatomy, centre of
mass) are DLTdv xypts CSVs: ``format`` applies to the tracks only.

Every reader is memoised within ``parse_once()`` (``cache``), which ``run_trial`` enters,
so validation and the stages share one parse of each file.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .. import pointfiles as pf
from ..config import TrackSource, TrialConfig
from ..errors import TrialError
from ..pointfiles import PointTable
from . import argus, dlc, dltdv, dltdv_tsv
from .cache import memo, parse_once

__all__ = ["parse_once", "read_pixel_offsets", "read_tracks", "source", "track_files"]

_OFFSET_RE = re.compile(r"^cam(?P<cam>\d+)_(?P<ax>[xy])$", re.IGNORECASE)


def _offsets_layout(path: Path, cols: list[str], n_cameras: int) -> tuple[list[str], np.ndarray]:
    pf._check_columns(path, cols, "cam1_x")
    want = [f"cam{c + 1}_{ax}" for c in range(n_cameras) for ax in "xy"]
    if [c.lower() for c in cols] != want:
        got = ",".join(cols[:4]) + (",…" if len(cols) > 4 else "")
        raise TrialError(
            path,
            "header",
            f"expected {len(want)} columns {','.join(want[:4])},… (the crop's corner per "
            f"camera, {n_cameras} cameras), got {len(cols)}: {pf._cut(got)}",
        )
    return [f"cam{c + 1}" for c in range(n_cameras)], np.arange(2 * n_cameras).reshape(-1, 2)


def read_pixel_offsets(path: str | Path, n_cameras: int) -> np.ndarray:
    """A pixel-offsets CSV (``cam1_x,cam1_y,…``, one row per row of the tracks) → (R, C, 2)."""
    path = Path(path)

    def load() -> np.ndarray:
        t, _, index, values = pf._load(path, lambda cols: _offsets_layout(path, cols, n_cameras))
        pf._check_whole(t, values, index, "an offset has both x and y or neither")
        return values.reshape(len(values), n_cameras, 2)

    return memo("pixel-offsets", path, n_cameras, load)


def source(cfg: TrialConfig) -> TrackSource:
    """How the trial's 2D tracks are read (a hand-built config without one: DLTdv CSV)."""
    return cfg.track_source or TrackSource(files=(cfg.tracks,))


def track_files(cfg: TrialConfig) -> list[Path]:
    """Every file the 2D tracks are read from (tracks, offsets), for hashing; [] for 3D."""
    if cfg.tracks is None or cfg.tracks_3d:
        return []
    src = source(cfg)
    return [*src.files, *([src.offsets_file] if src.offsets_file else [])]


# The formats whose one file holds every camera: path, cameras → PointTable
_READERS = {"dltdv": dltdv.read_xypts, "dltdv-tsv": dltdv_tsv.read, "argus": argus.read}


def _per_camera(cfg: TrialConfig) -> tuple[list[np.ndarray], tuple[str, ...]]:
    """Each camera's points as its file holds them: C arrays (F_c, P, 2) px, point names."""
    src, C = source(cfg), cfg.cameras.n
    if src.format == "dlc":
        cams = dlc.read_all(list(src.files), src.bodyparts, src.likelihood_min)
        return [c.data for c in cams], cams[0].names
    tab = _READERS[src.format](src.files[0], C)
    return [tab.data[:, :, c] for c in range(C)], tab.names


def _add_pixel_offsets(cfg: TrialConfig, cams: list[np.ndarray]) -> list[np.ndarray]:
    src, names = source(cfg), cfg.cameras.names
    if src.pixel_offsets is None:
        return cams
    if src.offsets_file is None:
        return [uv + np.asarray(off) for uv, off in zip(cams, src.pixel_offsets, strict=True)]
    path = src.offsets_file
    off = read_pixel_offsets(path, len(cams))
    out = []
    for c, uv in enumerate(cams):
        if len(off) < len(uv):
            who = cfg.rel(src.files[c if src.format == "dlc" else 0])
            raise TrialError(
                path,
                None,
                f"{len(off)} rows, but {who} has {len(uv)}: one row of offsets per row of each "
                "camera's file",
            )
        o = off[: len(uv), c]  # (F_c, 2)
        need = np.isfinite(uv).all(axis=-1).any(axis=1) & ~np.isfinite(o).all(axis=-1)
        if need.any():
            r = int(np.flatnonzero(need)[0])
            raise TrialError(
                path,
                f"line {r + 2} (row {r + 1}), column cam{c + 1}_x",
                f"missing, but camera {names[c]} has points in that row: its crop offset is needed",
            )
        out.append(uv + o[:, None, :])
    return out


def _align(cfg: TrialConfig, cams: list[np.ndarray]) -> np.ndarray:
    """C arrays (F_c, P, 2) → (F, P, C, 2) on the trial's frames (``frame_offsets``)."""
    offs = source(cfg).frame_offsets or (0,) * len(cams)
    n = max(len(uv) - o for uv, o in zip(cams, offs, strict=True))
    if n <= 0 and any(len(uv) for uv in cams):
        raise TrialError(
            cfg.toml_path,
            "[tracks] frame_offsets",
            f"{list(offs)}: no camera has a row at or after first_frame (row k of camera c "
            "is frame first_frame + k − offset_c)",
        )
    n, P = max(n, 0), cams[0].shape[1]
    if all(o == 0 and len(uv) == n for uv, o in zip(cams, offs, strict=True)):
        return np.stack(cams, axis=2)
    out = np.full((n, P, len(cams), 2), np.nan)
    for c, (uv, o) in enumerate(zip(cams, offs, strict=True)):
        t = np.arange(len(uv)) - o  # the trial row of each of the camera's rows
        ok = (t >= 0) & (t < n)
        out[t[ok], :, c] = uv[ok]
    return out


def read_tracks(cfg: TrialConfig) -> PointTable:
    """The trial's 2D tracks → PointTable, data (F, P, C, 2) px in ``[cameras] origin``.

    F: the trial's frames (module docstring); P: the points (DeepLabCut: bodyparts).
    """
    if cfg.tracks is None or cfg.tracks_3d:
        raise ValueError("read_tracks: the trial has no 2D tracks")
    src = source(cfg)
    plain = src.pixel_offsets is None and not any(src.frame_offsets or ())
    if plain and src.format != "dlc":
        # One file holds every camera, as the trial uses it: its (read-only) array as is,
        # not a copy (at 100,000 frames the tracks are 190 MB).
        tab = _READERS[src.format](src.files[0], cfg.cameras.n)
        return PointTable(cfg.tracks, tab.data, tuple(tab.names))
    stacked = None
    if plain:  # DeepLabCut: the cameras written into one array in their threads
        stacked = dlc.read_stacked(list(src.files), src.bodyparts, src.likelihood_min)
    if stacked is None:
        cams, names = _per_camera(cfg)
        data = _align(cfg, _add_pixel_offsets(cfg, cams))  # a new array
    else:
        data, names = stacked
    if src.format == "dlc" and cfg.cameras.origin == "bottom-left":
        heights = np.array([h for _, h in cfg.cameras.image_size], dtype=float)  # (C,)
        data[..., 1] = heights - data[..., 1]  # DeepLabCut's pixels are top-left
    return PointTable(cfg.tracks, data, tuple(names))
