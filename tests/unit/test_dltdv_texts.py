"""xyzpts.csv / xyzres.csv (DLTdv 8's layout) round-trip the numbers exactly, across the
blocks that are formatted in threads."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline.stages.triangulation import _csv_bytes, dltdv_texts


@pytest.mark.parametrize("frames", [0, 1, 5, 40_000])
def test_dltdv_texts_round_trip(frames):
    rng = np.random.default_rng(frames)
    xyz = rng.normal(0, 100, (frames, 4, 3)) * 10.0 ** rng.integers(-6, 6, (frames, 4, 1))
    xyz[rng.random((frames, 4)) < 0.2] = np.nan
    res = np.where(np.isnan(xyz[..., 0]), np.nan, rng.random((frames, 4)))
    out = {k: b"".join(v) for k, v in dltdv_texts(xyz, res).items()}
    pts = out["xyzpts.csv"].decode()
    assert pts.splitlines()[0] == ",".join(f"pt{p}_{a}" for p in range(1, 5) for a in "XYZ")
    assert (
        out["xyzres.csv"].decode().splitlines()[0] == "pt1_dltres,pt2_dltres,pt3_dltres,pt4_dltres"
    )
    back = pd.read_csv(io.StringIO(pts), dtype=float)
    assert back.shape == (frames, 12)
    np.testing.assert_array_equal(back.to_numpy(), xyz.reshape(frames, 12))  # exact
    if frames:
        assert "NaN" in pts and "nan" not in pts
    res_back = pd.read_csv(io.BytesIO(out["xyzres.csv"]), dtype=float).to_numpy()
    np.testing.assert_array_equal(res_back, res)


def test_blocks_join_to_one_file():
    v = np.arange(30.0).reshape(10, 3)
    whole = b"".join(_csv_bytes(v, ["a", "b", "c"], block=100))
    assert b"".join(_csv_bytes(v, ["a", "b", "c"], block=3)) == whole
    assert whole.count(b"a,b,c") == 1 and whole.count(b"\n") == 11
