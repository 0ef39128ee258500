"""Camera files of other tools: easyWand / DLTdv 8 / Argus camera profiles, and anipose
(aniposelib) calibrations.

A camera profile (trial-format.md, "Files of other tools") has one whitespace-separated
line per camera with 12 numbers: camera number, focal length f (px), image width, image
height, principal point cx, cy (px), aspect ratio, k1, k2, t1, t2, k3 — the Bouguet /
OpenCV lens model in the trial's pixel origin. fy = f × aspect ratio (Bouguet's
fc(2) = fc(1) · AR). The width and height columns are not used (easyWand and Argus write
2·cx and 2·cy there): ``[cameras] image_size`` gives the image size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dfpipe.calibration.distortion import Radial2
from dfpipe.calibration.dlt import flip_v, from_krt

from .errors import TrialError

__all__ = ["PROFILE_COLUMNS", "AniposeCamera", "read_anipose", "read_profile"]

PROFILE_COLUMNS = ("camera", "f", "width", "height", "cx", "cy", "aspect", "k1", "k2", "t1",
                   "t2", "k3")  # fmt: skip


def _text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise TrialError(path, None, f"cannot read: {exc.strerror or exc}") from exc
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise TrialError(path, f"line {line}", "not UTF-8 text") from exc


def read_profile(path: str | Path, n_cams: int) -> tuple[Radial2, ...]:
    """The lenses of a camera profile, in camera-number order (camera 1 first).

    Lines that are empty or start with ``#`` or ``%`` are skipped. Every camera 1…n_cams
    appears once; f, the aspect ratio and the principal point must be finite, f and the
    aspect ratio positive. Errors name the line and the column (1-based, and its meaning).
    """
    path = Path(path)
    lenses: dict[int, Radial2] = {}
    for lineno, line in enumerate(_text(path).splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith(("#", "%")):
            continue
        where = f"line {lineno}"
        if len(fields) != len(PROFILE_COLUMNS):
            raise TrialError(
                path,
                where,
                f"expected {len(PROFILE_COLUMNS)} whitespace-separated numbers "
                f"({', '.join(PROFILE_COLUMNS)}), got {len(fields)}",
            )
        vals = []
        for col, (name, text) in enumerate(zip(PROFILE_COLUMNS, fields, strict=True), start=1):
            try:
                v = float(text)
            except ValueError:
                v = math.nan
            if not math.isfinite(v):
                shown = text if len(text) <= 40 else text[:40] + "…"
                raise TrialError(
                    path, f"{where}, column {col} ({name})", f"expected a number, got {shown!r}"
                )
            vals.append(v)
        row = dict(zip(PROFILE_COLUMNS, vals, strict=True))
        num = row["camera"]
        if num != int(num) or not 1 <= num <= n_cams:
            raise TrialError(
                path,
                f"{where}, column 1 (camera)",
                f"expected a camera number 1–{n_cams} ([cameras] has {n_cams}), got {fields[0]}",
            )
        if int(num) in lenses:
            raise TrialError(path, f"{where}, column 1 (camera)", f"camera {int(num)} again")
        for key, col in (("f", 2), ("aspect", 7)):
            if not row[key] > 0:
                raise TrialError(
                    path, f"{where}, column {col} ({key})", f"must be positive, got {row[key]}"
                )
        lenses[int(num)] = Radial2(
            fx=row["f"],
            fy=row["f"] * row["aspect"],
            cx=row["cx"],
            cy=row["cy"],
            k1=row["k1"],
            k2=row["k2"],
            t1=row["t1"],
            t2=row["t2"],
            k3=row["k3"],
        )
    missing = [c for c in range(1, n_cams + 1) if c not in lenses]
    if missing:
        raise TrialError(
            path,
            None,
            f"{len(lenses)} camera lines for the {n_cams} cameras of [cameras]; "
            f"missing camera {', '.join(map(str, missing))}",
        )
    return tuple(lenses[c] for c in range(1, n_cams + 1))


# -- anipose (aniposelib) calibration.toml ----------------------------------------------------


@dataclass(frozen=True)
class AniposeCamera:
    """One camera of an anipose calibration, converted to the trial's pixel origin.

    dlt : (11,) maps lab points (anipose's frame and unit) to undistorted pixels;
    lens : its OpenCV distortion (Radial2 with t1 = p1, t2 = p2); size : (width, height).
    """

    name: str
    dlt: np.ndarray
    lens: Radial2
    size: tuple[int, int]


def _numbers(path: Path, where: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A nested list of finite numbers of the given shape, or a TrialError naming it."""
    try:
        ok = not _has_bool(value)
        arr = np.array(value, dtype=float) if ok else None
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != shape or not np.isfinite(arr).all():
        want = " × ".join(map(str, shape))
        raise TrialError(path, where, f"expected {want} finite numbers, got {value!r}"[:200])
    return arr


def _has_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return True
    return isinstance(value, list) and any(_has_bool(v) for v in value)


def read_anipose(
    path: str | Path, names: tuple[str, ...], origin: str
) -> tuple[AniposeCamera, ...]:
    """The cameras ``names`` (in that order) of an aniposelib ``calibration.toml``.

    Layout (aniposelib ``CameraGroup.dump``): one table per camera (``[cam_0]``, …) with
    ``name``, ``size`` = [width, height], ``matrix`` (3 × 3, top-left pixels), ``distortions``
    = [k1, k2, p1, p2, k3] (OpenCV), ``rotation`` (Rodrigues vector) and ``translation``,
    world → camera: x ~ K (R X + t); other tables (``[metadata]``) are ignored. Cameras are
    matched by name; a fisheye camera, a skewed matrix or more than five non-zero
    distortion coefficients cannot become a DLT plus OpenCV lens and are refused.
    """
    import tomllib

    import cv2

    path = Path(path)
    try:
        doc = tomllib.loads(_text(path))
    except tomllib.TOMLDecodeError as exc:
        raise TrialError(path, None, f"not valid TOML: {exc}") from exc
    tables = {k: v for k, v in doc.items() if isinstance(v, dict) and "name" in v}
    by_name: dict[str, str] = {}
    for key, tab in tables.items():
        name = tab["name"]
        if not isinstance(name, str):
            raise TrialError(path, f"[{key}] name", f"must be a string, got {name!r}")
        if name in by_name:
            raise TrialError(path, f"[{key}] name", f"camera {name!r} also in [{by_name[name]}]")
        by_name[name] = key
    missing = [n for n in names if n not in by_name]
    if missing:
        raise TrialError(
            path,
            None,
            f"no camera named {', '.join(map(repr, missing))} ([cameras] names); the file has "
            f"{', '.join(map(repr, by_name)) or 'no cameras'}",
        )
    out = []
    for name in names:
        key = by_name[name]
        tab = tables[key]
        for k in ("size", "matrix", "distortions", "rotation", "translation"):
            if k not in tab:
                raise TrialError(path, f"[{key}] {k}", "required key is missing")
        if tab.get("fisheye", False):
            raise TrialError(path, f"[{key}] fisheye", "fisheye cameras are not supported")
        size = _numbers(path, f"[{key}] size", tab["size"], (2,))
        if not (size > 0).all() or (size != np.round(size)).any():
            raise TrialError(
                path, f"[{key}] size", f"expected [width, height] px, got {tab['size']}"
            )
        K = _numbers(path, f"[{key}] matrix", tab["matrix"], (3, 3))
        if K[0, 1] != 0 or K[1, 0] != 0 or tuple(K[2]) != (0, 0, 1) or not (K[0, 0] > 0 < K[1, 1]):
            raise TrialError(
                path,
                f"[{key}] matrix",
                "expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (no skew)",
            )
        dist = tab["distortions"]
        n_dist = len(dist) if isinstance(dist, list) else 0
        dist = _numbers(path, f"[{key}] distortions", dist, (n_dist,)) if n_dist else dist
        if not isinstance(dist, np.ndarray) or (n_dist > 5 and np.any(dist[5:] != 0)):
            raise TrialError(
                path, f"[{key}] distortions", "expected [k1, k2, p1, p2, k3] (OpenCV's 5 terms)"
            )
        d = np.zeros(5)
        d[: min(n_dist, 5)] = dist[:5]
        rvec = _numbers(path, f"[{key}] rotation", tab["rotation"], (3,))
        t = _numbers(path, f"[{key}] translation", tab["translation"], (3,))
        R = cv2.Rodrigues(rvec)[0]
        L = from_krt(K, R, t)
        lens = Radial2(K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d)
        w, h = int(size[0]), int(size[1])
        if origin == "bottom-left":
            L, lens = flip_v(L, h), lens.flipped(h)
        out.append(AniposeCamera(name, L, lens, (w, h)))
    return tuple(out)
