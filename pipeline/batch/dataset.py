"""Many trials as one hive-partitioned Parquet dataset (spec "Many trials: one dataset").

    DATASET/trials.parquet                       one row per trial of the last batch
    DATASET/<table>/trial=<name>/part-0.parquet  each trial's table, as its stage wrote it
    DATASET/_batch.json                          what each partition was copied from (reuse)

A partition is the trial's own table with its ``trial`` column dropped (the partition key
holds it; a column of the same name would clash with the key in readers) and its schema
metadata (units, parameters) kept. Names are URI-encoded in the folder name, as pyarrow's
hive partitioning expects. Every partition file is written atomically.
"""

from __future__ import annotations

import json
import shutil
import urllib.parse
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import TrialError
from ..io import atomic_write, file_sha256, write_json

if TYPE_CHECKING:  # imported by load(): the batch parent only writes Arrow tables
    import pandas as pd

__all__ = ["STATE", "TABLES", "TRIALS", "load", "partition_path", "write_partitions"]

TABLES = ("calibration", "points3d", "body", "hinges", "stroke_planes", "wings", "wingbeats")
TRIALS = "trials.parquet"
STATE = "_batch.json"
PART = "part-0.parquet"


def partition_dir(dataset: Path, table: str, trial: str) -> Path:
    """DATASET/<table>/trial=<name> (the name URI-encoded, as pyarrow decodes it)."""
    return Path(dataset) / table / f"trial={urllib.parse.quote(trial, safe='')}"


def partition_path(dataset: Path, table: str, trial: str) -> Path:
    return partition_dir(dataset, table, trial) / PART


def read_state(dataset: Path) -> dict[str, Any]:
    """The last batch's record of each trial's partitions ({} when absent or unreadable)."""
    try:
        state = json.loads((Path(dataset) / STATE).read_text())
    except (OSError, ValueError):
        return {}
    return state if isinstance(state, dict) else {}


def write_partitions(
    dataset: Path, trial: str, out_dir: Path, previous: dict[str, str] | None = None
) -> tuple[dict[str, str], bool]:
    """Copy a trial's tables from its output folder into the dataset.

    previous : table → sha256 of the source each partition was copied from last time; a
    partition whose source is unchanged and which still exists is not rewritten. Tables the
    trial no longer has lose their partition. Returns (table → source sha256, whether any
    partition was written or removed).
    """
    previous = previous or {}
    done: dict[str, str] = {}
    changed = False
    for table in TABLES:
        src = Path(out_dir) / f"{table}.parquet"
        dst = partition_path(dataset, table, trial)
        if not src.is_file():
            if dst.parent.exists():
                shutil.rmtree(dst.parent)
                changed = True
            continue
        sha = file_sha256(src)
        done[table] = sha
        if previous.get(table) == sha and dst.is_file():
            continue
        t = pq.read_table(src)
        if "trial" in t.column_names:
            t = t.drop_columns(["trial"])
        dst.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(dst) as tmp:
            pq.write_table(t, tmp)
        changed = True
    return done, changed


def remove_partitions(dataset: Path, trial: str) -> bool:
    """Remove every partition of a trial; True when there was one."""
    removed = False
    for table in TABLES:
        d = partition_dir(dataset, table, trial)
        if d.is_dir():
            shutil.rmtree(d)
            removed = True
    return removed


def partition_trials(dataset: Path) -> set[str]:
    """The trial names that have a partition in any table of the dataset."""
    names = set()
    for table in TABLES:
        root = Path(dataset) / table
        if root.is_dir():
            names |= {
                urllib.parse.unquote(p.name[len("trial=") :])
                for p in root.iterdir()
                if p.is_dir() and p.name.startswith("trial=")
            }
    return names


TRIAL_COLUMNS = {
    "trial": pa.string(),
    "path": pa.string(),
    "status": pa.string(),
    "error": pa.string(),
    "dfpipe_version": pa.string(),
    "fps": pa.float64(),
    "n_frames": pa.int64(),
    "wingbeat_hz": pa.float64(),
    "seconds": pa.float64(),
}
TRIAL_UNITS = {"fps": "1/s", "n_frames": "count", "wingbeat_hz": "Hz", "seconds": "s"}


def write_trials(dataset: Path, rows: Sequence[dict[str, Any]], state: dict[str, Any]) -> None:
    """DATASET/trials.parquet (one row per trial, the spec's columns) and the reuse state."""
    schema = pa.schema(
        [
            pa.field(k, t, metadata={"unit": TRIAL_UNITS[k]} if k in TRIAL_UNITS else None)
            for k, t in TRIAL_COLUMNS.items()
        ],
        metadata={b"dfpipe": json.dumps({"table": "trials", "units": TRIAL_UNITS}).encode()},
    )
    cols = {k: [r.get(k) for r in rows] for k in TRIAL_COLUMNS}
    table = pa.Table.from_pydict(cols, schema=schema)
    Path(dataset).mkdir(parents=True, exist_ok=True)
    with atomic_write(Path(dataset) / TRIALS) as tmp:
        pq.write_table(table, tmp)
    write_json(Path(dataset) / STATE, state)


def _units(files: Iterable[str]) -> dict[str, str]:
    for f in files:
        meta = pq.read_schema(f).metadata or {}
        if b"dfpipe" in meta:
            return dict(json.loads(meta[b"dfpipe"]).get("units", {}))
    return {}


def load(
    dataset: str | Path,
    table: str,
    trials: Sequence[str] | str | None = None,
    columns: Sequence[str] | None = None,
) -> pd.DataFrame:
    """One table of a dataset as a pandas DataFrame, every trial (or ``trials``) at once.

    dataset : the folder ``dfpipe batch --out`` wrote; table : e.g. "body", "wingbeats";
    trials : names to read (the filter on the partition key, so only their files are
    opened); columns : columns to read (``trial`` is always included). The trial column is
    a plain string; ``df.attrs["units"]`` holds the column units of the table's schema
    metadata. A table or trial that is not in the dataset raises TrialError.
    """
    import pyarrow.dataset as ds

    root = Path(dataset) / table
    if not root.is_dir():
        have = (
            sorted(p.name for p in Path(dataset).iterdir() if p.is_dir())
            if Path(dataset).is_dir()
            else []
        )
        raise TrialError(root, None, f"no table {table!r} in the dataset (tables: {have})")
    part = ds.partitioning(pa.schema([("trial", pa.string())]), flavor="hive")
    d = ds.dataset(root, format="parquet", partitioning=part, exclude_invalid_files=False)
    filt = None
    if trials is not None:
        names = [trials] if isinstance(trials, str) else list(trials)
        missing = sorted(set(names) - partition_trials_of(root))
        if missing:
            raise TrialError(root, "trials", f"not in the dataset: {', '.join(missing)}")
        filt = ds.field("trial").isin(names)
    cols = None if columns is None else ["trial", *[c for c in columns if c != "trial"]]
    files = [f.path for f in d.get_fragments(filter=filt)]
    out = d.to_table(columns=cols, filter=filt).to_pandas()
    if "trial" in out.columns:
        out["trial"] = out["trial"].astype(str)
    units = _units(files)
    out.attrs["units"] = {k: v for k, v in units.items() if k in out.columns}
    out.attrs["table"] = table
    return out


def partition_trials_of(root: Path) -> set[str]:
    return {
        urllib.parse.unquote(p.name[len("trial=") :])
        for p in Path(root).iterdir()
        if p.is_dir() and p.name.startswith("trial=")
    }
