"""The Parquet and manifest boundary: atomic writes, schema metadata, file hashes.

Every table dfpipe writes goes through ``write_table``: the pandas frame becomes an Arrow
table whose schema metadata carries, under the key ``dfpipe``, a JSON object with the
stage, its parameters, the column units and the package version; each column's field
metadata also carries its ``unit``. Files are written beside the target under a temporary
name and renamed, so an interrupted run never leaves a half-written file.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import signal
import stat
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import __version__
from .errors import TrialError
from .fsguard import regular_size

if TYPE_CHECKING:  # pandas is imported where a function needs it (the batch parent does not)
    import pandas as pd

__all__ = [
    "MAX_TABLE_BYTES",
    "atomic_write",
    "fault_point",
    "file_sha256",
    "read_metadata",
    "read_table",
    "read_verified",
    "string_column",
    "write_json",
    "write_parts",
    "write_table",
]


def _file_mode() -> int:
    """rw for everyone the umask allows, as open() would create the file."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


FILE_MODE = _file_mode()

MAX_TABLE_BYTES = 16 << 30
"""Largest output table dfpipe reads back (16 GiB, far beyond any trial): a reused output
that is larger, or not a regular file (a symlink to /dev/zero, a FIFO), is not trusted."""

_FAULT_COUNT = 0


def fault_point(what: str) -> None:
    """A numbered moment of a run at which the fault-injection tests strike.

    Every file write, rename and removal of the output folder passes here. With the
    environment variable ``DFPIPE_FAULT_AT=n``, the n-th call (from 1, per process) kills
    the process with SIGKILL (``DFPIPE_FAULT=kill``, the default) or raises
    ``OSError(ENOSPC)`` (``DFPIPE_FAULT=enospc``): a kill -9 or a full disk at exactly that
    moment. Unset (normal use) it only counts.
    """
    global _FAULT_COUNT
    _FAULT_COUNT += 1
    at = os.environ.get("DFPIPE_FAULT_AT")
    if not at or int(at) != _FAULT_COUNT:
        return
    if os.environ.get("DFPIPE_FAULT", "kill") == "enospc":
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), what)
    os.kill(os.getpid(), signal.SIGKILL)


