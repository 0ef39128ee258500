"""DeepLabCut single-animal output: one ``.csv`` or ``.h5`` per camera.

CSV: three header rows, ``scorer``, ``bodyparts`` and ``coords`` in the first column, then
per bodypart three columns ``x, y, likelihood``; then one row per video frame, the first
column its index. HDF5 (``.h5``): the same table as a pandas DataFrame with those three
column levels (``pandas.read_hdf``, which needs PyTables: ``pip install "dfpipe[dlc]"``).
A multi-animal file (an ``individuals`` level) is refused: dfpipe reads one animal.

- Points are the bodyparts, numbered 1… in header order and named by bodypart, or the ones
  ``[tracks] bodyparts`` lists, in its order.
- A prediction whose likelihood is below ``likelihood_min`` is missing (NaN); so is one
  without a likelihood. Likelihoods must lie in [0, 1].
- Row k of the file is the k-th frame of its video; the index column must count up by one.
- Pixels are top-left (DeepLabCut's definition), as the file gives them.

Errors name the file and the line (CSV; row for HDF5) and column: a header that is not
DeepLabCut's, a cell that is not a number, an index that does not count up, x without y.
"""

from __future__ import annotations

import importlib.util
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .. import pointfiles as pf
from ..errors import TrialError
from ..parallel import thread_map
from .cache import memo, memo_all

__all__ = ["DlcCamera", "read", "read_all", "read_header", "read_stacked"]

_LEVELS = ("scorer", "bodyparts", "coords")
_COORDS = ("x", "y", "likelihood")
_MULTI = (
    "a multi-animal DeepLabCut file (an 'individuals' level): dfpipe reads single-animal "
    "files; export one individual per file"
)


@dataclass(frozen=True)
class DlcCamera:
    """One camera's predictions. data (F, P, 2) px top-left, NaN where missing or unsure."""

    path: Path
    data: np.ndarray
    names: tuple[str, ...]


@dataclass(frozen=True)
class _Raw:
    """A DeepLabCut table: bodyparts (one per x, y, likelihood triple), index (R,), values
    (R, 3B), and ``where(r, j)`` naming data row r (from 0) and value column j (from 0)."""

    path: Path
    bodyparts: list[str]
    index: np.ndarray
    values: np.ndarray
    where: Callable[[int, int | None], str]


def _header_rows(path: Path) -> list[list[str]]:
    """The first four lines of a CSV, split at commas (for the header checks)."""
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:
            rows = []
            for _ in range(4):
                line = fh.readline()
                if not line:
                    break
                rows.append([c.strip().strip('"') for c in line.rstrip("\r\n").split(",")])
    except FileNotFoundError as exc:
        raise TrialError(path, None, "file not found") from exc
    except UnicodeDecodeError:
        pf._read_text(path)  # words the error (line and byte)
        raise
    except OSError as exc:
        raise TrialError(path, None, f"cannot read: {exc}") from exc
    return rows


def _check_levels(path: Path, rows: list[list[str]], where: Callable[[int], str]) -> list[str]:
    """Header rows (scorer, bodyparts, coords; the row label first) → bodyparts per triple."""
    if len(rows) > 1 and rows[1] and rows[1][0].lower() == "individuals":
        raise TrialError(path, where(1), _MULTI)
    for i, label in enumerate(_LEVELS):
        if i >= len(rows) or not rows[i] or rows[i][0].lower() != label:
            got = pf._q(rows[i][0]) if i < len(rows) and rows[i] else "nothing"
            raise TrialError(
                path,
                where(i),
                f"expected DeepLabCut's header row {label!r} (rows scorer, bodyparts, coords), "
                f"got {got}",
            )
    n = len(rows[0])
    for i in (1, 2):
        if len(rows[i]) != n:
            raise TrialError(path, where(i), f"{len(rows[i])} fields, expected {n} as in row 1")
    coords, parts = rows[2][1:], rows[1][1:]
    if len(coords) % 3:
        raise TrialError(
            path, where(2), f"{len(coords)} columns: expected x, y, likelihood per bodypart"
        )
    names: list[str] = []
    for j in range(0, len(coords), 3):
        trip = [c.lower() for c in coords[j : j + 3]]
        if trip != list(_COORDS):
            raise TrialError(
                path,
                f"{where(2)}, column {j + 2}",
                f"expected coords x, y, likelihood, got {', '.join(coords[j : j + 3])}",
            )
        if len(set(parts[j : j + 3])) != 1 or not parts[j]:
            raise TrialError(
                path,
                f"{where(1)}, column {j + 2}",
                f"a bodypart's x, y and likelihood columns carry its name, got "
                f"{', '.join(parts[j : j + 3])}",
            )
        if parts[j] in names:
            raise TrialError(
                path,
                f"{where(1)}, column {j + 2}",
                f"bodypart {pf._q(parts[j])} appears twice (a multi-animal file? {_MULTI})",
            )
        names.append(parts[j])
    if not names:
        raise TrialError(path, where(1), "no bodyparts")
    return names


