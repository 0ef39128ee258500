"""Readers and writers for the point files of a trial (the only CSV code in dfpipe).

- 2D "xypts" files (DLTdv layout): one header row, then one row per frame, columns
  ``<pt>_cam<c>_<X|Y>``, with ``<pt>`` either ``pt<N>`` (DLTdv 5–8) or a point name (DLTdv 8.4
  names its points and may write ``_U``/``_V`` for the two pixel coordinates). Points are
  numbered 1… in the order of their first column. A camera sees a point with both pixel
  coordinates or neither: one of the pair missing is an error.
- 3D track files: columns ``<pt>_X, <pt>_Y, <pt>_Z`` per point (lab frame, z up); a point has
  all three coordinates or none.
- Control-point files: header ``X,Y,Z,cam1_X,cam1_Y,…``; every row needs its lab X, Y, Z; pixel
  pairs as in xypts files.
- DLT coefficient files: no header, 11 rows × C columns (comma or white space); blank lines are
  skipped; every cell must be a finite number.

Text: UTF-8, with or without a byte-order mark (Excel's "CSV UTF-8"); any line ending. Anything
else is an error naming the line and byte offset. Fields are separated by commas; a header
that is one column holding ``;`` or a tab gets an error saying so.

Header first: its layout (duplicate columns, names, the camera count) is checked before any
data row is split or parsed, so a file with the wrong layout gets a header error.

Rows (point files): line 1 is the header and every following line is one row, with exactly as
many fields as the header; row r (from 1) is line r + 1. Empty lines at the end of the file are
ignored; an empty line before the last row is an error (a frame where nothing was seen is a row
of empty cells, ``,,…``), as is a short or long row. Messages name both, "line 11 (row 10)":
the frame of a tracks row is ``first_frame + row − 1``, which the caller knows.

Cells: missing is empty, ``NaN`` or ``NA`` in any case, also ``-nan``/``+nan`` (C's printf),
with white space around it, quoted or not. Anything else must be a decimal number (``1.5``,
``-2e3``) with |value| ≤ 1e9: px, mm or m, that is beyond any image or arena, so an overflow
or a sentinel rather than a coordinate. ``inf``, larger values and text are errors naming the
line and the column (from 1).

Arrays: 2D points (F, P, C, 2) in px, 3D points (F, P, 3) in the trial's unit.
"""

from __future__ import annotations

import codecs
import csv
import functools
import io
import itertools
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import TrialError
from .fsguard import read_input
from .io import atomic_write
from .parallel import in_thread_map, thread_budget, thread_map

__all__ = [
    "PointTable",
    "dlt_text",
    "read_control",
    "read_dlt",
    "read_xypts",
    "read_xypts_header",
    "read_xyz",
    "write_dlt",
    "write_xypts",
    "write_xyz",
]

MAX_COLUMNS = 100_000
"""Most columns of a point file: 100 cameras × 500 points × 2 (a header of millions of
columns is refused at once, not parsed)."""

_BOUND = "1e9"  # the largest |value| in a point file (px, mm or m), see the module docstring

_XY_RE = re.compile(r"^(?P<pt>.+)_cam(?P<cam>\d+)_(?P<ax>[XYUV])$", re.IGNORECASE)
_XYZ_RE = re.compile(r"^(?P<pt>.+)_(?P<ax>[XYZ])$", re.IGNORECASE)
_NUMBER = re.compile(r"\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?\s*$")  # a finite decimal
_MISSING = frozenset({"", "nan", "-nan", "+nan", "na"})  # compared stripped and lower-cased
_LINE_BREAK = re.compile(rb"\r\n|\r|\n")
_PIXEL_PAIR = "a camera sees a point with both pixel coordinates or neither"
_QUOTE_MAX = 40  # characters of a cell's text quoted in a message; longer ones end in '…'


def _cut(text: str) -> str:
    """A cell's text for a message, cut to ``_QUOTE_MAX`` characters ending in '…'."""
    return text if len(text) <= _QUOTE_MAX else text[: _QUOTE_MAX - 1] + "…"


def _q(text: str) -> str:
    """A cell's text quoted for a message (``_cut`` short)."""
    return repr(_cut(text))


@dataclass(frozen=True)
class PointTable:
    """Points read from a file. data: (F, P, C, 2) or (F, P, 3); names: P point labels."""

    path: Path
    data: np.ndarray
    names: tuple[str, ...]

    @property
    def n_frames(self) -> int:
        return self.data.shape[0]

    @property
    def n_points(self) -> int:
        return self.data.shape[1]


