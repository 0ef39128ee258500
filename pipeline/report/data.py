"""What the report shows, as arrays: no plotting, no files.

Each function turns output tables (pandas frames as read from ``TRIAL/dfpipe/``) into the
numbers a figure or a table of the report draws, so that they can be tested against the
tables they came from. Lengths are in the trial's unit, pixels in the trial's pixel origin.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations

import numpy as np
import pandas as pd

__all__ = [
    "WINGS",
    "RigidPair",
    "decimate_index",
    "group_warnings",
    "marker_matrix",
    "reprojection_distances",
    "rigid_distances",
    "rigid_pairs",
    "wand_lengths",
]

WINGS = ("LF", "RF", "LH", "RH")
MAX_POINTS = 2000  # points per plotted line: enough for the eye, cheap to draw


def decimate_index(y: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices of the samples of y (N,) or (N, K) to draw, sorted, at most ~max_points.

    Long series are cut into buckets; each bucket keeps its smallest and largest value (so
    spikes and outliers stay visible, unlike a plain stride) and its first NaN (so gaps stay
    gaps). Columns of a 2-D y are joined: one index set for all of them.
    """
    y = np.asarray(y, dtype=float)
    y2 = y.reshape(len(y), -1)
    n = len(y2)
    if n <= max_points:
        return np.arange(n)
    per = 2 * y2.shape[1] + 1  # samples kept per bucket
    size = int(np.ceil(n * per / max_points))
    nb = int(np.ceil(n / size))
    pad = np.full((nb * size - n, y2.shape[1]), np.nan)
    b = np.concatenate([y2, pad]).reshape(nb, size, -1)
    start = (np.arange(nb) * size)[:, None]
    lo = np.argmin(np.where(np.isnan(b), np.inf, b), axis=1) + start
    hi = np.argmax(np.where(np.isnan(b), -np.inf, b), axis=1) + start
    nan_any = np.isnan(b).any(axis=2)
    first_nan = np.argmax(nan_any, axis=1) + start[:, 0]
    keep = np.concatenate([lo.ravel(), hi.ravel(), first_nan[nan_any.any(axis=1)]])
    keep = np.unique(np.concatenate([keep, [0, n - 1]]))
    return keep[keep < n]


def marker_matrix(points3d: pd.DataFrame, column: str) -> tuple[np.ndarray, list[str], np.ndarray]:
    """A points3d column as an (F, M) array (frames × markers, point order).

    Returns the array, the marker names and the frame numbers. Rows absent from the table
    are NaN.
    """
    frame = points3d["frame"].to_numpy()
    point = points3d["point"].to_numpy()
    frames, points = np.unique(frame), np.unique(point)
    first = points3d.drop_duplicates("point").set_index("point")["name"]
    names = [str(first[p]) for p in points]
    # dfpipe writes every frame × marker in (frame, point) order: a reshape. Anything else
    # (a filtered table) goes through pivot.
    F, M = len(frames), len(points)
    if (
        len(frame) == F * M
        and np.array_equal(frame, np.repeat(frames, M))
        and np.array_equal(point, np.tile(points, F))
    ):
        return points3d[column].to_numpy(dtype=float).reshape(F, M), names, frames
    wide = points3d.pivot(index="frame", columns="point", values=column)
    wide = wide.reindex(index=frames, columns=points)
    return wide.to_numpy(dtype=float), names, frames


@dataclass(frozen=True)
class RigidPair:
    """Two markers that should keep their distance: group is "y-frame" or a wing."""

    group: str
    a: str
    b: str


def _wing_of(name: str) -> str | None:
    head = name.split("_", 1)[0]
    return head if head in WINGS and "_" in name else None


