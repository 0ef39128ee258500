"""Point files: DLTdv header styles, missing values, DLT precision, clear errors.

Every error names the file, the line and the data row (row r is line r + 1), and the column.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from dfpipe.pipeline.errors import TrialError
from dfpipe.pipeline.pointfiles import (
    dlt_text,
    read_control,
    read_dlt,
    read_xypts,
    read_xypts_header,
    read_xyz,
    write_dlt,
    write_xypts,
    write_xyz,
)


def test_xypts_round_trip_full_precision(tmp_path):
    data = np.random.default_rng(0).uniform(0, 1024, (7, 4, 3, 2))
    data[2, 1, 0] = np.nan
    write_xypts(tmp_path / "a.csv", data)
    back = read_xypts(tmp_path / "a.csv", 3)
    np.testing.assert_array_equal(back.data, data)  # bit for bit, NaN included
    assert back.names == ("pt1", "pt2", "pt3", "pt4")


def test_dltdv84_named_points_with_u_v_and_blank_cells(tmp_path):
    # DLTdv 8.4 names its points and may write _U/_V; blank cells are missing.
    (tmp_path / "b.csv").write_text(
        "head_cam1_U,head_cam1_V,head_cam2_U,head_cam2_V,tail_cam1_U,tail_cam1_V,tail_cam2_U,"
        "tail_cam2_V\n1.5,2.5,3.5,4.5,,,7,8\nNaN,NaN,1,2,3,4,5,6\n"
    )
    t = read_xypts(tmp_path / "b.csv", 2)
    assert t.names == ("head", "tail") and t.data.shape == (2, 2, 2, 2)
    np.testing.assert_array_equal(t.data[0, 0], [[1.5, 2.5], [3.5, 4.5]])
    assert np.isnan(t.data[0, 1, 0]).all() and np.isnan(t.data[1, 0, 0]).all()
    assert t.data[1, 1, 1, 1] == 6


def test_columns_in_any_order_are_mapped_by_name(tmp_path):
    (tmp_path / "c.csv").write_text("pt1_cam2_Y,pt1_cam1_X,pt1_cam1_Y,pt1_cam2_X\n4,1,2,3\n")
    np.testing.assert_array_equal(read_xypts(tmp_path / "c.csv", 2).data[0, 0], [[1, 2], [3, 4]])


@pytest.mark.parametrize(
    ("text", "cams", "match"),
    [
        ("pt1_cam1_X,pt1_cam1_Y\n1,2\n", 2, r"2 columns for 1 points and 2 cameras; expected 4"),
        ("pt1_cam1_X,pt1_cam3_Y\n1,2\n", 2, r"column 'pt1_cam3_Y': names camera 3"),
        ("x1,y1\n1,2\n", 1, r"column 1 'x1': expected a header like pt1_cam1_X"),
        (
            "pt1_cam1_X,pt1_cam1_Y\n1,abc\n",
            1,
            r"bad\.csv: line 2 \(row 1\), column 2 'pt1_cam1_Y': not a number: 'abc'",
        ),
        ("", 1, r"header: empty file"),
    ],
)
def test_bad_xypts_name_the_problem(tmp_path, text, cams, match):
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(TrialError, match=match):
        read_xypts(tmp_path / "bad.csv", cams)


def test_dlt_any_precision_and_layout(tmp_path):
    L = np.random.default_rng(1).normal(size=(3, 11))
    write_dlt(tmp_path / "full.csv", L)
    np.testing.assert_array_equal(read_dlt(tmp_path / "full.csv", 3), L)
    # easyWand/DLTdv files with few digits and white space separation read the same way.
    rows = "\n".join("  ".join(f"{x:.4f}" for x in row) for row in L.T)
    (tmp_path / "short.txt").write_text(rows + "\n\n")
    np.testing.assert_allclose(read_dlt(tmp_path / "short.txt", 3), L, atol=5e-5)
    with pytest.raises(TrialError, match=r"3 columns of coefficients for 2 cameras"):
        read_dlt(tmp_path / "full.csv", 2)


def test_xyz_and_control(tmp_path):
    X = np.random.default_rng(2).normal(size=(5, 2, 3))
    write_xyz(tmp_path / "x.csv", X, names=["a", "b"])
    back = read_xyz(tmp_path / "x.csv")
    np.testing.assert_array_equal(back.data, X)
    assert back.names == ("a", "b")
    (tmp_path / "ctl.csv").write_text("X,Y,Z,cam1_X,cam1_Y,cam2_X,cam2_Y\n1,2,3,4,5,NaN,NaN\n")
    Xc, uv = read_control(tmp_path / "ctl.csv", 2)
    assert Xc.tolist() == [[1, 2, 3]] and np.isnan(uv[0, 1]).all()
    with pytest.raises(TrialError, match=r"ctl\.csv: header: expected 9 columns"):
        read_control(tmp_path / "ctl.csv", 3)


# --- text encoding -------------------------------------------------------------------------

XY2 = "pt1_cam1_X,pt1_cam1_Y,pt1_cam2_X,pt1_cam2_Y\n"  # one point, two cameras
XYZ = "pt1_X,pt1_Y,pt1_Z\n"
CTL = "X,Y,Z,cam1_X,cam1_Y,cam2_X,cam2_Y\n"
READERS = {  # name → (header, a good data row, reader)
    "xypts": (XY2, "1,2,3,4", lambda p: read_xypts(p, 2)),
    "xyz": (XYZ, "1,2,3", read_xyz),
    "control": (CTL, "1,2,3,4,5,6,7", lambda p: read_control(p, 2)),
}


def _write(tmp_path, text: str | bytes, name: str = "f.csv"):
    path = tmp_path / name
    if isinstance(text, str):
        path.write_text(text, encoding="utf-8", newline="")
    else:
        path.write_bytes(text)
    return path


@pytest.mark.parametrize("kind", [*READERS, "dlt"])
def test_non_utf8_names_file_line_and_byte(tmp_path, kind):
    if kind == "dlt":
        good = b"1,2\n" * 11
        raw = good[:8] + b"3.5\xe9,4\n" + good[8:]  # line 3
        read = read_dlt
    else:
        header, row, read = READERS[kind]
        raw = (header + row + "\n" + row + "\n").encode()
        raw += b"caf\xe9," + row.encode()[2:] + b"\n"  # Latin-1 on line 4
    at = raw.index(b"\xe9")
    line = raw[:at].count(b"\n") + 1
    path = _write(tmp_path, raw)
    msg = rf"f\.csv: line {line}: not UTF-8 text \(byte 0xe9 at offset {at}\)"
    with pytest.raises(TrialError, match=msg):
        read(path)


def test_header_check_reads_the_whole_file_as_utf8(tmp_path):
    path = _write(tmp_path, XY2.encode() + b"1,2,3,4\n\xff\xfe,,,\n")
    with pytest.raises(TrialError, match=r"f\.csv: line 3: not UTF-8 text \(byte 0xff at offset"):
        read_xypts_header(path, 2)


@pytest.mark.parametrize("kind", READERS)
def test_utf8_bom_is_accepted(tmp_path, kind):
    header, row, read = READERS[kind]
    text = header + row + "\n"
    plain = read(_write(tmp_path, text, "plain.csv"))
    bom = read(_write(tmp_path, "\ufeff" + text, "bom.csv"))  # Excel's "CSV UTF-8"
    if kind == "control":
        for a, b in zip(plain, bom, strict=True):
            np.testing.assert_array_equal(a, b)
    else:
        np.testing.assert_array_equal(bom.data, plain.data)
        assert bom.names == plain.names == ("pt1",)


def test_utf8_bom_in_a_dlt_file_and_the_byte_offset_counts_it(tmp_path):
    L = np.arange(22.0).reshape(2, 11)
    path = _write(tmp_path, "\ufeff" + dlt_text(L))
    np.testing.assert_array_equal(read_dlt(path, 2), L)
    raw = b"\xef\xbb\xbf" + XY2.encode() + b"1,\xe9,3,4\n"
    with pytest.raises(TrialError, match=r"line 2: not UTF-8 text \(byte 0xe9 at offset 49\)"):
        read_xypts(_write(tmp_path, raw), 2)


# --- rows: one per line, as many fields as the header ---------------------------------------


@pytest.mark.parametrize("kind", READERS)
@pytest.mark.parametrize(
    ("rows", "match"),
    [
        (["{row}", "{short}", "{row}"], r"line 3 \(row 2\): {n1} fields, expected {n}.*truncated"),
        (["{row}", "{row},9"], r"line 3 \(row 2\): {n2} fields, expected {n}, one per header"),
        (["{row}", "{row}", "{short}"], r"line 4 \(row 3\): {n1} fields.*truncated"),  # last
        (["{row}", "", "{row}"], r"line 3 \(row 2\): empty line before the last row"),
        (["{row}", "   ", "{row}"], r"line 3 \(row 2\): empty line before the last row"),
    ],
)
def test_rows_of_the_wrong_length_name_line_and_row(tmp_path, kind, rows, match):
    header, row, read = READERS[kind]
    n = row.count(",") + 1
    short = row.rsplit(",", 1)[0]
    text = header + "\n".join(r.format(row=row, short=short) for r in rows) + "\n"
    path = _write(tmp_path, text)
    with pytest.raises(TrialError, match=r"f\.csv: " + match.format(n=n, n1=n - 1, n2=n + 1)):
        read(path)


@pytest.mark.parametrize("end", ["\n", "", "\n\n", "\n\n  \n", "\r\n\r\n"])
def test_empty_lines_at_the_end_are_fine(tmp_path, end):
    t = read_xypts(_write(tmp_path, XY2 + "1,2,3,4\n5,6,7,8" + end), 2)
    np.testing.assert_array_equal(t.data.reshape(2, 4), [[1, 2, 3, 4], [5, 6, 7, 8]])


def test_a_row_of_empty_cells_is_a_frame_with_nothing_seen(tmp_path):
    t = read_xypts(_write(tmp_path, XY2 + "1,2,3,4\n,,,\n5,6,7,8\n"), 2)
    assert t.n_frames == 3 and np.isnan(t.data[1]).all()
    np.testing.assert_array_equal(t.data[2].ravel(), [5, 6, 7, 8])


def test_header_only_gives_zero_rows(tmp_path):
    assert read_xypts(_write(tmp_path, XY2), 2).data.shape == (0, 1, 2, 2)
    assert read_xyz(_write(tmp_path, XYZ)).data.shape == (0, 1, 3)


# --- numbering: every message says "line L (row r), column j 'name'" --------------------------


@pytest.mark.parametrize("kind", READERS)
@pytest.mark.parametrize("newline", ["\n", "\r\n", "\r"])
def test_messages_name_line_row_and_column(tmp_path, kind, newline):
    header, row, read = READERS[kind]
    rows = [row] * 12
    rows[9] = row.replace("2", "abc")  # data row 10 = line 11; "2" is the 2nd column
    text = newline.join([header.rstrip("\n"), *rows, ""])
    path = _write(tmp_path, text)
    col = re.escape(header.split(",")[1])
    with pytest.raises(
        TrialError, match=rf"f\.csv: line 11 \(row 10\), column 2 '{col}': not a number: 'abc'"
    ):
        read(path)


# --- DLT files: line, column and the text at fault ----------------------------------------------


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda r: r[:4] + ["1.0,2.0"] + r[5:], r"line 5: 2 values, expected 3 \(one per camera"),
        (lambda r: r[:4] + ["1.0 2.0"] + r[5:], r"line 5: 2 values, expected 3"),
        (lambda r: r[:4] + ["1.0,,3.0"] + r[5:], r"line 5, column 2: empty cell"),
        (lambda r: r[:4] + ["1.0, ,3.0"] + r[5:], r"line 5, column 2: empty cell"),
        (
            lambda r: ["cam1,cam2,cam3", *r],
            r"line 1, column 1: not a number: 'cam1' \(a DLT file has no header row\)",
        ),
        (lambda r: r[:6] + ["1.0,abc,3.0"] + r[7:], r"line 7, column 2: not a number: 'abc'"),
        (lambda r: r[:2] + ["1.0,2.0,NaN"] + r[3:], r"line 3, column 3: .*finite, got 'NaN'"),
        (lambda r: r[:2] + ["inf,2.0,3.0"] + r[3:], r"line 3, column 1: .*finite, got 'inf'"),
    ],
)
def test_bad_dlt_cells_name_line_and_column(tmp_path, edit, match):
    rows = dlt_text(np.ones((3, 11))).splitlines()
    path = _write(tmp_path, "\n".join(edit(rows)) + "\n", "dlt.csv")
    with pytest.raises(TrialError, match=r"dlt\.csv: " + match):
        read_dlt(path, 3)


# --- cell spellings ------------------------------------------------------------------------------

MISSING = ["", " ", "NaN", "nan", "NAN", "nAn", "NA", "na", "-nan", "+nan", "-NaN", " NaN ",
           '"NaN"', '" nan "', "\tNA", '""']  # fmt: skip


@pytest.mark.parametrize("cell", MISSING)
def test_missing_spellings_are_nan(tmp_path, cell):
    t = read_xypts(_write(tmp_path, XY2 + f"1,2,{cell},{cell}\n"), 2)
    np.testing.assert_array_equal(t.data[0, 0, 0], [1, 2])
    assert np.isnan(t.data[0, 0, 1]).all()


@pytest.mark.parametrize(
    ("cell", "value"),
    [("1.5", 1.5), (" 2 ", 2.0), ("+3", 3.0), (".5", 0.5), ("5.", 5.0), ("-1e3", -1000.0),
     ("1E-2", 0.01), ('"7.25"', 7.25), ("1e9", 1e9), ("-1e9", -1e9),
     ("0.1000000000000000055511151231257827", 0.1), ("123.4567890123", 123.4567890123)],
)  # fmt: skip
def test_numbers_parse_exactly(tmp_path, cell, value):
    t = read_xypts(_write(tmp_path, XY2 + f"{cell},{cell},0,0\n"), 2)
    assert t.data[0, 0, 0].tolist() == [value, value]


@pytest.mark.parametrize("cell", ["inf", "-inf", "INF", "Infinity", "-infinity", "1e300",
                                  "-2e9", "1e400", "1000000001"])  # fmt: skip
@pytest.mark.parametrize("kind", READERS)
def test_inf_and_absurd_values_are_errors(tmp_path, kind, cell):
    header, row, read = READERS[kind]
    bad = row.split(",")
    bad[1] = cell
    path = _write(tmp_path, header + row + "\n" + ",".join(bad) + "\n")
    col = re.escape(header.split(",")[1])
    msg = rf"f\.csv: line 3 \(row 2\), column 2 '{col}': not a finite coordinate of plausible size"
    with pytest.raises(TrialError, match=msg + re.escape(f" (|value| ≤ 1e9): {cell!r}")):
        read(path)


@pytest.mark.parametrize("cell", ["abc", "1_000", "0x1A", "TRUE", '"1,5"', "N/A", "null", "1e",
                                  "--1", "nan(0x1)", "\x001"])  # fmt: skip
def test_other_text_is_not_a_number(tmp_path, cell):
    path = _write(tmp_path, XY2 + f"1,{cell},3,4\n")
    text = cell.strip('"') if cell.startswith('"') else cell  # CSV quotes are not the cell's text
    msg = rf"line 2 \(row 1\), column 2 'pt1_cam1_Y': not a number: {re.escape(repr(text))}"
    with pytest.raises(TrialError, match=msg):
        read_xypts(path, 2)


# --- a point is seen whole or not at all ------------------------------------------------------


@pytest.mark.parametrize(
    ("row", "match"),
    [
        ("1,NaN,3,4", r"column 2 'pt1_cam1_Y': missing, but pt1_cam1_X = 1: a camera sees"),
        ("1,2,,4", r"column 3 'pt1_cam2_X': missing, but pt1_cam2_Y = 4: a camera sees"),
        ("1,2,3, NA", r"column 4 'pt1_cam2_Y': missing, but pt1_cam2_X = 3"),
    ],
)
def test_half_a_pixel_pair_is_an_error(tmp_path, row, match):
    path = _write(tmp_path, XY2 + "1,2,3,4\n,,,\n" + row + "\n")
    with pytest.raises(TrialError, match=r"f\.csv: line 4 \(row 3\), " + match):
        read_xypts(path, 2)


def test_half_a_pixel_pair_reports_the_first_column_of_the_first_row(tmp_path):
    # DLTdv 8.4 order (columns by camera, then point) and two bad pairs in one row
    header = "a_cam1_X,b_cam1_X,a_cam1_Y,b_cam1_Y\n"
    path = _write(tmp_path, header + "1,2,3,4\n1,,3,\n1,,,4\n")
    with pytest.raises(TrialError, match=r"line 4 \(row 3\), column 2 'b_cam1_X': missing, but"):
        read_xypts(path, 1)


def test_control_pixel_pair_and_lab_coordinates(tmp_path):
    ok = "1,2,3,4,5,6,7\n"
    path = _write(tmp_path, CTL + ok + "1,2,3,4,5,,7\n")
    with pytest.raises(
        TrialError, match=r"f\.csv: line 3 \(row 2\), column 6 'cam2_X': missing, but cam2_Y = 7"
    ):
        read_control(path, 2)
    for cell in ["NaN", ""]:
        path = _write(tmp_path, CTL + ok + ok + f"1,{cell},3,4,5,6,7\n")
        with pytest.raises(
            TrialError,
            match=r"f\.csv: line 4 \(row 3\), column 2 'Y': missing: a control point needs its "
            r"lab X, Y and Z",
        ):
            read_control(path, 2)
    # a camera that misses a point misses both coordinates: fine
    X, uv = read_control(_write(tmp_path, CTL + ok + "1,2,3,NaN,nan,6,7\n"), 2)
    assert np.isnan(uv[1, 0]).all() and uv[1, 1].tolist() == [6, 7] and X[1].tolist() == [1, 2, 3]


def test_xyz_point_has_all_coordinates_or_none(tmp_path):
    t = read_xyz(_write(tmp_path, XYZ + "1,2,3\n,,\nNaN,NA,nan\n"))
    assert np.isnan(t.data[1:]).all()
    with pytest.raises(TrialError, match=r"line 3 \(row 2\), column 3 'pt1_Z': missing, but"):
        read_xyz(_write(tmp_path, XYZ + "1,2,3\n1,2,\n"))


# --- the fast path ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "body",
    [
        "1,2,3,4\n5,6,7,8\n",
        "1,2,NaN,NaN\n,,,\n5e-3,-6.25e+2,7,8\n",
        "1,2,3,4\r\n5,6,nan,nan\r\n\r\n\n",  # CRLF, empty lines at the end
        "1,2,NA,NA\n-nan,+nan,3,4\n",
        "1,2,3,4\n5,6,7,8",  # no newline after the last row
        "1,2,3,4\n5,6,7,8\n  \n\t\n",  # white space after the last row
        "1,2,3,4\r5,6,7,8\r",  # lone CR line ends (old Mac)
        "1,,,\n,,,\n5,6,7,8\n",  # empty rows: all missing, not empty lines
    ],
)
def test_fast_path_reads_clean_files_as_the_careful_path_does(tmp_path, body):
    from dfpipe.pipeline.pointfiles import _fast_values, _numbers, _read_csv

    path = _write(tmp_path, XY2 + body)
    fast = _fast_values(path)
    assert fast is not None  # plain numbers: taken by the fast reader
    careful = _read_csv(path)
    assert fast[0] == careful.cols
    np.testing.assert_array_equal(fast[1], _numbers(careful))


@pytest.mark.parametrize("body", ["1,2,3\n", '1,"2",3,4\n', "1,TRUE,3,4\n", "1,inf,3,4\n",
                                  "1,2,3,4\n\n5,6,7,8\n", "1,2e10,3,4\n", "1,-2e10,3,4\n",
                                  "1,2,3\n5,6,7,8,9\n",  # a short and a long row: same commas
                                  "1,2,3,4,5\n5,6,7\n",  # the long one first (pandas' index)
                                  "1,2,3,4\n5,6,7,8\n\u00e9\n",  # not ASCII
                                  ",,,\n\n5,6,7,8\n",  # an empty line after an empty row
                                  "1,2,3,4\r,,,\r\r5,6,7,8\r",  # the same with CR line ends
                                  "1,nan(0x1),3,4\n",  # a NaN spelling the careful path refuses
                                  ""])  # fmt: skip
def test_fast_path_leaves_anything_else_to_the_careful_path(tmp_path, body):
    from dfpipe.pipeline.pointfiles import _fast_values

    assert _fast_values(_write(tmp_path, XY2 + body)) is None


def test_fast_path_counts_nulls_across_groups_of_batches(tmp_path, monkeypatch):
    # The nulls of a file of several record batches are counted per group of batches; a
    # NaN spelled otherwise in the last batch still sends the file to the careful path.
    from dfpipe.pipeline import pointfiles

    rows = [f"{i},{i + 0.5},NaN,{-i}e-2\n" for i in range(120_000)]  # ~3 MB: 3+ batches
    clean = _write(tmp_path, XY2 + "".join(rows), "clean.csv")
    rows[-5] = "1,Nan,3,4\n"  # pyarrow reads "Nan" as a NaN, not as a missing value
    odd = _write(tmp_path, XY2 + "".join(rows), "odd.csv")
    whole = pointfiles._fast_values(clean)
    assert whole is not None and whole[1].shape == (120_000, 4)
    assert np.isnan(whole[1][:, 2]).all() and whole[1][-1, 3] == -1199.99
    for group in (1, 2, 3):
        monkeypatch.setattr(pointfiles, "_COUNT_BATCHES", group)
        fast = pointfiles._fast_values(clean)
        np.testing.assert_array_equal(fast[1], whole[1])
        assert pointfiles._fast_values(odd) is None


def test_fast_path_scans_in_chunks(tmp_path, monkeypatch):
    # Chunk boundaries inside CRLF pairs and inside trailing white space change nothing.
    from dfpipe.pipeline import pointfiles

    rows = "".join(f"{i},{i + 0.5},NaN,{-i}e-2\r\n" for i in range(40)) + "\r\n \r\n"
    path = _write(tmp_path, "\ufeff" + XY2.replace("\n", "\r\n") + rows)  # with a BOM
    whole = pointfiles._fast_values(path)
    for chunk in (1, 2, 3, 7, 64):
        monkeypatch.setattr(pointfiles, "_CHUNK", chunk)
        fast = pointfiles._fast_values(path)
        assert fast is not None and fast[0] == whole[0]
        np.testing.assert_array_equal(fast[1], whole[1])
    assert whole[1].shape == (40, 4) and whole[1][39].tolist()[:2] == [39.0, 39.5]


def test_empty_lines_are_found_across_chunk_boundaries(tmp_path, monkeypatch):
    # The fast reader takes an empty line for a row of nulls; the look for one runs only
    # when such rows exist, in chunks, and finds one split between two chunks.
    from dfpipe.pipeline import pointfiles

    rows = ["1,2,3,4", ",,,", "5,6,7,8", ",,,", "9,10,11,12"]
    for end in ("\n", "\r\n"):
        clean = _write(tmp_path, XY2 + end.join(rows) + end, "clean.csv")
        holed = _write(tmp_path, XY2 + end.join([*rows[:3], "", *rows[3:]]) + end, "holed.csv")
        for chunk in (1, 2, 3, 7, 64):
            monkeypatch.setattr(pointfiles, "_CHUNK", chunk)
            fast = pointfiles._fast_values(clean)
            assert fast is not None and fast[1].shape == (5, 4)
            assert np.isnan(fast[1][[1, 3]]).all()
            assert pointfiles._fast_values(holed) is None


def test_a_non_ascii_header_takes_the_fast_path(tmp_path):
    from dfpipe.pipeline.pointfiles import _fast_values

    header = "flügel_cam1_X,flügel_cam1_Y,flügel_cam2_X,flügel_cam2_Y\n"
    fast = _fast_values(_write(tmp_path, header + "1,2,3,4\n"))
    assert fast is not None and fast[0][0] == "flügel_cam1_X"
    t = read_xypts(_write(tmp_path, header + "1,2,3,4\n"), 2)
    assert t.names == ("flügel",) and t.data.shape == (1, 1, 2, 2)


def test_a_quoted_header_reads_the_same_by_either_path(tmp_path):
    quoted = ",".join(f'"{c}"' for c in XY2.strip().split(",")) + "\n"
    t = read_xypts(_write(tmp_path, quoted + "1,2,3,4\n"), 2)
    assert t.names == ("pt1",)
    np.testing.assert_array_equal(t.data[0, 0], [[1.0, 2.0], [3.0, 4.0]])


# --- the header is checked first, and messages stay short ------------------------------------


@pytest.mark.parametrize("kind", READERS)
@pytest.mark.parametrize(("delim", "name"), [(";", "';'"), ("\t", "tab")])
def test_another_delimiter_is_named_before_any_cell_is_read(tmp_path, kind, delim, name):
    # Excel in many locales writes ';'; a tab-separated export reads as one wide column.
    header, row, read = READERS[kind]
    text = header.replace(",", delim) + (row.replace(",", delim) + "\n") * 3
    path = _write(tmp_path, text)
    with pytest.raises(TrialError) as exc:
        read(path)
    assert exc.value.path == path and exc.value.where == "header"
    assert f"the file seems to use {name} as delimiter; dfpipe reads comma-separated" in str(exc)
    assert len(exc.value.message) < 150  # not the whole header, nor the whole row


def test_a_wide_semicolon_file_gives_a_short_header_message(tmp_path):
    # The audit's file: 39 points × 3 cameras in one ';'-joined column (5,000 characters).
    header = ";".join(f"pt{p}_cam{c}_{a}" for p in range(1, 40) for c in (1, 2, 3) for a in "XY")
    row = ";".join(["512.25"] * 234)
    path = _write(tmp_path, header + "\n" + row + "\n")
    with pytest.raises(TrialError, match=r"f\.csv: header: one column 'pt1_cam1_X;pt1_cam1_Y;"
                       r"[^']{0,30}…': the file seems to use ';' as delimiter") as exc:  # fmt: skip
        read_xypts(path, 3)
    assert len(str(exc.value)) < len(str(path)) + 160


def test_the_header_is_checked_before_the_cells(tmp_path):
    # a header for one camera in a three-camera trial, and text in every cell
    path = _write(tmp_path, "pt1_cam1_X,pt1_cam1_Y\nabc,def\n")
    with pytest.raises(TrialError, match=r"header: 2 columns for 1 points and 3 cameras"):
        read_xypts(path, 3)
    path = _write(tmp_path, "pt1_X,pt1_Y,pt1_W\nabc,1,2\n")
    with pytest.raises(TrialError, match=r"column 3 'pt1_W': expected a header like pt1_X"):
        read_xyz(path)
    path = _write(tmp_path, "X,Y,Z,cam1_X\nabc,1,2,3\n")
    with pytest.raises(TrialError, match=r"header: expected 5 columns"):
        read_control(path, 1)


@pytest.mark.parametrize(
    ("kind", "header", "match"),
    [
        # the audit's cases: pt1_X written twice (pt1_Y renamed), a point name repeated
        ("xyz", "pt1_X,pt1_X,pt1_Z", r"column 'pt1_X' appears twice \(columns 1 and 2\)"),
        (
            "xypts",
            XY2.strip() + "," + XY2.strip(),
            r"column 'pt1_cam1_X' appears twice \(columns 1 and 5\)",
        ),
        ("control", "X,Y,Z,cam1_X,cam1_X,cam2_X,cam2_Y", r"column 'cam1_X' appears twice"),
        # the same coordinate spelled two ways
        (
            "xypts",
            "pt1_cam1_X,pt1_cam1_Y,pt1_cam2_X,pt1_cam1_U",
            r"columns 1 'pt1_cam1_X' and 4 'pt1_cam1_U' name the same coordinate",
        ),
        ("xyz", "pt1_X,pt1_Y,pt1_Z,pt1_x", r"columns 1 'pt1_X' and 4 'pt1_x' name the same"),
    ],
)
def test_duplicate_columns_are_named_with_their_positions(tmp_path, kind, header, match):
    _, _, read = READERS[kind]
    n = header.count(",") + 1
    path = _write(tmp_path, header + "\n" + ",".join(["1"] * n) + "\n")
    with pytest.raises(TrialError, match=r"f\.csv: header: " + match):
        read(path)


def test_a_missing_header_row_is_named(tmp_path):
    # the first line is data: many equal numbers would otherwise read as "appears twice"
    path = _write(tmp_path, "1.5,NaN,NaN,NaN\n1,2,3,4\n")
    with pytest.raises(
        TrialError,
        match=r"column 1 '1\.5': expected a header like pt1_cam1_X: the first line holds "
        r"numbers \(is the header row missing\?\)",
    ):
        read_xypts(path, 2)


def test_long_cell_texts_are_cut_in_messages(tmp_path):
    long = "x" * 500
    path = _write(tmp_path, XY2 + f"1,{long},3,4\n")
    with pytest.raises(TrialError, match=r"not a number: 'x{39}…' \(missing is empty") as exc:
        read_xypts(path, 2)
    assert len(exc.value.message) < 100
    with pytest.raises(TrialError, match=r"column 1 'y{39}…': expected a header like pt1_X"):
        read_xyz(_write(tmp_path, "y" * 300 + ",pt1_Y,pt1_Z\n1,2,3\n"))


def test_a_semicolon_dlt_file_is_named(tmp_path):
    path = _write(tmp_path, "1.5;2.5;3.5\n" * 11)
    with pytest.raises(
        TrialError, match=r"line 1, column 1: not a number: '1\.5;2\.5;3\.5' \(the file seems "
        r"to use ';' as delimiter"
    ):  # fmt: skip
        read_dlt(path)


@pytest.mark.parametrize("end", ["\n", "\r\n", "\r"])
@pytest.mark.parametrize("pieces", [2, 3, 7])
def test_a_large_file_read_in_pieces_equals_one_read(tmp_path, monkeypatch, end, pieces):
    # Cut at line ends into one piece per core, parsed in threads into their rows; lone CR
    # line ends (newlines miscount the rows) fall back to one piece.
    from dfpipe.pipeline import pointfiles

    rng = np.random.default_rng(len(end) + pieces)
    vals = rng.normal(0, 500, (300, 4)).round(rng.integers(0, 9))
    vals[rng.random((300, 4)) < 0.1] = np.nan
    vals[[17, 18, 250]] = np.nan  # empty rows
    body = end.join(",".join("" if np.isnan(v) else repr(float(v)) for v in row) for row in vals)
    path = _write(tmp_path, XY2 + body + end)  # (a header line ends in LF or CRLF)
    whole = pointfiles._fast_values(path)
    monkeypatch.setattr(pointfiles, "_SPLIT_BYTES", 64)
    monkeypatch.setattr(pointfiles, "thread_budget", lambda: pieces)
    split = pointfiles._fast_values(path)
    assert whole is not None and split is not None
    np.testing.assert_array_equal(split[1], vals)
    np.testing.assert_array_equal(whole[1], vals)
    holed = _write(tmp_path, XY2 + "\n".join([*body.split(end)[:100], "", *body.split(end)[100:]]))
    assert pointfiles._fast_values(holed) is None  # an empty line: the careful path


def test_batches_by_tensor_equal_batches_by_column(tmp_path, monkeypatch):
    # pyarrow ≥ 16 hands a batch over as one row-major tensor (nulls → NaN); older pyarrow
    # column by column: the same values and the same null count either way.
    from dfpipe.pipeline import pointfiles

    rng = np.random.default_rng(4)
    vals = rng.normal(0, 500, (2000, 4)).round(3)
    vals[rng.random((2000, 4)) < 0.2] = np.nan
    body = "\n".join(",".join("" if np.isnan(v) else repr(float(v)) for v in row) for row in vals)
    path = _write(tmp_path, XY2 + body + "\n")
    assert pointfiles._row_major_tensors()
    tensor = pointfiles._fast_values(path)
    monkeypatch.setattr(pointfiles, "_row_major_tensors", lambda: False)
    by_column = pointfiles._fast_values(path)
    np.testing.assert_array_equal(tensor[1], vals)
    np.testing.assert_array_equal(by_column[1], vals)