def _csv(path: Path) -> _Raw:
    rows = _header_rows(path)
    names = _check_levels(path, rows, lambda i: f"line {i + 1}")
    K = 1 + 3 * len(names)
    # A clean file (numbers only, K fields per row) goes to the fast reader; anything else
    # to the careful reader (pointfiles), which names the line.
    fast = pf._fast_rows(path, header_lines=3)
    values = fast[1] if fast is not None and fast[1].shape[1] == K else None
    if values is None:
        try:  # line lengths, quotes; header = line 1, rows after it
            t = pf._read_csv(path)
        except TrialError as exc:  # rows count from the first data row, after 3 header rows
            where = re.sub(r"\(row (\d+)\)", lambda m: f"(row {int(m[1]) - 2})", exc.where or "")
            raise TrialError(path, where or None, exc.message) from exc
        if len(t.rows) < 2 or any(len(r) != K for r in t.rows[:2]):
            raise TrialError(path, "line 2", "expected DeepLabCut's three header rows")
        body = pf._Csv(path, t.cols, t.rows[2:], t.lines[2:])
        first = np.asarray([r[0] for r in body.rows], dtype=object)
        idx, _miss = pf._parse(pd.Series(first, dtype=object))
        bad = np.flatnonzero(~np.isfinite(idx))
        if bad.size:
            r = int(bad[0])
            raise TrialError(
                path,
                body.where(r, 0),
                f"index {pf._q(first[r])} is not a frame number (a labeled-data file? give "
                "the output of an analysed video)",
            )
        rest = pf._Csv(path, t.cols[1:], [r[1:] for r in body.rows], body.lines)
        try:
            vals = pf._numbers(rest)
        except TrialError as exc:  # renumber the column: the index is column 1
            raise TrialError(path, _shift(exc.where), exc.message) from exc
        values = np.column_stack([idx, vals]) if len(vals) else np.empty((0, K))

    def where(r: int, j: int | None = None) -> str:
        at = f"line {r + 4} (row {r + 1})"
        if j is None:
            return at
        col = "index" if j < 0 else f"{names[j // 3]} {_COORDS[j % 3]}"
        return f"{at}, column {j + 2} ({col})"

    return _Raw(path, names, values[:, 0], values[:, 1:], where)


def _shift(where: str | None) -> str | None:
    """``…, column 3 'x'`` of the table without its index → column 4."""
    if where is None or ", column " not in where:
        return where
    head, tail = where.split(", column ", 1)
    num, _, rest = tail.partition(" ")
    return f"{head}, column {int(num) + 1} {rest}".rstrip()


