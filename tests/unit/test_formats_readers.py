"""Each reader of other tools' files: what it reads, and its errors (file, line, column)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.errors import TrialError
from dfpipe.pipeline.formats import argus, dlc, dltdv_tsv, parse_once, read_tracks
from dfpipe.pipeline.formats.cache import memo

# ---- DLTdv 8 sparse tsv -------------------------------------------------------------------

TSV_HEAD = "Sparse format camera coordinates file\n"


def _tsv(tmp_path, text, name="xypts.tsv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_tsv_reads_sparse_cells(tmp_path):
    # 3 frames, 1 point, 2 cameras: cam1 in frames 1 and 3, cam2 in frame 2
    p = _tsv(tmp_path, TSV_HEAD + "3\t4\t6\n1\t1\t10.5\n3\t1\t11\n1\t2\t20\n3\t2\t21\n"
             "2\t3\t30\n2\t4\t40.25\n")  # fmt: skip
    tab = dltdv_tsv.read(p, 2)
    assert tab.names == ("pt1",)
    want = np.full((3, 1, 2, 2), np.nan)
    want[0, 0, 0] = [10.5, 20]
    want[2, 0, 0] = [11, 21]
    want[1, 0, 1] = [30, 40.25]
    np.testing.assert_array_equal(tab.data, want)


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("3,4,1\n1\t1\t1\n", r"line 2: expected 'rows<TAB>columns<TAB>entries'.*flat xypts CSV"),
        ("3\t3\t1\n1\t1\t1\n", r"line 2: 3 columns is not 2 per point and camera for 2 cameras"),
        ("3\t4\t2\n1\t1\t1\n1\t2\tx\n", r"line 4, field 3 \(value\): not a finite number.*'x'"),
        ("3\t4\t2\n1\t1\t1\n4\t2\t1\n", r"line 4, field 1 \(row\): 4 is not a row of the 3 × 4"),
        ("3\t4\t2\n1\t1\t1\n1\t9\t1\n", r"line 4, field 2 \(column\): 9 is not a column"),
        ("3\t4\t3\n1\t1\t1\n1\t2\t1\n1\t1\t2\n", r"line 5: row 1, column 1 is given twice"),
        ("3\t4\t3\n1\t1\t1\n1\t2\t1\n", r"line 2: says 3 entries, the file has 2"),
        ("3\t4\t1\n1\t1\t5\n", r"line 3: row 1, column 1 \(x of point 1, camera 1\) has no y"),
        ("3\t4\t2\n1\t1\t1\t7\n1\t2\t1\n", r"line 3: 4 fields, expected 3"),
    ],
)
def test_tsv_errors(tmp_path, body, match):
    p = _tsv(tmp_path, TSV_HEAD + body)
    with pytest.raises(TrialError, match=r"xypts\.tsv: " + match):
        dltdv_tsv.read(p, 2)


def test_tsv_point_names_file_must_fit(tmp_path):
    p = _tsv(tmp_path, TSV_HEAD + "1\t4\t0\n", name="flightxypts.tsv")
    (tmp_path / "flightpointNames.tsv").write_text("PointNames_header\nhead\ntail\n")
    with pytest.raises(TrialError, match=r"flightpointNames\.tsv: expected a header line and 1 "):
        dltdv_tsv.read(p, 2)


# ---- Argus --------------------------------------------------------------------------------


def test_argus_tracks_in_column_order_cameras_by_number(tmp_path):
    p = tmp_path / "a-xypts.csv"
    # Argus sorts columns by name: cam_10 would come before cam_2; here track "b" first
    p.write_text("b_cam_1_x,b_cam_1_y,b_cam_2_x,b_cam_2_y,a_cam_1_x,a_cam_1_y,a_cam_2_x,"
                 "a_cam_2_y\n1,2,3,4,5,6,7,8\nNaN,NaN,3,4,NaN,NaN,NaN,NaN\n")  # fmt: skip
    tab = argus.read(p, 2)
    assert tab.names == ("b", "a")
    np.testing.assert_array_equal(tab.data[0], [[[1, 2], [3, 4]], [[5, 6], [7, 8]]])
    assert np.isnan(tab.data[1, 1]).all() and np.isnan(tab.data[1, 0, 0]).all()


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("pt1_cam1_X,pt1_cam1_Y\n1,2\n", r"column 1 'pt1_cam1_X': expected an Argus header.*dltdv"),
        ("a_cam_3_x,a_cam_3_y\n1,2\n", r"column 1 'a_cam_3_x': names camera 3, but the"),
        ("a_cam_1_x,a_cam_1_y,a_cam_2_x,a_cam_2_y\n1,2,3,zz\n",
         r"line 2 \(row 1\), column 4 'a_cam_2_y': not a number: 'zz'"),
        ("a_cam_1_x,a_cam_1_y,a_cam_2_x,a_cam_2_y\n1,2,3,NaN\n",
         r"line 2 \(row 1\), column 4 'a_cam_2_y': missing, but a_cam_2_x = 3"),
        ("a_cam_1_x,a_cam_1_y,a_cam_2_x\n1,2,3\n", r"header: 3 columns for 1 tracks and 2 cameras"),
        ("a_cam_1_x,a_cam_1_y,a_cam_2_x,a_cam_2_y\n1,2,3\n", r"line 2 \(row 1\): 3 fields"),
    ],
)  # fmt: skip
def test_argus_errors(tmp_path, text, match):
    p = tmp_path / "a-xypts.csv"
    p.write_text(text)
    with pytest.raises(TrialError, match=r"a-xypts\.csv: " + match):
        argus.read(p, 2)


# ---- DeepLabCut ---------------------------------------------------------------------------

DLC_HEAD = (
    "scorer,S,S,S,S,S,S\n"
    "bodyparts,head,head,head,tail,tail,tail\n"
    "coords,x,y,likelihood,x,y,likelihood\n"
)


def _dlc(tmp_path, rows, head=DLC_HEAD, name="camDLC.csv"):
    p = tmp_path / name
    p.write_text(head + rows)
    return p


def test_dlc_reads_likelihood_and_bodyparts(tmp_path):
    p = _dlc(tmp_path, "0,1,2,0.95,3,4,0.2\n1,5,6,0.9,7,8,1.0\n")
    cam = dlc.read(p)
    assert cam.names == ("head", "tail")
    np.testing.assert_array_equal(cam.data[0, 0], [1, 2])
    assert np.isnan(cam.data[0, 1]).all()  # likelihood 0.2 < 0.9
    np.testing.assert_array_equal(cam.data[1], [[5, 6], [7, 8]])  # 0.9 is kept
    picked = dlc.read(p, bodyparts=("tail",), likelihood_min=0.1)
    assert picked.names == ("tail",)
    np.testing.assert_array_equal(picked.data[:, 0], [[3, 4], [7, 8]])


@pytest.mark.parametrize(
    ("head", "rows", "match"),
    [
        ("scorer,S,S,S\nindividuals,a,a,a\nbodyparts,h,h,h\ncoords,x,y,likelihood\n", "0,1,2,1\n",
         r"line 2: a multi-animal DeepLabCut file"),
        ("scorer,S,S,S\nbodyparts,h,h,h\ncoords,x,likelihood,y\n", "0,1,2,1\n",
         r"line 3, column 2: expected coords x, y, likelihood"),
        ("pt1_cam1_X,pt1_cam1_Y\n", "1,2\n", r"line 1: expected DeepLabCut's header row 'scorer'"),
        (DLC_HEAD, "0,1,2,1,3,4,1\n2,1,2,1,3,4,1\n",
         r"line 5 \(row 2\), column 1 \(index\): index 2, expected 1"),
        (DLC_HEAD, "0,1,2,1,3,4,1.5\n", r"line 4 \(row 1\), column 7 \(tail likelihood\): "
         r"likelihood 1\.5 outside \[0, 1\]"),
        (DLC_HEAD, "0,1,2,1,3,oops,1\n", r"line 4 \(row 1\), column 6 'S': not a number: 'oops'"),
        (DLC_HEAD, "0,1,2,1,3,4,1\n1,1,2,1,3,4\n", r"line 5 \(row 2\): 6 fields, expected 7"),
        (DLC_HEAD, "0,1,,1,3,4,1\n", r"line 4 \(row 1\), column 3 \(head y\): missing, but"),
        (DLC_HEAD, "labeled-data/v/img001.png,1,2,1,3,4,1\n",
         r"line 4 \(row 1\), column 1 'scorer': index 'labeled-data/v/img001\.png' is not"),
    ],
)  # fmt: skip
def test_dlc_errors(tmp_path, head, rows, match):
    p = _dlc(tmp_path, rows, head=head)
    with pytest.raises(TrialError, match=r"camDLC\.csv: " + match):
        dlc.read(p)


def test_dlc_unknown_bodypart(tmp_path):
    p = _dlc(tmp_path, "0,1,2,1,3,4,1\n")
    with pytest.raises(TrialError, match=r"camDLC\.csv: header: no bodypart 'wing' \(\[tracks\] "
                       r"bodyparts\); the file's bodyparts: head, tail"):  # fmt: skip
        dlc.read(p, bodyparts=("wing",))


def test_dlc_h5_without_pytables_says_how(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "tables" else real(name, *a)
    )
    (tmp_path / "c.h5").write_bytes(b"")
    with pytest.raises(TrialError, match=r'c\.h5: .*needs PyTables: pip install "dfpipe\[dlc\]"'):
        dlc.read(tmp_path / "c.h5")


def test_dlc_h5_multi_animal_refused(tmp_path):
    pytest.importorskip("tables")
    cols = pd.MultiIndex.from_product(
        [["S"], ["a", "b"], ["head"], ["x", "y", "likelihood"]],
        names=["scorer", "individuals", "bodyparts", "coords"],
    )
    pd.DataFrame(np.ones((2, 6)), columns=cols).to_hdf(tmp_path / "m.h5", key="df_with_missing")
    with pytest.raises(TrialError, match=r"m\.h5: columns: a multi-animal DeepLabCut file"):
        dlc.read(tmp_path / "m.h5")


# ---- [tracks] keys in trial.toml ----------------------------------------------------------

BASE = """[trial]
fps = 100