class atomic_write:
    """Context manager yielding a temporary path beside ``path``; renamed on success."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def __enter__(self) -> Path:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent
        )
        os.close(fd)
        self.tmp = Path(tmp)
        fault_point(f"write {self.path}")
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                os.chmod(self.tmp, FILE_MODE)  # mkstemp makes 0600; outputs are for sharing
                fault_point(f"rename {self.path}")
                os.replace(self.tmp, self.path)
            except BaseException:
                self.tmp.unlink(missing_ok=True)
                raise
        else:
            self.tmp.unlink(missing_ok=True)


def _jsonable(obj: Any) -> Any:
    """Plain JSON values; NaN and ±inf become null (bare NaN is not JSON: jq and JavaScript
    reject it)."""
    if isinstance(obj, Path):
        return obj.as_posix()
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "item"):  # numpy scalar
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def string_column(labels: list[str | None], codes: np.ndarray, *, nullable: bool = False):
    """``labels[codes]`` as a pandas string column, built in Arrow (no Python string per row).

    codes : integer array; −1 (or a None label) is missing. The dtype is the one pandas
    gives Python strings (``str`` on pandas 3), or with ``nullable`` the ``string`` dtype
    (pd.NA for missing): the Parquet schema and pandas metadata are those of building the
    column from Python strings, at a few ns per row instead of ~100.
    """
    import pandas as pd
    import pyarrow.compute as pc

    codes = np.asarray(codes)
    idx = pa.array(codes.astype(np.int32, copy=False), mask=codes < 0)
    values = pc.take(pa.array(labels, pa.large_string()), idx)
    dtype = pd.StringDtype("pyarrow") if nullable else pd.Series(["s"]).dtype
    if not isinstance(dtype, pd.StringDtype):  # pandas 2: Python strings after all
        return values.to_numpy(zero_copy_only=False)
    return pd.array(values, dtype=dtype)


def write_table(
    path: str | Path,
    df: pd.DataFrame,
    *,
    units: Mapping[str, str],
    stage: str,
    params: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
    constants: Mapping[str, str] | None = None,
) -> str:
    """Write ``df`` as Parquet with units and parameters in the schema metadata → the
    sha256 of the bytes written (hashed as they are written, not re-read from disk, where
    another process could have replaced the file in between).

    constants : string columns of one value each, put first (the runner's ``trial``),
        made for each row group rather than stored in ``df``.
    The table is converted and written by row groups of ``ROW_GROUP_ROWS`` rows, so that
    neither a copy of ``df`` nor an Arrow table of all of it is ever held (points3d at
    100,000 frames is 3.9 million rows, 300 MB in pandas).
    """
    consts = dict(constants or {})
    # The schema from a few rows: the first, and the first non-null of each object column
    # (whose Arrow type is only known from a value; numeric columns have it from their dtype).
    head = df
    if len(df):
        objects = [c for c in df.columns if df[c].dtype == object]
        rows = {0} | {int(df[c].notna().to_numpy().argmax()) for c in objects}
        head = df.iloc[sorted(rows)]
    if consts:
        head = head.assign(**consts)[[*consts, *df.columns]]
    schema = pa.Schema.from_pandas(head, preserve_index=False)
    fields = [f.with_metadata({"unit": units[f.name]}) if f.name in units else f for f in schema]
    meta = {
        "stage": stage,
        "dfpipe_version": __version__,
        "units": {k: v for k, v in units.items() if k in head.columns},
        "params": _jsonable(params or {}),
        **_jsonable(extra or {}),
    }
    schema = pa.schema(
        fields, metadata={**(schema.metadata or {}), b"dfpipe": json.dumps(meta).encode()}
    )
    step = ROW_GROUP_ROWS
    const_arrays = {
        k: pa.repeat(pa.scalar(v, pa.string()), min(step, len(df))) for k, v in consts.items()
    }
    digest = hashlib.sha256()
    with atomic_write(path) as tmp, open(tmp, "wb") as fh:
        # Streamed into the file and hashed on the way (never the whole file in memory).
        sink = pa.PythonFile(_Hashed(fh, digest), mode="w")
        # Dictionary-encode names and counts only: floats rarely repeat, and trying a
        # dictionary on them first costs a fifth of the write for nothing.
        dictionary = [f.name for f in schema if not pa.types.is_floating(f.type)]
        with pq.ParquetWriter(sink, schema, use_dictionary=dictionary) as writer:
            for start in range(0, max(len(df), 1), step):
                part = pa.Table.from_pandas(df.iloc[start : start + step], preserve_index=False)
                n = part.num_rows
                for i, (name, arr) in enumerate(const_arrays.items()):
                    part = part.add_column(i, name, arr.slice(0, n))
                writer.write_table(part.cast(schema), row_group_size=step)
        sink.close()
    return digest.hexdigest()


ROW_GROUP_ROWS = 1 << 20
"""Rows per Parquet row group (pyarrow's default), and per conversion of ``write_table``."""


def write_parts(path: str | Path, parts: Iterable[bytes | memoryview]) -> str:
    """Write the parts one after another (an iterator's are produced as they are written)
    → the sha256 of the bytes written, hashed on the way."""
    digest = hashlib.sha256()
    with atomic_write(path) as tmp, open(tmp, "wb") as fh:
        out = _Hashed(fh, digest)
        for part in parts:
            out.write(part)
    return digest.hexdigest()


class _Hashed:
    """A binary file that also feeds what is written to a hash."""

    def __init__(self, fh: Any, digest: Any) -> None:
        self._fh, self._digest, self.closed = fh, digest, False

    def write(self, data: bytes) -> int:
        self._digest.update(data)
        return self._fh.write(data)

    def tell(self) -> int:
        return self._fh.tell()

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        self.closed = True  # the file itself is closed by its owner


def read_verified(path: str | Path, sha256: str, columns: list[str] | None = None) -> pd.DataFrame:
    """A table dfpipe wrote, parsed from the very bytes whose hash is checked against
    ``sha256`` (the manifest's): a file replaced since it was recorded is an error, never
    silently another run's table. Symlinks and special files are refused unopened.
    columns : only these (default: all)."""
    path = Path(path)
    size = regular_size(path)
    if size is None or size > MAX_TABLE_BYTES:
        raise TrialError(path, None, "not a regular file dfpipe wrote: run the stage again")
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    with os.fdopen(fd, "rb") as fh:
        if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
            raise TrialError(path, None, "not a regular file dfpipe wrote: run the stage again")
        data = fh.read()
    if hashlib.sha256(data).hexdigest() != sha256:
        raise TrialError(
            path, None, "changed since the manifest recorded it (another program?): run again"
        )
    try:
        # ParquetFile, not read_table: the same table without importing pyarrow.dataset
        table = pq.ParquetFile(pa.BufferReader(data)).read(columns=columns)
    except (OSError, pa.ArrowException) as exc:
        raise TrialError(path, None, f"not a readable Parquet file: {exc}") from exc
    del data
    # One block per column, handed over by Arrow (not copied into 2-D blocks): a stage that
    # reads points3d at 100k frames holds its columns once, not twice.
    return table.to_pandas(split_blocks=True, self_destruct=True)


def read_table(path: str | Path, columns: list[str] | None = None) -> pd.DataFrame:
    """Read a table dfpipe wrote (only ``columns``, default all); a missing or unreadable
    file names itself."""
    import pandas as pd

    path = Path(path)
    try:
        return pd.read_parquet(path, columns=columns)
    except FileNotFoundError as exc:
        raise TrialError(path, None, "file not found (run the stage that writes it)") from exc
    except (OSError, pa.ArrowException) as exc:
        raise TrialError(path, None, f"not a readable Parquet file: {exc}") from exc


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The ``dfpipe`` schema metadata of a table (stage, units, params, …)."""
    meta = pq.read_schema(path).metadata or {}
    return json.loads(meta.get(b"dfpipe", b"{}"))


def write_json(path: str | Path, obj: Any) -> None:
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(_jsonable(obj), indent=2, allow_nan=False) + "\n")


def file_sha256(path: str | Path) -> str:
    """sha256 of a regular file; a FIFO or device is refused unopened (it would block or
    never end)."""
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise TrialError(path, None, "not a regular file (a FIFO, device or folder)")
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