def _h5(path: Path) -> _Raw:
    if importlib.util.find_spec("tables") is None:
        raise TrialError(
            path,
            None,
            'reading DeepLabCut .h5 files needs PyTables: pip install "dfpipe[dlc]" (or give '
            "the .csv DeepLabCut writes beside it)",
        )
    if not path.is_file():
        raise TrialError(path, None, "file not found")
    try:
        df = pd.read_hdf(path)
    except (ValueError, KeyError):  # several tables in the file: DeepLabCut's key
        try:
            df = pd.read_hdf(path, key="df_with_missing")
        except Exception as exc:
            raise TrialError(path, None, f"not a DeepLabCut table: {exc}") from exc
    except Exception as exc:
        raise TrialError(path, None, f"cannot read as HDF5: {exc}") from exc
    if not isinstance(df, pd.DataFrame) or not isinstance(df.columns, pd.MultiIndex):
        raise TrialError(path, None, "not a DeepLabCut table (no scorer/bodyparts/coords columns)")
    levels = [str(n).lower() for n in df.columns.names]
    if "individuals" in levels:
        raise TrialError(path, "columns", _MULTI)
    if levels != list(_LEVELS):
        raise TrialError(
            path, "columns", f"column levels {levels}, expected DeepLabCut's {list(_LEVELS)}"
        )
    rows = [
        [lvl, *[str(v) for v in df.columns.get_level_values(i)]] for i, lvl in enumerate(_LEVELS)
    ]
    names = _check_levels(path, rows, lambda i: f"column level {_LEVELS[i]!r}")
    try:
        values = df.to_numpy(dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TrialError(path, None, f"the predictions are not numbers: {exc}") from exc
    try:
        index = pd.to_numeric(pd.Series(df.index), errors="raise").to_numpy(dtype=float)
    except (TypeError, ValueError) as exc:
        raise TrialError(
            path, "index", "not frame numbers (a labeled-data file? give the output of an "
            "analysed video)",
        ) from exc  # fmt: skip

    def where(r: int, j: int | None = None) -> str:
        at = f"row {r + 1}"
        if j is None:
            return at
        return f"{at}, column {'index' if j < 0 else f'{names[j // 3]} {_COORDS[j % 3]}'}"

    bad = np.abs(values) > 1e9
    if bad.any():
        r, j = np.argwhere(bad)[0]
        raise TrialError(path, where(int(r), int(j)), "not a finite coordinate of plausible size")
    return _Raw(path, names, index, values, where)


def _checked(t: _Raw) -> None:
    """Index counting up by one, likelihoods in [0, 1], x and y together."""
    idx = t.index
    if len(idx):
        exp = idx[0] + np.arange(len(idx))
        off = np.flatnonzero((idx != exp) | (idx != np.round(idx)))
        if off.size:
            r = int(off[0])
            raise TrialError(
                t.path,
                t.where(r, -1),
                f"index {idx[r]:g}, expected {exp[r]:g}: the index counts up by one (row k "
                "is the k-th frame of the video)",
            )
    B = len(t.bodyparts)
    v = t.values.reshape(len(idx), B, 3)
    lik = v[..., 2]
    # NaN-ignoring min and max first (no temporaries); the cell only when one is out
    if lik.size and (np.fmin.reduce(lik, axis=None) < 0 or np.fmax.reduce(lik, axis=None) > 1):
        r, b = (int(x) for x in np.argwhere((lik < 0) | (lik > 1))[0])
        raise TrialError(t.path, t.where(r, 3 * b + 2), f"likelihood {lik[r, b]:g} outside [0, 1]")
    partial = np.isnan(v[..., 0]) != np.isnan(v[..., 1])  # values are finite or NaN
    if partial.any():
        r, b = (int(x) for x in np.argwhere(partial)[0])
        j = 3 * b + (0 if np.isnan(v[r, b, 0]) else 1)
        raise TrialError(
            t.path, t.where(r, j), f"missing, but the other is given: {pf._PIXEL_PAIR}"
        )


def read_header(path: str | Path) -> tuple[str, ...]:
    """The bodyparts of a DeepLabCut CSV or .h5, in header order (for ``dfpipe init``)."""
    path = Path(path)
    if path.suffix.lower() in (".h5", ".hdf5"):
        return tuple(_table(path).bodyparts)
    return tuple(_check_levels(path, _header_rows(path), lambda i: f"line {i + 1}"))


def _load(path: Path) -> _Raw:
    t = _h5(path) if path.suffix.lower() in (".h5", ".hdf5") else _csv(path)
    _checked(t)
    return t


def _table(path: Path) -> _Raw:
    return memo("dlc-table", path, None, lambda: _load(path))


def read(
    path: str | Path,
    bodyparts: tuple[str, ...] | None = None,
    likelihood_min: float = 0.9,
    where_key: str = "[tracks] bodyparts",
) -> DlcCamera:
    """One camera's DeepLabCut file → DlcCamera, data (F, P, 2) px top-left.

    bodyparts : the bodyparts to use, in point order (default: all, in header order);
    likelihood_min : predictions below it are NaN.
    """
    return _camera(_table(Path(path)), bodyparts, likelihood_min, where_key)


def read_all(
    paths: list[Path], bodyparts: tuple[str, ...] | None = None, likelihood_min: float = 0.9
) -> list[DlcCamera]:
    """Every camera's file → DlcCamera each, parsed in parallel (``memo_all``).

    bodyparts : as ``read``; default: the first file's, in its header order, for every file.
    """
    tables = memo_all("dlc-table", [Path(p) for p in paths], _load)
    first = _camera(tables[0], bodyparts, likelihood_min, "[tracks] bodyparts")
    names = bodyparts or first.names
    return [first, *thread_map(lambda t: _camera(t, names, likelihood_min), tables[1:])]


def read_stacked(
    paths: list[Path], bodyparts: tuple[str, ...] | None = None, likelihood_min: float = 0.9
) -> tuple[np.ndarray, tuple[str, ...]] | None:
    """``read_all`` as one (F, P, C, 2) array (each camera written into its slice in its
    own thread, no stacked copy) and the point names; None when the files' frame counts
    differ (then ``read_all``)."""
    tables = memo_all("dlc-table", [Path(p) for p in paths], _load)
    if len({len(t.index) for t in tables}) != 1:
        return None
    names = _pick(tables[0], bodyparts, "[tracks] bodyparts")[1]
    for t in tables[1:]:
        _pick(t, bodyparts or names, "[tracks] bodyparts")  # every file's error first
    out = np.empty((len(tables[0].index), len(names), len(tables), 2))

    def fill(c: int) -> None:
        _camera(tables[c], bodyparts or names, likelihood_min, out=out[:, :, c])

    thread_map(fill, range(len(tables)))
    return out, names


def _pick(
    t: _Raw, bodyparts: tuple[str, ...] | None, where_key: str
) -> tuple[list[int], tuple[str, ...]]:
    """The bodypart columns (indices into the file's) and names of the points, in order."""
    names = list(t.bodyparts)
    if bodyparts is None:
        pick = list(range(len(names)))
    else:
        pos = {n: i for i, n in enumerate(names)}
        missing = [b for b in bodyparts if b not in pos]
        if missing:
            raise TrialError(
                t.path,
                "header",
                f"no bodypart {pf._q(missing[0])} ({where_key}); the file's bodyparts: "
                f"{', '.join(names)}",
            )
        pick = [pos[b] for b in bodyparts]
    return pick, tuple(names[i] for i in pick)


def _camera(
    t: _Raw,
    bodyparts: tuple[str, ...] | None,
    likelihood_min: float,
    where_key: str = "[tracks] bodyparts",
    out: np.ndarray | None = None,
) -> DlcCamera:
    """The camera's points (F, P, 2), written into ``out`` when given."""
    pick, names = _pick(t, bodyparts, where_key)
    v = t.values.reshape(len(t.index), len(t.bodyparts), 3)
    if pick != list(range(len(t.bodyparts))):
        v = v[:, pick]
    if out is None:
        out = np.empty(v.shape[:2] + (2,))
    out[...] = v[..., :2]
    out[~(v[..., 2] >= likelihood_min)] = np.nan  # a NaN likelihood too: missing
    return DlcCamera(t.path, out, names)
