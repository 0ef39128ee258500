"""Cameras and camera rigs: DLT coefficients plus optional radial distortion.

A ``Rig`` is the calibrated system a trial's 2D points go through: it undistorts measured
pixels (when a camera models distortion) and then projects or triangulates with the DLT.
Pixels are in the trial's pixel origin; lengths in the trial's unit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from .distortion import BASE_COLUMNS, EXTRA_COLUMNS, Radial2
from .dlt import project
from .triangulate import Triangulation, triangulate

__all__ = ["DLT_COLUMNS", "Camera", "Rig"]

DLT_COLUMNS = [f"L{i}" for i in range(1, 12)]
_DIST_COLUMNS = list(BASE_COLUMNS)


@dataclass(frozen=True)
class Camera:
    """One calibrated camera.

    dlt : shape (11,), maps lab points to undistorted pixels.
    image_size : (width, height) in px, when known.
    distortion : radial model between measured and undistorted pixels, or None.
    """

    name: str
    dlt: np.ndarray
    image_size: tuple[int, int] | None = None
    distortion: Radial2 | None = None

    def __post_init__(self) -> None:
        dlt = np.asarray(self.dlt, dtype=float)
        if dlt.shape != (11,):
            raise ValueError(f"camera {self.name!r}: DLT needs 11 coefficients, got {dlt.shape}")
        object.__setattr__(self, "dlt", dlt)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Measured pixels (..., 2) → undistorted pixels (identity without distortion)."""
        uv = np.asarray(uv, dtype=float)
        return uv if self.distortion is None else self.distortion.undistort(uv)

    def project(self, X: np.ndarray) -> np.ndarray:
        """Lab points (..., 3) → measured (distorted) pixels (..., 2)."""
        uv = project(self.dlt, X)
        return uv if self.distortion is None else self.distortion.distort(uv)


@dataclass(frozen=True)
class Rig:
    """An ordered set of cameras (order = camera number in the xypts files)."""

    cameras: tuple[Camera, ...]
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def dlt(self) -> np.ndarray:
        """shape (C, 11)"""
        return np.stack([c.dlt for c in self.cameras])

    @property
    def has_distortion(self) -> bool:
        return any(c.distortion is not None for c in self.cameras)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Measured pixels (..., C, 2) → undistorted pixels (..., C, 2)."""
        uv = np.asarray(uv, dtype=float)
        if not self.has_distortion:
            return uv
        out = np.empty_like(uv)
        for c, cam in enumerate(self.cameras):
            out[..., c, :] = cam.undistort(uv[..., c, :])
        return out

    def project(self, X: np.ndarray) -> np.ndarray:
        """Lab points (..., 3) → measured pixels (..., C, 2)."""
        return np.stack([cam.project(X) for cam in self.cameras], axis=-2)

    def triangulate(
        self,
        uv: np.ndarray,
        *,
        outlier_px: float | str | None = None,
        time_axis: int | None = None,
    ) -> Triangulation:
        """Measured pixels (..., C, 2), NaN where unseen → lab points (see ``triangulate``)."""
        return triangulate(self.dlt, self.undistort(uv), outlier_px=outlier_px, time_axis=time_axis)

    # -- table form (calibration.parquet rows) -------------------------------------------
    def to_frame(self) -> pd.DataFrame:
        """One row per camera: camera, L1…L11 and, with distortion, fx…k2 (and t1, t2, k3
        when any camera has them non-zero)."""
        extra = any(c.distortion is not None and c.distortion.has_extra for c in self.cameras)
        keys = _DIST_COLUMNS + (list(EXTRA_COLUMNS) if extra else [])
        rows = []
        for cam in self.cameras:
            row: dict = {"camera": cam.name}
            row.update(dict(zip(DLT_COLUMNS, cam.dlt.tolist(), strict=True)))
            if self.has_distortion:
                d = cam.distortion.as_dict(extra) if cam.distortion else dict.fromkeys(keys, np.nan)
                row.update(d)
            rows.append(row)
        return pd.DataFrame(rows)

    @classmethod
    def from_frame(
        cls, df: pd.DataFrame, image_sizes: Sequence[tuple[int, int] | None] | None = None
    ) -> Rig:
        """Inverse of ``to_frame`` (extra columns are ignored)."""
        cams = []
        for i, row in enumerate(df.itertuples(index=False)):
            r = row._asdict()
            dist = None
            if all(k in r for k in _DIST_COLUMNS) and np.isfinite(r["fx"]):
                keys = _DIST_COLUMNS + [k for k in EXTRA_COLUMNS if k in r]
                dist = Radial2(**{k: float(r[k]) for k in keys})
            size = image_sizes[i] if image_sizes else None
            cams.append(Camera(str(r["camera"]), np.array([r[k] for k in DLT_COLUMNS]), size, dist))
        return cls(tuple(cams))
