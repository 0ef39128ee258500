"""DLTdv 8 sparse ``xypts.tsv`` files (DLTdv 8's "sparse format" export).

Layout (DLTdv 8's ``sparseSave``: MATLAB's ``[I, J, V] = find(xypts)``), tab-separated:

- line 1: a title (DLTdv writes "Sparse format camera coordinates file"), not data;
- line 2: ``rows  columns  entries`` of the full matrix, three integers;
- lines 3…: one entry per line, ``row  column  value``: a 1-based frame row and matrix
  column, and the pixel coordinate (DLTdv writes 6 decimals).

The full matrix is DLTdv's flat xypts table: rows are frames, column ``j`` (1-based) holds
point ``(j − 1) // 2C + 1``, camera ``((j − 1) % 2C) // 2 + 1``, x for odd ``j`` and y for
even. A cell with no entry (or an entry of exactly 0, which DLTdv reads back as "not
digitised") is missing. Point names come from the ``<prefix>pointNames.tsv`` beside the
file when it exists (line 1 a header, then one name per line), else ``pt1``, ``pt2``, ….
Pixels are as DLTdv 8 digitised them (top-left, set ``[cameras] origin`` accordingly).

Errors name the line (and the field, 1–3): a line 2 that is not three integers, a column
count that is not 2 per point and camera, a row or column outside the matrix, an entry
given twice, a value that is not a finite number within 1e9, a camera with x but not y (or
y but not x) in a frame, and an entry count that differs from line 2's.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd

from .. import pointfiles as pf
from ..errors import TrialError
from ..pointfiles import PointTable
from .cache import memo

__all__ = ["point_names_file", "read"]

_BOUND = float(pf._BOUND)
_FIELDS = ("row", "column", "value")


def point_names_file(path: Path) -> Path:
    """The ``pointNames.tsv`` that DLTdv 8 writes beside ``<prefix>xypts.tsv``."""
    name = path.name
    stem = name[: -len("xypts.tsv")] if name.lower().endswith("xypts.tsv") else path.stem
    return path.with_name(f"{stem}pointNames.tsv")


def _size_line(path: Path, line: str) -> tuple[int, int, int]:
    cells = line.split()
    try:
        vals = [int(c) for c in cells]
    except ValueError:
        vals = []
    if len(vals) != 3 or min(vals, default=-1) < 0:
        hint = ""
        if "," in line or "_cam" in line:
            hint = ' (a flat xypts CSV? then [tracks] format = "dltdv")'
        raise TrialError(
            path,
            "line 2",
            f"expected 'rows<TAB>columns<TAB>entries' of DLTdv 8's sparse format, got "
            f"{pf._q(line.strip())}{hint}",
        )
    return vals[0], vals[1], vals[2]


def _careful(path: Path, lines: list[str], n_rows: int, n_cols: int) -> np.ndarray:
    """(N, 3) entries, line by line; TrialError at the first bad line (the error path)."""
    out = np.empty((len(lines), 3))
    for i, line in enumerate(lines):
        where = f"line {i + 3}"
        if not line.strip():
            raise TrialError(path, where, "empty line before the last entry")
        cells = line.split("\t")
        if len(cells) != 3:
            raise TrialError(path, where, f"{len(cells)} fields, expected 3: row, column, value")
        for k, cell in enumerate(cells):
            try:
                v = float(cell)
            except ValueError:
                v = np.nan
            if not np.isfinite(v) or abs(v) > _BOUND:
                raise TrialError(
                    path,
                    f"{where}, field {k + 1} ({_FIELDS[k]})",
                    f"not a finite number of plausible size: {pf._q(cell.strip())}",
                )
            out[i, k] = v
    return out


def _check_entries(path: Path, e: np.ndarray, n_rows: int, n_cols: int) -> None:
    """Rows and columns: whole numbers inside the matrix, each cell at most once."""
    for k, n in ((0, n_rows), (1, n_cols)):
        v = e[:, k]
        bad = (v != np.round(v)) | (v < 1) | (v > n)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise TrialError(
                path,
                f"line {i + 3}, field {k + 1} ({_FIELDS[k]})",
                f"{e[i, k]:g} is not a {_FIELDS[k]} of the {n_rows} × {n_cols} matrix "
                "(1-based, from line 2)",
            )
    flat = (e[:, 0].astype(np.int64) - 1) * n_cols + (e[:, 1].astype(np.int64) - 1)
    order = np.argsort(flat, kind="stable")
    dup = np.flatnonzero(np.diff(flat[order]) == 0)
    if dup.size:
        i, j = sorted((int(order[dup[0]]), int(order[dup[0] + 1])))
        raise TrialError(
            path,
            f"line {j + 3}",
            f"row {e[j, 0]:.0f}, column {e[j, 1]:.0f} is given twice (also on line {i + 3})",
        )


def _names(path: Path, n_points: int) -> tuple[str, ...]:
    side = point_names_file(path)
    if not side.is_file():
        return tuple(f"pt{p + 1}" for p in range(n_points))
    lines = [ln.strip() for ln in pf._read_text(side).splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    names = lines[1:]
    if len(names) != n_points or not all(names) or len(set(names)) != len(names):
        raise TrialError(
            side,
            None,
            f"expected a header line and {n_points} distinct point names (one per line) for "
            f"{path.name}, got {len(names)} lines after the header",
        )
    return tuple(names)


def _read(path: Path, n_cameras: int) -> PointTable:
    text = pf._read_text(path)
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if len(lines) < 2:
        raise TrialError(path, None, "expected a title line and a 'rows columns entries' line")
    n_rows, n_cols, n_entries = _size_line(path, lines[1])
    if n_cols % (2 * n_cameras):
        raise TrialError(
            path,
            "line 2",
            f"{n_cols} columns is not 2 per point and camera for {n_cameras} cameras",
        )
    body = lines[2:]
    e = None
    if body and "\t\t" not in text and not any(not ln.strip() for ln in body):
        try:
            df = pd.read_csv(
                io.StringIO("\n".join(body)),
                sep="\t",
                header=None,
                names=list(_FIELDS),
                dtype=np.float64,
                engine="c",
                na_filter=False,
            )
            e = df.to_numpy()
            if e.shape != (len(body), 3) or not (np.abs(e) <= _BOUND).all():
                e = None
        except (ValueError, pd.errors.ParserError):
            e = None
    if e is None:
        e = _careful(path, body, n_rows, n_cols)
    if len(e) != n_entries:
        raise TrialError(
            path,
            "line 2",
            f"says {n_entries} entries, the file has {len(e)} (a truncated file?)",
        )
    _check_entries(path, e, n_rows, n_cols)
    full = np.full((n_rows, n_cols), np.nan)
    r, c = e[:, 0].astype(np.int64) - 1, e[:, 1].astype(np.int64) - 1
    full[r, c] = np.where(e[:, 2] == 0, np.nan, e[:, 2])
    P = n_cols // (2 * n_cameras)
    data = full.reshape(n_rows, P, n_cameras, 2)
    seen = np.isfinite(data)
    partial = seen.any(axis=-1) & ~seen.all(axis=-1)  # (F, P, C)
    if partial.any():
        f, p, cam = (int(x) for x in np.argwhere(partial)[0])
        have = 0 if seen[f, p, cam, 0] else 1
        col = 1 + p * 2 * n_cameras + cam * 2 + have
        i = int(np.flatnonzero((r == f) & (c == col - 1))[0])
        raise TrialError(
            path,
            f"line {i + 3}",
            f"row {f + 1}, column {col} ({'xy'[have]} of point {p + 1}, camera {cam + 1}) has "
            f"no {'yx'[have]} entry: {pf._PIXEL_PAIR}",
        )
    return PointTable(path, data, _names(path, P))


def read(path: str | Path, n_cameras: int) -> PointTable:
    """A DLTdv 8 sparse xypts.tsv → PointTable, data (F, P, C, 2) px, NaN where missing."""
    path = Path(path)
    return memo("dltdv-tsv", path, n_cameras, lambda: _read(path, n_cameras))
