"""DLTdv 5–8 files: the flat ``xypts`` CSV (both header styles), and dfpipe's other CSVs.

A thin adapter over ``pointfiles`` (the CSV core, with its checks and messages): the
readers here are the same functions, memoised within a run (``cache.parse_once``) so that
validation and the stages share one parse of each file.

- ``read_xypts``: ``pt1_cam1_X,pt1_cam1_Y,…`` (DLTdv 5–8) or ``NAME_cam1_U,…`` (DLTdv 8.4
  named points) → PointTable with data (F, P, C, 2) px, NaN where missing.
- ``read_xyz``: 3D files ``pt1_X,pt1_Y,pt1_Z,…`` (DLTdv's ``xyzpts`` layout) → (F, P, 3).
- ``read_dlt``: DLT coefficients, 11 rows × C columns → (C, 11).
- ``read_control``: control points ``X,Y,Z,cam1_X,…`` → (N, 3), (N, C, 2).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import pointfiles
from ..pointfiles import PointTable
from .cache import memo

__all__ = ["read_control", "read_dlt", "read_xypts", "read_xyz"]


def read_xypts(path: str | Path, n_cameras: int) -> PointTable:
    """A DLTdv xypts CSV → PointTable, data (F, P, C, 2) px (read once per run)."""
    return memo("xypts", Path(path), n_cameras, lambda: pointfiles.read_xypts(path, n_cameras))


def read_xyz(path: str | Path) -> PointTable:
    """A 3D point file → PointTable, data (F, P, 3) in the trial's unit (read once per run)."""
    return memo("xyz", Path(path), None, lambda: pointfiles.read_xyz(path))


def read_dlt(path: str | Path, n_cameras: int | None = None) -> np.ndarray:
    """DLT coefficients → (C, 11) (read once per run)."""
    return memo("dlt", Path(path), n_cameras, lambda: pointfiles.read_dlt(path, n_cameras))


def read_control(path: str | Path, n_cameras: int) -> tuple[np.ndarray, np.ndarray]:
    """Control points → X (N, 3), uv (N, C, 2) (read once per run)."""
    return memo("control", Path(path), n_cameras, lambda: pointfiles.read_control(path, n_cameras))