@dataclass(frozen=True)
class _Csv:
    """A point file split into cells: header, R data rows of len(cols) cells, their file lines."""

    path: Path
    cols: list[str]
    rows: list[list[str]]
    lines: list[int]

    def where(self, r: int, j: int | None = None) -> str:
        """``line 11 (row 10), column 3 'pt1_cam2_X'`` for data row index r (from 0), column j."""
        at = f"line {self.lines[r]} (row {r + 1})"
        return at if j is None else f"{at}, column {j + 1} {_q(self.cols[j])}"


def _read_text(path: Path) -> str:
    """The text of a file in UTF-8 (a byte-order mark is dropped), else a TrialError."""
    raw = read_input(path)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        # exc.start counts from after the BOM that utf-8-sig removed
        at = exc.start + (len(codecs.BOM_UTF8) if raw.startswith(codecs.BOM_UTF8) else 0)
        line = len(_LINE_BREAK.findall(raw, 0, at)) + 1
        raise TrialError(
            path,
            f"line {line}",
            f"not UTF-8 text (byte 0x{raw[at]:02x} at offset {at}); save it as UTF-8, "
            'e.g. Excel\'s "CSV UTF-8"',
        ) from exc


def _read_head(path: Path) -> str:
    """The text of the header line (with its newline) when it can be told apart cheaply,
    else the whole file's text (``_read_text``, which words any decoding error).

    The header is one line when it holds no quote (a quoted cell may span lines) and ends
    in LF or CRLF; reading just that line keeps a large file from being decoded when its
    rows go to the fast reader anyway.
    """
    try:
        with open(path, "rb") as fh:
            head = fh.readline(_HEADER_MAX)
    except OSError:
        return _read_text(path)  # words the error
    if head.endswith(b"\n") and b'"' not in head and b"\r" not in head[:-2]:
        try:
            return head.decode("utf-8-sig")
        except UnicodeDecodeError:
            pass
    return _read_text(path)


def _blank(record: list[str]) -> bool:
    return len(record) <= 1 and not "".join(record).strip()


def _read_csv(path: Path, header_only: bool = False, text: str | None = None) -> _Csv:
    """Split a point file into header and rows; TrialError for a row of the wrong length.

    text : the file's text when already read (``_read_text``), else it is read here.
    """
    text = _read_text(path) if text is None else text
    end_of_header = text.find("\n")
    if text.count(",", 0, end_of_header if end_of_header >= 0 else len(text)) >= MAX_COLUMNS:
        _check_columns(path, [""] * (MAX_COLUMNS + 1), "")  # refused before it is split
    reader = csv.reader(io.StringIO(text, newline=""))
    records: list[tuple[int, list[str]]] = []  # (first line, fields)
    end = 0
    try:
        for record in reader:
            records.append((end + 1, record))
            end = reader.line_num
            if header_only:
                break
    except csv.Error as exc:
        raise TrialError(path, f"line {end + 1}", f"not a CSV row: {exc}") from exc
    if not records or _blank(records[0][1]):
        if not text.strip():
            raise TrialError(path, "header", "empty file: expected a header row")
        raise TrialError(path, "line 1", "empty line: expected the header row")
    cols = [c.strip().strip('"') for c in records[0][1]]
    while _blank(records[-1][1]):  # empty lines at the end are fine
        records.pop()
    data = records[1:]
    for r, (line, record) in enumerate(data):
        where = f"line {line} (row {r + 1})"
        if _blank(record):
            raise TrialError(
                path,
                where,
                "empty line before the last row: every row has one field per header column "
                "(a row of empty cells, ',,…', for a frame where nothing was seen)",
            )
        if len(record) != len(cols):
            hint = " (a truncated row?)" if len(record) < len(cols) else ""
            raise TrialError(
                path,
                where,
                f"{len(record)} fields, expected {len(cols)}, one per header column{hint}",
            )
    return _Csv(path, cols, [rec for _, rec in data], [line for line, _ in data])


# The missing-value spellings the fast reader is told about (the careful path accepts any case)
_NA_FAST = ["", "NaN", "nan", "NAN", "NA", "na", "-nan", "+nan", "-NaN", "+NaN"]
_WHITE = b" \t\n\r\f\v"
_CHUNK = 1 << 24  # bytes per read while looking for empty lines
_HEADER_MAX = 1 << 24  # a longer first line is not a point-file header (careful path)
_EMPTY_LINES = (b"\n\n", b"\n\r\n", b"\r\r")  # an empty line inside the rows