def rigid_pairs(names: Sequence[str]) -> list[RigidPair]:
    """The y-frame pairs and every pair of markers on the same wing, by points3d names.

    A wing is treated as a rigid plate here, as thesis Fig. 4.6 does; a real wing bends a
    little, which adds to the spread of its pairs.
    """
    yf = sorted(n for n in names if re.fullmatch(r"yframe\d+", n))
    pairs = [RigidPair("y-frame", a, b) for a, b in combinations(yf, 2)]
    for wing in WINGS:
        on = [n for n in names if _wing_of(n) == wing]
        pairs += [RigidPair(wing, a, b) for a, b in combinations(on, 2)]
    return pairs


def rigid_distances(
    points3d: pd.DataFrame, pairs: Sequence[RigidPair] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[RigidPair]]:
    """Distances of marker pairs over time and their deviation from the pair's mean.

    Returns (frames (F,), deviation (F, K) = d − mean(d) in the trial's unit, NaN where a
    marker is missing, the mean distances (K,), the K pairs). The mean absolute deviation of
    a pair is ``np.nanmean(abs(deviation), axis=0)``: the thesis's measure of digitising error
    (§4.1.7: 0.226 mm for the body markers, 0.239 mm for a wing pair).
    """
    names = points3d.drop_duplicates("point").set_index("name")["point"]
    if pairs is None:
        pairs = rigid_pairs(list(names.index))
    xyz = np.stack([marker_matrix(points3d, c)[0] for c in "xyz"], axis=-1)  # (F, M, 3)
    frames = np.sort(points3d["frame"].unique())
    cols = {p: i for i, p in enumerate(sorted(points3d["point"].unique()))}
    ia = np.array([cols[names[p.a]] for p in pairs], dtype=int)
    ib = np.array([cols[names[p.b]] for p in pairs], dtype=int)
    d = np.linalg.norm(xyz[:, ia] - xyz[:, ib], axis=-1)  # (F, K)
    with np.errstate(invalid="ignore"):
        seen = np.isfinite(d).any(axis=0)
        mean = np.full(d.shape[1], np.nan)
        mean[seen] = np.nanmean(d[:, seen], axis=0)
    return frames, d - mean, mean, list(pairs)


def reprojection_distances(uv: np.ndarray, projected: np.ndarray) -> np.ndarray:
    """Distance (F, M, C) in px between digitised points uv (F, M, C, 2) and the 3D points'
    reprojections (F, M, C, 2); NaN where the camera did not see the marker or the marker
    has no 3D point."""
    return np.linalg.norm(np.asarray(uv) - np.asarray(projected), axis=-1)


def wand_lengths(ends: np.ndarray) -> np.ndarray:
    """Wand length per frame (N,) from its triangulated ends (N, 2, 3); NaN where an end is
    missing."""
    return np.linalg.norm(ends[:, 1] - ends[:, 0], axis=-1)


_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")
_WING = re.compile(r"\b(?:LF|RF|LH|RH)\b")
_STATION = re.compile(r"(?<=<wing> )(?:inner|mid|outer|span)\b")
_PLURAL = re.compile(r"(?<![<-])\b(gap|frame|marker|camera|view)s?\b")


def group_warnings(
    warnings: Sequence[str], names: Sequence[str] = ()
) -> list[tuple[str, list[str]]]:
    """Warnings grouped by their wording: [(pattern, [messages…])], largest group first.

    Two messages fall in one group when they differ only in numbers and marker names (e.g.
    the per-marker gap warnings of triangulation), wing or station names, or a plural. The
    pattern shows ``#`` for a number, ``<marker>``, ``<wing>`` and ``<station>`` for names.
    """
    name_re = (
        re.compile(r"\b(" + "|".join(sorted(map(re.escape, names), key=len, reverse=True)) + r")\b")
        if names
        else None
    )
    groups: dict[str, list[str]] = {}
    for msg in warnings:
        key = name_re.sub("<marker>", msg) if name_re else msg
        key = _WING.sub("<wing>", key)
        key = _STATION.sub("<station>", key)
        key = _PLURAL.sub(r"\1(s)", _NUMBER.sub("#", key))
        groups.setdefault(key, []).append(msg)
    return sorted(groups.items(), key=lambda kv: -len(kv[1]))