[cameras]
names = ["a", "b"]
origin = "{origin}"
{size}
[calibration]
dlt = "dlt.csv"

[tracks]
{tracks}
"""


def _cfg(tmp_path, tracks, origin="top-left", size="image_size = [[100, 80], [100, 80]]"):
    (tmp_path / "trial.toml").write_text(BASE.format(origin=origin, size=size, tracks=tracks))
    return load_trial(tmp_path)


@pytest.mark.parametrize(
    ("tracks", "match"),
    [
        ('format = "sleap"\nfile = "t.csv"', r"\[tracks\] format: must be one of 'dltdv'"),
        ('format = "dlc"\nfile = "t.csv"', r"\[tracks\] file: with format = \"dlc\" give files"),
        ('format = "dlc"\nfiles = ["a.csv"]', r"\[tracks\] files: 1 files for 2 cameras"),
        ('format = "dlc"\nfiles = ["a.csv", "a.csv"]', r"\[tracks\] files: 'a\.csv' is given tw"),
        ('format = "dlc"\nfiles = ["a.csv", "b.txt"]', r"\[tracks\] files: 'b\.txt': expected a "),
        ('format = "dlc"\nfiles = ["a.csv", "b.csv"]\nlikelihood_min = 2',
         r"\[tracks\] likelihood_min: must be in \[0, 1\]"),
        ('format = "dlc"\nfiles = ["a.csv", "b.csv"]\nbodyparts = ["x", "x"]',
         r"\[tracks\] bodyparts: must be a list of distinct"),
        ('file = "t.csv"\nlikelihood_min = 0.5', r"\[tracks\] likelihood_min: only used "),
        ('file = "t.csv"\nframe_offsets = [0]', r"\[tracks\] frame_offsets: 1 offsets for 2"),
        ('file = "t.csv"\nframe_offsets = [0, 1.5]', r"\[tracks\] frame_offsets: must be a list"),
        ('file = "t.csv"\npixel_offsets = [[0, 0]]', r"\[tracks\] pixel_offsets: must be a CSV"),
        ('file = "t.csv"\npixel_offsets = "../x.csv"', r"\[tracks\] pixel_offsets: path .* leaves"),
        ('file3d = "t.csv"\nformat = "argus"', r"\[tracks\] format: only used with 2D tracks"),
        ('file3d = "t.csv"\nfile = "t.csv"', r"\[tracks\] file: give exactly one of file"),
    ],
)  # fmt: skip
def test_tracks_key_errors(tmp_path, tracks, match):
    with pytest.raises(TrialError, match=r"trial\.toml: " + match):
        _cfg(tmp_path, tracks)


def test_dlc_bottom_left_needs_image_size(tmp_path):
    with pytest.raises(TrialError, match=r"trial\.toml: \[cameras\] image_size: required with "
                       r"\[tracks\] format = \"dlc\" and origin = \"bottom-left\""):  # fmt: skip
        _cfg(tmp_path, 'format = "dlc"\nfiles = ["a.csv", "b.csv"]', "bottom-left", "")


def test_pixel_offsets_file_errors(tmp_path):
    for c in "ab":
        _dlc(tmp_path, "0,1,2,1,3,4,1\n1,1,2,1,3,4,1\n", name=f"{c}.csv")
    cfg = _cfg(tmp_path, 'format = "dlc"\nfiles = ["a.csv", "b.csv"]\npixel_offsets = "o.csv"')
    (tmp_path / "o.csv").write_text("cam1_x,cam1_y,cam2_x,cam2_y\n0,0,1,1\n")
    with pytest.raises(TrialError, match=r"o\.csv: 1 rows, but a\.csv has 2: one row of offsets"):
        read_tracks(cfg)
    (tmp_path / "o.csv").write_text("cam1_x,cam1_y,cam2_x,cam2_y\n0,0,1,1\n0,0,NaN,NaN\n")
    with pytest.raises(TrialError, match=r"o\.csv: line 3 \(row 2\), column cam2_x: missing, but "
                       "camera b has points in that row"):  # fmt: skip
        read_tracks(cfg)
    (tmp_path / "o.csv").write_text("x1,y1\n0,0\n")
    with pytest.raises(TrialError, match=r"o\.csv: header: expected 4 columns cam1_x,cam1_y"):
        read_tracks(cfg)


def test_dlc_bottom_left_flip_and_pixel_offsets(tmp_path):
    """Offsets are added in the file's own (top-left) pixels, then v = H − v."""
    _dlc(tmp_path, "0,1,2,1,3,4,1\n", name="a.csv")
    _dlc(tmp_path, "0,5,6,1,7,8,1\n", name="b.csv")
    cfg = _cfg(
        tmp_path,
        'format = "dlc"\nfiles = ["a.csv", "b.csv"]\npixel_offsets = [[10, 20], [0, 1]]',
        "bottom-left",
    )
    got = read_tracks(cfg).data
    np.testing.assert_array_equal(got[0, :, 0], [[11, 80 - 22], [13, 80 - 24]])
    np.testing.assert_array_equal(got[0, :, 1], [[5, 80 - 7], [7, 80 - 9]])


def test_parse_once_shares_one_parse_and_forgets_after(tmp_path):
    p = tmp_path / "f.txt"
    p.write_text("x")
    calls = []

    def read():
        calls.append(1)
        return np.zeros(3)

    with parse_once():
        a = memo("k", p, None, read)
        b = memo("k", p, None, read)
        memo("k", p, 2, read)  # other parameters: parsed again
        assert a is b and not a.flags.writeable
    assert len(calls) == 2
    memo("k", p, None, read)  # outside a run: always read
    assert len(calls) == 3
