"""Camera files of other tools: easyWand / DLTdv 8 / Argus camera profiles.

A camera profile (trial-format.md, "Files of other tools") has one whitespace-separated
line per camera with 12 numbers: camera number, focal length f (px), image width, image
height, principal point cx, cy (px), aspect ratio, k1, k2, t1, t2, k3 — the Bouguet /
OpenCV lens model in the trial's pixel origin. fy = f × aspect ratio (Bouguet's
fc(2) = fc(1) · AR). The width and height columns are not used (easyWand and Argus write
2·cx and 2·cy there): ``[cameras] image_size`` gives the image size.
"""

from __future__ import annotations

import math
from pathlib import Path

from dfpipe.calibration.distortion import Radial2

from .errors import TrialError

__all__ = ["PROFILE_COLUMNS", "read_profile"]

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
