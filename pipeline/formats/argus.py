"""Argus ``-xypts.csv`` files (Argus Clicker).

One header row of ``<track>_cam_<c>_x, <track>_cam_<c>_y`` columns (Argus writes them
sorted by name, so ``cam_10`` may come before ``cam_2``), one row per frame, ``NaN`` where a
track is not marked. Pixels are bottom-left (Argus's convention; ``[cameras] origin`` says
what the trial's are). Tracks are numbered 1… in the order their first column appears and
named by their track; cameras by the number in the column name. Cells, rows and messages
follow the DLTdv reader (``pointfiles``), whose CSV core this reader shares.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .. import pointfiles as pf
from ..errors import TrialError
from ..pointfiles import PointTable
from .cache import memo

__all__ = ["HEADER_RE", "read"]

HEADER_RE = re.compile(r"^(?P<pt>.+)_cam_(?P<cam>\d+)_(?P<ax>[xy])$", re.IGNORECASE)
_EXAMPLE = "track1_cam_1_x"


def _layout(path: Path, cols: list[str], n_cameras: int) -> tuple[list[str], np.ndarray]:
    """Header → track names (first-seen order) and (P, C, 2) column indices."""
    pf._check_columns(path, cols, _EXAMPLE)
    order: dict[str, int] = {}
    index: dict[tuple[int, int, int], int] = {}
    for j, col in enumerate(cols):
        m = HEADER_RE.match(col)
        if not m:
            hint = ' (a DLTdv header: use format = "dltdv")' if pf._XY_RE.match(col) else ""
            raise TrialError(
                path, f"column {j + 1} {pf._q(col)}", f"expected an Argus header like "
                f"{_EXAMPLE} (<track>_cam_<camera>_x or _y){hint}",
            )  # fmt: skip
        cam = int(m["cam"])
        if not 1 <= cam <= n_cameras:
            raise TrialError(
                path,
                f"column {j + 1} {pf._q(col)}",
                f"names camera {cam}, but the trial has {n_cameras} cameras",
            )
        p = order.setdefault(m["pt"], len(order))
        key = (p, cam - 1, "xy".index(m["ax"].lower()))
        if key in index:
            raise pf._same_coordinate(path, cols, index[key], j)
        index[key] = j
    names = list(order)
    if len(cols) != 2 * n_cameras * len(names):
        raise TrialError(
            path,
            "header",
            f"{len(cols)} columns for {len(names)} tracks and {n_cameras} cameras; expected "
            f"{2 * n_cameras * len(names)} (x and y per track and camera)",
        )
    out = np.full((len(names), n_cameras, 2), -1)
    for (p, c, a), j in index.items():
        out[p, c, a] = j
    if (out < 0).any():  # unreachable after the count check unless a column is missing
        p, c, a = np.argwhere(out < 0)[0]
        raise TrialError(path, "header", f"no column {names[p]}_cam_{c + 1}_{'xy'[a]}")
    return names, out


def _read(path: Path, n_cameras: int) -> PointTable:
    t, names, index, values = pf._load(path, lambda cols: _layout(path, cols, n_cameras))
    pf._check_whole(t, values, index, pf._PIXEL_PAIR)
    return PointTable(path, values[:, index], tuple(names))


def read(path: str | Path, n_cameras: int) -> PointTable:
    """An Argus xypts CSV → PointTable, data (F, P, C, 2) px, NaN where missing."""
    path = Path(path)
    return memo("argus", path, n_cameras, lambda: _read(path, n_cameras))
