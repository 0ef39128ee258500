"""io.write_table: written by row groups with the runner's constant columns, it is the same
file, to its schema and values, as one Arrow table of the whole frame (what it replaced)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from dfpipe.pipeline import io


def _frame(n: int) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    x = rng.normal(size=n)
    x[::7] = np.nan
    note = np.full(n, None, dtype=object)
    note[n - 3] = "late"  # first non-null value far down: its type must still be string
    return pd.DataFrame(
        {
            "frame": np.arange(n, dtype="int64"),
            "x": x,
            "name": io.string_column(["a", "b"], np.arange(n) % 2),
            "dropped": io.string_column(
                ["c1"], np.where(np.arange(n) % 5 == 0, 0, -1), nullable=True
            ),
            "note": note,
            "empty": np.full(n, None, dtype=object),
        }
    )


def test_row_groups_and_constants_match_one_table(tmp_path, monkeypatch):
    df = _frame(2500)
    units = {"x": "mm", "frame": "frame"}
    whole = df.assign(trial="T1")[["trial", *df.columns]]
    table = pa.Table.from_pandas(whole, preserve_index=False)
    monkeypatch.setattr(io, "ROW_GROUP_ROWS", 1000)
    digest = io.write_table(
        tmp_path / "t.parquet", df, units=units, stage="s", params={"k": 1},
        constants={"trial": "T1"},
    )  # fmt: skip
    got = pq.read_table(tmp_path / "t.parquet")
    meta = pq.ParquetFile(tmp_path / "t.parquet").metadata
    assert meta.num_row_groups == 3
    assert got.schema.names == table.schema.names
    assert [f.type for f in got.schema] == [f.type for f in table.schema]
    assert got.schema.field("x").metadata == {b"unit": b"mm"}
    dfpipe_meta = json.loads(got.schema.metadata[b"dfpipe"])
    assert dfpipe_meta["units"] == units and dfpipe_meta["params"] == {"k": 1}
    pd_meta = json.loads(got.schema.metadata[b"pandas"])
    assert pd_meta == json.loads(table.schema.metadata[b"pandas"])
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "t.parquet"), whole)
    assert digest == io.file_sha256(tmp_path / "t.parquet")


def test_empty_frame_writes_an_empty_table(tmp_path):
    df = _frame(10).iloc[:0]
    io.write_table(tmp_path / "e.parquet", df, units={}, stage="s", constants={"trial": "T"})
    back = pd.read_parquet(tmp_path / "e.parquet")
    assert list(back.columns) == ["trial", *df.columns] and len(back) == 0