def _span(path: Path, header_lines: int) -> tuple[str, int, int] | None:
    """(first header line, first and end byte of the rows) of a file, else None.

    None unless the header is ``header_lines`` lines of UTF-8, each ending in a newline,
    the first with at least two fields, and rows follow. The rows end before the trailing
    white space (read from the end of the file: nothing else is read here).
    """
    with open(path, "rb") as fh:
        head = fh.readline(_HEADER_MAX)
        if not head.endswith(b"\n"):
            return None
        try:
            header = head.decode("utf-8-sig").rstrip("\r\n")
        except UnicodeDecodeError:
            return None
        for _ in range(header_lines - 1):
            if not fh.readline(_HEADER_MAX).endswith(b"\n"):
                return None
        start, stop = fh.tell(), fh.seek(0, 2)
        while stop > start:  # trailing white space, a block at a time from the end
            block = min(stop - start, 1 << 16)
            fh.seek(stop - block)
            kept = len(fh.read(block).rstrip(_WHITE))
            stop -= block - kept
            if kept:
                break
    if "," not in header or stop <= start:
        return None
    return header, start, stop


def _has_empty_line(path: Path, start: int, stop: int) -> bool:
    """Whether bytes [start, stop) of the file hold an empty line (the line before
    ``start`` ended in a newline)."""
    with open(path, "rb") as fh:
        fh.seek(start - 1)
        tail, pos = b"", start - 1
        while pos < stop:
            chunk = tail + fh.read(min(_CHUNK, stop - pos))
            if any(e in chunk for e in _EMPTY_LINES):
                return True
            pos += len(chunk) - len(tail)
            tail = chunk[-2:]
    return False


class _Window(io.RawIOBase):
    """Bytes [start, stop) of an open binary file, as a stream (for pyarrow's reader)."""

    def __init__(self, fh, start: int, stop: int) -> None:
        fh.seek(start)
        self._fh, self._left = fh, stop - start

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        n = self._fh.readinto(memoryview(b)[: min(len(b), self._left)]) if self._left else 0
        self._left -= n
        return n


_SPLIT_BYTES = 32 << 20  # a file's rows this large or more are parsed in parallel pieces


