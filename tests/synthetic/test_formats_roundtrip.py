"""Files of other tools, written from their documented layouts, give the same 3D points.

The writers (``formats_writers.py``, test-side) follow trial-format.md ("Files of other
tools") and the tools' own layouts (DLTdv 8's sparseSave, Argus Clicker, DeepLabCut), not
dfpipe's readers. One synthetic flight,
seen through its true cameras given as a DLT, is written in each layout; every layout must
give the 3D points of the plain DLTdv CSV.

Tolerances: the pixels are noise-free projections, so the CSV trials agree with the truth
to rounding (1e-9 mm at 17 significant digits); DLTdv's sparse format keeps 6 decimals
(≤ 5e-7 px), which moves a point by ≤ ~1e-4 mm at this arena's ~0.05 mm/px scale.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tests.synthetic.formats_writers import (
    dlc_frame,
    flip_dlt,
    make_flight,
    run,
    to_top,
    trial,
    write_argus,
    write_dlc,
    write_dltdv_csv,
    write_dltdv_tsv,
)


@pytest.fixture(scope="module")
def flight():
    return make_flight()


@pytest.fixture(scope="module")
def reference(flight, tmp_path_factory):
    names, L, uv, xyz = flight
    folder = tmp_path_factory.mktemp("dltdv")
    write_dltdv_csv(folder / "tracks_xypts.csv", uv, names)
    trial(folder, 'file = "tracks_xypts.csv"', L=L)
    got = run(folder)
    ok = np.isfinite(got).all(axis=-1)
    assert ok.mean() > 0.9  # NaN only where fewer than two cameras see a point
    np.testing.assert_allclose(got[ok], xyz[ok], atol=1e-8)  # true cameras, noise-free
    return got


def _same(got, ref, atol):
    assert got.shape == ref.shape
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    np.testing.assert_allclose(got, ref, atol=atol, equal_nan=True)


# ---- formats -----------------------------------------------------------------------------


def test_dltdv_tsv(flight, reference, tmp_path):
    names, L, uv, _ = flight
    # DLTdv 8 digitises top-left: a top-left trial, with the DLT in that origin
    write_dltdv_tsv(tmp_path / "flightxypts.tsv", to_top(uv), names)
    trial(tmp_path, 'format = "dltdv-tsv"\nfile = "flightxypts.tsv"', origin="top-left",
          L=flip_dlt(L))  # fmt: skip
    _same(run(tmp_path), reference, atol=1e-4)
    pts = pd.read_parquet(tmp_path / "dfpipe" / "points3d.parquet")
    assert list(pts["name"].iloc[: len(names)]) == names  # from pointNames.tsv


def test_argus(flight, reference, tmp_path):
    names, L, uv, _ = flight
    tracks = [f"track{p + 1:02d}" for p in range(len(names))]  # sorted = point order
    write_argus(tmp_path / "flight-xypts.csv", uv, tracks)
    trial(tmp_path, 'format = "argus"\nfile = "flight-xypts.csv"', L=L)
    _same(run(tmp_path), reference, atol=1e-8)
    pts = pd.read_parquet(tmp_path / "dfpipe" / "points3d.parquet")
    assert list(pts["name"].iloc[:3]) == tracks[:3]


@pytest.mark.parametrize("origin", ["bottom-left", "top-left"])
def test_dlc_csv(flight, reference, tmp_path, origin):
    names, L, uv, _ = flight
    files = write_dlc(tmp_path, to_top(uv), names, np.random.default_rng(0))
    toml = f'format = "dlc"\nfiles = {files!r}'.replace("'", '"')
    trial(tmp_path, toml, origin=origin, L=L if origin == "bottom-left" else flip_dlt(L))
    _same(run(tmp_path), reference, atol=1e-8)  # the far-away, unsure predictions ignored


def test_dlc_likelihood_min_zero_uses_unsure_predictions(flight, reference, tmp_path):
    """The same files with likelihood_min = 0: the far-away predictions now spoil points."""
    names, L, uv, _ = flight
    files = write_dlc(tmp_path, to_top(uv), names, np.random.default_rng(0))
    toml = f'format = "dlc"\nlikelihood_min = 0.0\nfiles = {files!r}'.replace("'", '"')
    # every camera used (with 3 cameras the outlier rule would drop one far view)
    trial(tmp_path, toml + "\n[triangulation]\noutlier_px = false", L=L)
    got = run(tmp_path)
    ok = np.isfinite(reference).all(axis=-1)
    assert np.isfinite(got[~ok]).any()  # points seen by < 2 cameras got "positions"
    assert np.nanmax(np.abs(got - reference)) > 1.0


def test_dlc_bodyparts_select_and_order(flight, reference, tmp_path):
    names, L, uv, _ = flight
    files = write_dlc(tmp_path, to_top(uv), names, np.random.default_rng(1))
    pick = [names[5], names[0], names[2]]
    toml = f'format = "dlc"\nbodyparts = {pick!r}\nfiles = {files!r}'.replace("'", '"')
    trial(tmp_path, toml, L=L)
    _same(run(tmp_path), reference[:, [5, 0, 2]], atol=1e-8)
    pts = pd.read_parquet(tmp_path / "dfpipe" / "points3d.parquet")
    assert list(pts["name"].iloc[:3]) == pick


def test_dlc_h5_equals_csv(flight, tmp_path):
    pytest.importorskip("tables")
    names, L, uv, _ = flight
    out = {}
    for ext in ("csv", "h5"):
        folder = tmp_path / ext
        folder.mkdir()
        files = write_dlc(folder, to_top(uv), names, np.random.default_rng(2), ext=ext)
        toml = f'format = "dlc"\nfiles = {files!r}'.replace("'", '"')
        trial(folder, toml, L=L)
        out[ext] = run(folder)
    # pandas writes the CSV at full precision: the same numbers
    np.testing.assert_allclose(out["h5"], out["csv"], atol=1e-9)
    assert np.isfinite(out["h5"]).sum() == np.isfinite(out["csv"]).sum() > 0


# ---- offsets -----------------------------------------------------------------------------


def _shifted(uv_c: np.ndarray, o: int, rng) -> np.ndarray:
    """Camera c's file rows for frame offset o: row k holds trial row k − o (o > 0: the
    camera started o frames early; those rows are junk frames before first_frame)."""
    if o >= 0:
        early = rng.uniform(100, 900, (o, *uv_c.shape[1:]))
        return np.concatenate([early, uv_c])
    return uv_c[-o:]


def test_dlc_crop_and_frame_offsets(flight, reference, tmp_path):
    """Cropped videos (a crop corner per row) and cameras started at different times give
    the 3D points of the uncropped, synchronised trial, where every camera has the frame."""
    names, L, uv, _ = flight
    rng = np.random.default_rng(4)
    top = to_top(uv)  # (F, P, C, 2) full-frame, top-left
    F, _P, C, _ = top.shape
    offs = [0, 3, -2]
    files, crops = [], []
    for c in range(C):
        rows = _shifted(top[:, :, c], offs[c], rng)  # (F_c, P, 2)
        corner = np.column_stack(
            [rng.integers(0, 200, len(rows)), rng.integers(0, 200, len(rows))]
        ).astype(float)  # the tracking crop's top-left, per row of this camera's file
        crops.append(corner)
        df = dlc_frame(rows - corner[:, None, :], names, rng)
        name = f"cam{c + 1}DLC.csv"
        df.to_csv(tmp_path / name)
        files.append(name)
    n = max(len(cr) for cr in crops)
    table = np.full((n, 2 * C), np.nan)
    for c, cr in enumerate(crops):
        table[: len(cr), 2 * c : 2 * c + 2] = cr
    pd.DataFrame(table, columns=[f"cam{c + 1}_{a}" for c in range(C) for a in "xy"]).to_csv(
        tmp_path / "crop_offsets.csv", index=False, na_rep="NaN"
    )
    toml = (
        f'format = "dlc"\nfiles = {files!r}\nframe_offsets = {offs}\n'
        'pixel_offsets = "crop_offsets.csv"'
    ).replace("'", '"')
    trial(tmp_path, toml, L=L)
    got = run(tmp_path)
    assert got.shape == reference.shape  # frames first_frame … the union's end = F
    # camera 3 (offset −2) has no rows for the first two frames: two cameras left there
    full = np.ones(F, bool)
    full[:2] = False
    _same(got[full], reference[full], atol=1e-8)
    seen2 = np.isfinite(uv[:2, :, :2]).all(axis=-1).sum(axis=-1) >= 2
    np.testing.assert_array_equal(np.isfinite(got[:2]).all(axis=-1), seen2)
    np.testing.assert_allclose(got[:2][seen2], reference[:2][seen2], atol=1e-6)


def test_dltdv_constant_pixel_offsets_and_frame_offsets(flight, reference, tmp_path):
    """One DLTdv file digitised on cropped videos (constant corners, bottom-left) whose
    cameras started at different times: camera c's column holds frame k − offs[c] in row k,
    so its first offs[c] rows are frames before first_frame (junk here, to be left out)
    and its last offs[c] frames are not in the file (fewer cameras there)."""
    _names, L, uv, _ = flight
    F, P, C, _ = uv.shape
    offs = [0, 1, 2]
    corner = np.array([[10.0, 20.0], [0.0, 35.5], [128.0, 0.0]])
    data = np.random.default_rng(5).uniform(100, 900, (F, P, C, 2))
    for c in range(C):
        data[offs[c] :, :, c] = uv[: F - offs[c], :, c] - corner[c]
    write_dltdv_csv(tmp_path / "tracks_xypts.csv", data)
    trial(
        tmp_path,
        f'file = "tracks_xypts.csv"\nframe_offsets = {offs}\npixel_offsets = {corner.tolist()}',
        L=L,
    )
    got = run(tmp_path)
    _same(got[: F - 2], reference[: F - 2], atol=1e-8)
    # the last two frames: camera 3 is absent, the last one camera 2 as well (one camera)
    assert np.isnan(got[F - 1]).all()
    seen2 = np.isfinite(uv[F - 2, :, :2]).all(axis=-1).all(axis=-1)
    np.testing.assert_allclose(got[F - 2][seen2], reference[F - 2][seen2], atol=1e-6)
    assert np.isnan(got[F - 2][~seen2]).all()
