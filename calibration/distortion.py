"""Lens distortion, OpenCV's (Bouguet's) model, in the trial's pixel origin.

A distorted pixel p_d relates to its undistorted pixel p_u through normalised coordinates
x = (p − c) / f, r² = x² + y²:

    x_d = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 t1 x y + t2 (r² + 2 x²)
    y_d = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + t1 (r² + 2 y²) + 2 t2 x y

(t1, t2 are OpenCV's p1, p2). The radial part is symmetric about the principal point, so it
holds unchanged in a bottom-left pixel origin (cy_bottom = H − cy_top); the tangential part
changes sign with y: t1_bottom = −t1_top (``flipped``). DLT coefficients of a camera with
distortion map lab points to *undistorted* pixels; measured pixels are undistorted before
any DLT use.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

__all__ = ["BASE_COLUMNS", "EXTRA_COLUMNS", "Radial2"]


BASE_COLUMNS = ("fx", "fy", "cx", "cy", "k1", "k2")
EXTRA_COLUMNS = ("t1", "t2", "k3")


@dataclass(frozen=True)
class Radial2:
    """A lens: fx, fy, cx, cy in px; k1, k2 (fitted by ``radial2``), and t1, t2, k3 (zero
    unless given, e.g. by a camera profile), dimensionless."""

    fx: float
    fy: float
    cx: float
    cy: float
    k1: float
    k2: float
    t1: float = 0.0
    t2: float = 0.0
    k3: float = 0.0

    @property
    def has_extra(self) -> bool:
        """Tangential or sixth-order terms are present."""
        return any(getattr(self, k) != 0 for k in EXTRA_COLUMNS)

    @property
    def coefficients(self) -> np.ndarray:
        """OpenCV's distortion vector (k1, k2, p1, p2, k3)."""
        return np.array([self.k1, self.k2, self.t1, self.t2, self.k3], dtype=float)

    def flipped(self, height: float) -> Radial2:
        """The same lens in the other pixel origin (v ↦ H − v) of an image H px high."""
        return replace(self, cy=height - self.cy, t1=-self.t1)

    def as_dict(self, extra: bool | None = None) -> dict[str, float]:
        """fx…k2, and t1, t2, k3 when ``extra`` (default: when any is non-zero)."""
        keys = BASE_COLUMNS + (
            EXTRA_COLUMNS if (self.has_extra if extra is None else extra) else ()
        )
        return {k: float(getattr(self, k)) for k in keys}

    def distort(self, uv: np.ndarray) -> np.ndarray:
        """Undistorted pixels, shape (..., 2), to distorted (measured) pixels."""
        uv = np.asarray(uv, dtype=float)
        f = np.array([self.fx, self.fy])
        c = np.array([self.cx, self.cy])
        xy = (uv - c) / f
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2.0 * self.t1 * x * y + self.t2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.t1 * (r2 + 2.0 * y * y) + 2.0 * self.t2 * x * y
        return c + f * np.stack([xd, yd], axis=-1)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Measured pixels, shape (..., 2), to undistorted pixels; NaN stays NaN.

        OpenCV's iterative inverse, run to convergence (its default of 5 iterations leaves
        ~0.1 px at the image corners for k1 ≈ −0.3).
        """
        uv = np.asarray(uv, dtype=float)
        shape = uv.shape
        flat = uv.reshape(-1, 2)
        out = np.full_like(flat, np.nan)
        ok = np.isfinite(flat).all(axis=1)
        if ok.any():
            K = np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
            dist = self.coefficients
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
            src = flat[ok].reshape(-1, 1, 2)
            if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
                und = cv2.undistortPointsIter(src, K, dist, None, K, crit)
            else:  # OpenCV 5 folded the criteria into undistortPoints
                und = cv2.undistortPoints(src, K, dist, R=None, P=K, criteria=crit)
            und = und.reshape(-1, 2)
            out[ok] = und
        return out.reshape(shape)