def _reader(fh, start: int, stop: int, names: list[str], threads: bool):
    """pyarrow's streaming CSV reader over bytes [start, stop) of fh: K float columns."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    return pacsv.open_csv(
        _Window(fh, start, stop),
        read_options=pacsv.ReadOptions(column_names=names, use_threads=threads),
        parse_options=pacsv.ParseOptions(quote_char=False, ignore_empty_lines=False),
        convert_options=pacsv.ConvertOptions(
            column_types=dict.fromkeys(names, pa.float64()),
            null_values=_NA_FAST,
            strings_can_be_null=False,
        ),
    )


class _MoreRows(Exception):
    """A piece of a file held more rows than its newlines said (lone CR line ends)."""


def _fill(batches, values: np.ndarray, r: int, grow: bool) -> tuple[np.ndarray, int, int]:
    """Record batches into values[r:] (grown by half when ``grow`` and full) → (values,
    rows end, nulls). More rows than values holds, without ``grow``: _MoreRows."""
    import pyarrow as pa

    nulls = 0
    counted: list[pa.RecordBatch] = []  # batches whose nulls are not counted yet

    def count() -> int:
        # Per group of batches, in C++: one Python wrapper per column and batch costs
        # ~3 µs: 0.1–0.3 s for the 117 columns × 363 batches of a 100k-frame file, GIL held.
        total = sum(col.null_count for col in pa.Table.from_batches(counted).columns)
        counted.clear()
        return total

    for batch in batches:
        n = batch.num_rows
        if r + n > len(values):
            if not grow:
                raise _MoreRows
            grown = np.empty((max(r + n, len(values) * 3 // 2), values.shape[1]))
            grown[:r] = values[:r]
            values = grown
        if _row_major_tensors():  # one C++ transpose per batch (nulls → NaN), not K copies
            values[r : r + n] = np.asarray(batch.to_tensor(null_to_nan=True, row_major=True))
            counted.append(batch)
            if len(counted) == _COUNT_BATCHES:
                nulls += count()
        else:
            for j, col in enumerate(batch.columns):
                values[r : r + n, j] = col.to_numpy(zero_copy_only=False)
                nulls += col.null_count
        r += n
    if counted:
        nulls += count()
    return values, r, nulls


_COUNT_BATCHES = 8  # record batches (~1 MB of text each) whose nulls are counted together


@functools.cache
def _row_major_tensors() -> bool:
    import pyarrow as pa

    try:  # pyarrow ≥ 16: RecordBatch.to_tensor(null_to_nan=, row_major=)
        batch = pa.record_batch([pa.array([1.0, None])], names=["a"])
        return bool(np.isnan(np.asarray(batch.to_tensor(null_to_nan=True, row_major=True))[1, 0]))
    except (AttributeError, TypeError):
        return False


def _pieces(path: Path, start: int, stop: int, n: int) -> list[tuple[int, int, int]]:
    """Bytes [start, stop) cut into n pieces at line ends → (first byte, end byte, lines)
    each; the lines counted by their newlines (the last piece's final line has none)."""
    cuts = [start]
    with open(path, "rb") as fh:
        for i in range(1, n):
            fh.seek(start + (stop - start) * i // n)
            fh.readline()  # to the start of the next line
            cuts.append(min(max(fh.tell(), cuts[-1]), stop))
    cuts.append(stop)

    def lines(ab: tuple[int, int]) -> int:
        count = 0
        with open(path, "rb") as fh:
            fh.seek(ab[0])
            left = ab[1] - ab[0]
            while left > 0:
                chunk = fh.read(min(_CHUNK, left))
                count += chunk.count(b"\n")
                left -= len(chunk)
        return count

    spans = [(a, b) for a, b in itertools.pairwise(cuts) if b > a]
    counts = thread_map(lines, spans)
    counts[-1] += 1
    return [(a, b, k) for (a, b), k in zip(spans, counts, strict=True)]


def _fast_rows(path: Path, header_lines: int = 1) -> tuple[str, np.ndarray] | None:
    """First header line and (R, K) values of a plain numeric CSV, else None.

    The rows after ``header_lines`` header lines go through pyarrow's CSV reader (exact
    float parsing, C++, the GIL released), one block at a time into the (R, K) array, so
    reading needs about the memory of the values and the file is read once; a large file
    is cut at line ends into one piece per core, parsed in threads into its rows of the
    array. K is the header's field count. Anything but plain numbers and ``_NA_FAST``
    gives None, and the careful path decides and words the error: a row with another field
    count, an empty line before the last row, a quoted cell (quotes are not special here),
    a word, a value beyond the bound (``inf`` too), a NaN spelled otherwise.
    """
    import pyarrow as pa

    span = _span(path, header_lines)
    if span is None:
        return None
    header, start, stop = span
    K = header.count(",") + 1
    names = [f"c{j}" for j in range(K)]
    # one piece per core, unless the cores already read other files (DeepLabCut's cameras)
    n = 1 if in_thread_map() else min(thread_budget(), (stop - start) // _SPLIT_BYTES)
    values = None
    try:
        if n >= 2:
            pieces = _pieces(path, start, stop, n)
            offsets = np.cumsum([0] + [k for _, _, k in pieces])
            values = np.empty((int(offsets[-1]), K))

            def parse(i: int) -> tuple[int, int]:
                a, b, k = pieces[i]
                r0 = int(offsets[i])
                with open(path, "rb") as fh:
                    try:
                        _, end, nulls = _fill(_reader(fh, a, b, names, True), values, r0, False)
                    except _MoreRows:
                        return 1, 0
                return end - r0 - k, nulls  # 0: as many rows as lines

            done = thread_map(parse, range(len(pieces)))
            if any(d for d, _ in done):  # lone CR line ends: one piece, as below
                values = None
            else:
                r, nulls = len(values), sum(x for _, x in done)
        if values is None:
            with open(path, "rb") as fh:  # rows expected: from the newlines of the first MiB
                fh.seek(start)
                first = fh.read(min(stop - start, 1 << 20))
                rows = first.count(b"\n") + 1
                if len(first) < stop - start:
                    rows = int(rows * (stop - start) / len(first) * 1.1) + 16
                values, r, nulls = _fill(
                    _reader(fh, start, stop, names, True), np.empty((rows, K)), 0, True
                )
    except (pa.ArrowInvalid, ValueError):
        return None  # a cell that is not a number, a row with more or fewer fields
    values = values[:r]
    if not _within_bound(values):
        return None
    nan = np.isnan(values)
    # A NaN that is not a null was spelled otherwise ("Nan", "nan(0x1)"): the careful path
    # knows which spellings are missing values.
    if np.count_nonzero(nan) != nulls:
        return None
    # The reader takes an empty line for a row of nulls, which an empty row (",,,") also is.
    if nulls and nan.all(axis=1).any() and _has_empty_line(path, start, stop):
        return None
    return header, values


def _fast_values(path: Path) -> tuple[list[str], np.ndarray] | None:
    """Header and (R, K) values of a clean point file by the fast reader, else None.

    Clean (``_scan``): no quotes, every row with as many fields as the header, every cell a
    number within the bound or a common missing spelling. The fast reader (``_fast_rows``)
    reads such a file several times faster than the careful path (``_read_csv`` +
    ``_numbers``), which decides, and words the error, for anything else: None sends the
    caller there.
    """
    fast = _fast_rows(path)
    if fast is None:
        return None
    header, values = fast
    return [c.strip().strip('"') for c in header.split(",")], values


def _within_bound(values: np.ndarray) -> bool:
    """Every non-NaN value within ±``_BOUND`` (NaN-ignoring max and min: no temporary)."""
    if not values.size:
        return True
    hi, lo = np.fmax.reduce(values, axis=None), np.fmin.reduce(values, axis=None)
    return bool(np.isnan(hi) or (hi <= float(_BOUND) and lo >= -float(_BOUND)))


def _load(
    path: Path, layout: Callable[[list[str]], tuple[list[str], np.ndarray]]
) -> tuple[_Csv | Path, list[str], np.ndarray, np.ndarray]:
    """(split file or its path, names, index, (R, K) values) of a point file; TrialError if bad.

    The header goes through ``layout`` (header columns → point names and column index, or a
    TrialError) before any row is split or parsed, so a file with the wrong layout (another
    delimiter, say) gets a header error, not a cell error. A clean file is then read by the
    fast reader (``_fast_values``) without being decoded here; anything else is decoded once
    and split by the careful path, which comes back with the split file. Where the fast one
    sufficed, the path stands in for it (``_check_whole`` splits the file only to word an
    error).
    """
    cols = _read_csv(path, header_only=True, text=_read_head(path)).cols
    names, index = layout(cols)
    fast = _fast_values(path)
    if fast is not None and fast[0] == cols:  # a quoted comma in the header: careful path
        return path, names, index, fast[1]
    t = _read_csv(path)
    return t, names, index, _numbers(t)


def _parse(cells: pd.Series) -> tuple[np.ndarray, np.ndarray]:
    """Cell texts → (values, missing): values NaN where missing or not a number."""
    values = pd.to_numeric(cells, errors="coerce").to_numpy(dtype=float, copy=True)
    missing = np.zeros(len(values), dtype=bool)
    nan = np.flatnonzero(np.isnan(values))
    if nan.size:  # missing spellings, and numbers in stray quotes or white space
        norm = cells.iloc[nan].str.strip().str.strip('"').str.strip()
        missing[nan] = norm.str.lower().isin(_MISSING).to_numpy()
        values[nan] = pd.to_numeric(norm, errors="coerce").to_numpy(dtype=float)
    values[missing] = np.nan
    return values, missing


def _numbers(t: _Csv) -> np.ndarray:
    """The cells of a point file → (R, K) floats, NaN where missing; TrialError at a bad cell."""
    K = len(t.cols)
    if not t.rows:
        return np.empty((0, K))
    cells = pd.Series(np.asarray(t.rows, dtype=object).ravel(), dtype=object)
    values, missing = _parse(cells)
    bad = ~missing & ~(np.abs(values) <= float(_BOUND))  # text, inf, or absurd
    if bad.any():
        r, j = divmod(int(np.flatnonzero(bad)[0]), K)
        text = _q(t.rows[r][j])
        if np.isnan(values[r * K + j]):
            msg = f"not a number: {text} (missing is empty, NaN or NA)"
        else:
            msg = f"not a finite coordinate of plausible size (|value| ≤ {_BOUND}): {text}"
        raise TrialError(t.path, t.where(r, j), msg)
    return values.reshape(-1, K)


def _check_whole(t: _Csv | Path, values: np.ndarray, index: np.ndarray, rule: str) -> None:
    """TrialError where a point has some but not all of its coordinates.

    t: the split file, or its path (split here only to word the error); values: (R, K)
    cells; index: (..., n) the columns of one point's n coordinates.
    """
    if not len(values):
        return
    seen = ~np.isnan(values)[:, index]  # (R, ..., n)
    partial = (seen.any(axis=-1) & ~seen.all(axis=-1)).reshape(len(values), -1)
    if not partial.any():
        return
    if isinstance(t, Path):
        t = _read_csv(t)
    r = int(np.flatnonzero(partial.any(axis=1))[0])
    groups = index.reshape(-1, index.shape[-1])[partial[r]]  # the partial points of row r
    j = min(int(c) for c in groups.ravel() if np.isnan(values[r, c]))
    group = next(g for g in groups if j in g)
    have = ", ".join(f"{_cut(t.cols[c])} = {_cut(t.rows[r][c].strip())}" for c in group if c != j)
    raise TrialError(t.path, t.where(r, j), f"missing, but {have}: {rule}")


def _check_columns(path: Path, cols: list[str], example: str) -> None:
    """TrialError for a header split by another delimiter, a first line of numbers (no
    header), or a column named twice.

    Checked before the names are matched, so the message says what is wrong with the header
    as a whole rather than with the first column it spoils. example : a header cell of the
    file's kind, for the message.
    """
    if len(cols) > MAX_COLUMNS:
        raise TrialError(
            path,
            "header",
            f"more than {MAX_COLUMNS} columns, the most dfpipe reads (e.g. 500 points in 100 "
            "cameras)",
        )
    if len(cols) == 1:
        for delim, name in ((";", "';'"), ("\t", "tab")):
            if delim in cols[0]:
                raise TrialError(
                    path,
                    "header",
                    f"one column {_q(cols[0])}: the file seems to use {name} as delimiter; "
                    "dfpipe reads comma-separated files",
                )
    j = next((j for j, c in enumerate(cols) if _NUMBER.match(c.strip().strip('"'))), None)
    if j is not None:
        raise TrialError(
            path,
            f"column {j + 1} {_q(cols[j])}",
            f"expected a header like {example}: the first line holds numbers (is the header "
            "row missing?)",
        )
    first: dict[str, int] = {}
    for j, col in enumerate(cols):
        if col in first and col:  # empty names (trailing commas): the name check says so
            raise TrialError(
                path,
                "header",
                f"column {_q(col)} appears twice (columns {first[col] + 1} and {j + 1})",
            )
        first[col] = j


def _same_coordinate(path: Path, cols: list[str], i: int, j: int) -> TrialError:
    """Columns i and j (from 0) spell the same coordinate differently (X and U, x and X)."""
    return TrialError(
        path,
        "header",
        f"columns {i + 1} {_q(cols[i])} and {j + 1} {_q(cols[j])} name the same coordinate",
    )


def _fill_index(
    path: Path, cols: list[str], shape: tuple[int, ...], entries: list[tuple[int, ...]]
) -> np.ndarray:
    """Index array of ``shape`` → column, -1 where no column; entries: (*slot, column).
    Vectorised (a header of 60,000 columns in milliseconds); a slot named by two columns is
    an error naming the first such pair in column order."""
    index = np.full(shape, -1)
    if not entries:
        return index
    e = np.asarray(entries)
    flat = np.ravel_multi_index(tuple(e[:, :-1].T), shape)
    if len(np.unique(flat)) < len(flat):  # the error path: find the pair as written
        first: dict[int, int] = {}
        for f, j in zip(flat.tolist(), e[:, -1].tolist(), strict=True):
            if f in first:
                raise _same_coordinate(path, cols, first[f], j)
            first[f] = j
    index.reshape(-1)[flat] = e[:, -1]
    return index


def _layout_2d(path: Path, cols: list[str], n_cameras: int) -> tuple[list[str], np.ndarray]:
    """Map header columns to (point, camera, axis) → column index; names in first-seen order."""
    _check_columns(path, cols, "pt1_cam1_X")
    number: dict[str, int] = {}  # point label → its number (from 0): first-seen order
    entries = []
    for j, col in enumerate(cols):
        m = _XY_RE.match(col)
        if not m:
            raise TrialError(
                path,
                f"column {j + 1} {_q(col)}",
                "expected a header like pt1_cam1_X (or NAME_cam1_U)",
            )
        pt, cam, ax = m["pt"], int(m["cam"]), m["ax"].upper()
        number.setdefault(pt, len(number))
        if not 1 <= cam <= n_cameras:
            raise TrialError(
                path,
                f"column {_q(col)}",
                f"names camera {cam}, but the trial has {n_cameras} cameras",
            )
        entries.append((number[pt], cam - 1, 0 if ax in "XU" else 1, j))
    names = list(number)
    n_pts = len(names)
    index = _fill_index(path, cols, (n_pts, n_cameras, 2), entries)
    if len(cols) != n_pts * n_cameras * 2:
        raise TrialError(
            path,
            "header",
            f"{len(cols)} columns for {n_pts} points and {n_cameras} cameras; "
            f"expected {n_pts * n_cameras * 2} (2 per point and camera)",
        )
    missing = np.argwhere(index < 0)
    if missing.size:
        p, c, a = missing[0]
        raise TrialError(path, "header", f"no column for {names[p]}_cam{c + 1}_{'XY'[a]}")
    return names, index


def _layout_3d(path: Path, cols: list[str]) -> tuple[list[str], np.ndarray]:
    """Map header columns to (point, axis) → column index; names in first-seen order."""
    _check_columns(path, cols, "pt1_X")
    number: dict[str, int] = {}  # point label → its number (from 0): first-seen order
    entries = []
    for j, col in enumerate(cols):
        m = _XYZ_RE.match(col)
        if not m:
            raise TrialError(path, f"column {j + 1} {_q(col)}", "expected a header like pt1_X")
        entries.append((number.setdefault(m["pt"], len(number)), "XYZ".index(m["ax"].upper()), j))
    names = list(number)
    index = _fill_index(path, cols, (len(names), 3), entries)
    if len(cols) != 3 * len(names):
        raise TrialError(
            path,
            "header",
            f"{len(cols)} columns for {len(names)} points; expected {3 * len(names)}",
        )
    if (index < 0).any():
        p, a = np.argwhere(index < 0)[0]
        raise TrialError(path, "header", f"no column for {names[p]}_{'XYZ'[a]}")
    return names, index


def _arrange(values: np.ndarray, index: np.ndarray) -> np.ndarray:
    """(R, K) file columns → (R, *index.shape) by the column index: a view when the file's
    columns are already in that order (DLTdv writes them so), else a copy."""
    if np.array_equal(index.ravel(), np.arange(values.shape[1])) and values.flags.c_contiguous:
        return values.reshape(len(values), *index.shape)
    return values[:, index]


def read_xypts_header(path: str | Path, n_cameras: int) -> tuple[str, ...]:
    """Point names of an xypts file, checking its header against the camera count."""
    path = Path(path)
    names, _ = _layout_2d(path, _read_csv(path, header_only=True).cols, n_cameras)
    return tuple(names)


def read_xypts(path: str | Path, n_cameras: int) -> PointTable:
    """Read a DLTdv xypts file → PointTable with data (F, P, C, 2), NaN where missing."""
    path = Path(path)
    t, names, index, values = _load(path, lambda cols: _layout_2d(path, cols, n_cameras))
    _check_whole(t, values, index, _PIXEL_PAIR)
    return PointTable(path, _arrange(values, index), tuple(names))


def read_xyz(path: str | Path) -> PointTable:
    """Read a 3D track file (``pt1_X,pt1_Y,pt1_Z,…``) → PointTable with data (F, P, 3)."""
    path = Path(path)
    t, names, index, values = _load(path, lambda cols: _layout_3d(path, cols))
    _check_whole(t, values, index, "a 3D point has all of X, Y and Z or none")
    return PointTable(path, _arrange(values, index), tuple(names))


def read_dlt(path: str | Path, n_cameras: int | None = None) -> np.ndarray:
    """Read DLT coefficients (11 rows × C columns, no header) → array (C, 11)."""
    path = Path(path)
    rows: list[np.ndarray] = []
    first = 0  # the line of the first row
    for n, line in enumerate(io.StringIO(_read_text(path), newline=None), start=1):
        if not line.strip():
            continue
        cells = [c.strip() for c in line.split(",")] if "," in line else line.split()
        values, missing = _parse(pd.Series(cells, dtype=object))
        for j, cell in enumerate(cells):
            where = f"line {n}, column {j + 1}"
            if not cell:
                raise TrialError(path, where, "empty cell: expected a DLT coefficient")
            if np.isnan(values[j]) and not missing[j]:
                if ";" in cell:
                    hint = (
                        " (the file seems to use ';' as delimiter; dfpipe reads commas or "
                        "white space)"
                    )
                else:
                    hint = " (a DLT file has no header row)" if not rows else ""
                raise TrialError(path, where, f"not a number: {_q(cell)}{hint}")
            if not np.isfinite(values[j]):
                raise TrialError(path, where, f"DLT coefficients must be finite, got {_q(cell)}")
        if rows and len(cells) != len(rows[0]):
            raise TrialError(
                path,
                f"line {n}",
                f"{len(cells)} values, expected {len(rows[0])} (one per camera, as on "
                f"line {first})",
            )
        rows.append(values)
        first = first or n
    if len(rows) != 11:
        raise TrialError(
            path, None, f"expected 11 rows (L1…L11) × one column per camera, got {len(rows)} rows"
        )
    arr = np.array(rows)
    if n_cameras is not None and arr.shape[1] != n_cameras:
        raise TrialError(
            path, None, f"{arr.shape[1]} columns of coefficients for {n_cameras} cameras"
        )
    return arr.T.copy()


def _atomic_write_text(path: Path, text: str) -> None:
    with atomic_write(path) as tmp:
        tmp.write_text(text, newline="")


def _csv_text(header: list[str], values: np.ndarray, decimals: int | None) -> str:
    fmt = "{!r}" if decimals is None else f"{{:.{decimals}f}}"
    lines = [",".join(header)]
    for row in values.tolist():
        lines.append(",".join("NaN" if x != x else fmt.format(x) for x in row))
    return "\n".join(lines) + "\n"


def write_xypts(
    path: str | Path, data: np.ndarray, names: list[str] | None = None, decimals: int | None = None
) -> None:
    """Write (F, P, C, 2) pixels as a DLTdv xypts file (NaN for missing).

    names: point labels for the header (default pt1…); decimals: None = full precision.
    """
    data = np.asarray(data, dtype=float)
    F, P, C, _ = data.shape
    names = names or [f"pt{p + 1}" for p in range(P)]
    header = [f"{names[p]}_cam{c + 1}_{ax}" for p in range(P) for c in range(C) for ax in "XY"]
    _atomic_write_text(Path(path), _csv_text(header, data.reshape(F, len(header)), decimals))


def write_xyz(
    path: str | Path, data: np.ndarray, names: list[str] | None = None, decimals: int | None = None
) -> None:
    """Write (F, P, 3) lab points as a 3D track file."""
    data = np.asarray(data, dtype=float)
    F, P, _ = data.shape
    names = names or [f"pt{p + 1}" for p in range(P)]
    header = [f"{names[p]}_{ax}" for p in range(P) for ax in "XYZ"]
    _atomic_write_text(Path(path), _csv_text(header, data.reshape(F, len(header)), decimals))


def dlt_text(L: np.ndarray) -> str:
    """DLT coefficients (C, 11) as the text of a DLT file, at full (round-trip) precision."""
    L = np.atleast_2d(np.asarray(L, dtype=float))
    return "\n".join(",".join(repr(x) for x in row) for row in L.T.tolist()) + "\n"


def write_dlt(path: str | Path, L: np.ndarray) -> None:
    """Write DLT coefficients (C, 11) as 11 rows × C columns at full (round-trip) precision."""
    _atomic_write_text(Path(path), dlt_text(L))


def read_control(path: str | Path, n_cameras: int) -> tuple[np.ndarray, np.ndarray]:
    """Read a control-point file (header ``X,Y,Z,cam1_X,cam1_Y,…``).

    Returns X (N, 3) in the trial unit and uv (N, C, 2) in px, NaN where a camera misses
    a point. Every row needs all of X, Y, Z.
    """
    path = Path(path)
    text = _read_text(path)
    cols = _read_csv(path, header_only=True, text=text).cols
    _check_columns(path, cols, "X,Y,Z,cam1_X,…")
    want = ["X", "Y", "Z"] + [f"cam{c + 1}_{ax}" for c in range(n_cameras) for ax in "XY"]
    if [c.upper() for c in cols] != [w.upper() for w in want]:
        got = ",".join(cols[:6]) + (",…" if len(cols) > 6 else "")
        raise TrialError(
            path,
            "header",
            f"expected {len(want)} columns {','.join(want[:5])},… for {n_cameras} cameras, "
            f"got {len(cols)}: {_cut(got)}",
        )
    t = _read_csv(path, text=text)
    values = _numbers(t)
    no_lab = np.isnan(values[:, :3])
    if no_lab.any():
        r, j = np.argwhere(no_lab)[0]
        raise TrialError(
            path,
            t.where(int(r), int(j)),
            "missing: a control point needs its lab X, Y and Z (drop the row if unknown)",
        )
    _check_whole(t, values, 3 + np.arange(2 * n_cameras).reshape(n_cameras, 2), _PIXEL_PAIR)
    return values[:, :3], values[:, 3:].reshape(len(values), n_cameras, 2)
