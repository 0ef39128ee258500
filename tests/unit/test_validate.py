"""validate_trial: every data file is read in full before any stage runs.

Each bad trial must raise ``TrialError`` naming the file and the row (or key), and
``dfpipe run`` on it must exit 2 without creating the output folder.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from dfpipe.pipeline.cli import main
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.errors import TrialError
from dfpipe.pipeline.pointfiles import write_xypts, write_xyz
from dfpipe.pipeline.smoothing import window_samples
from dfpipe.pipeline.validate import MIN_BODY_FRAMES, MIN_FRAMES, validate_trial
from tests.conftest import project_dlt, write_dlt_trial

BODY = """[markers]
yframe = [1, 2, 3]

[anatomy]
file = "anatomy_xypts.csv"
yframe = [1, 2, 3]
front_left = 4
front_right = 5
rear = 6

[center_of_mass]
file = "com_xypts.csv"
yframe = [1, 2, 3]
hangs = [{ frames = [1, 5], hang_from = 1 }, { frames = [6, 10], hang_from = 2 }]
"""


def _body_trial(folder, n_frames: int = 30, extra: str = ""):
    """A DLT trial with a y-frame, an anatomy file (8 rows, 6 points) and two hangs (10 rows)."""
    _, L = write_dlt_trial(folder, n_frames=n_frames, extra_toml=BODY + extra)
    rng = np.random.default_rng(1)
    write_xypts(folder / "anatomy_xypts.csv", project_dlt(L, rng.uniform(-30, 30, (8, 6, 3))))
    write_xypts(folder / "com_xypts.csv", project_dlt(L, rng.uniform(-30, 30, (10, 3, 3))))
    return L


def _set_cell(path, row: int, col: int, value: str) -> None:
    """row: 1-based data row (file line row + 1); col: 0-based column."""
    lines = path.read_text().splitlines()
    cells = lines[row].split(",")
    cells[col] = value
    lines[row] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def _nan_rows(path, rows: range, cols: range | None = None) -> None:
    """Empty the cells of data rows ``rows`` (1-based), all columns or ``cols`` (0-based)."""
    lines = path.read_text().splitlines()
    for r in rows:
        cells = lines[r].split(",")
        for c in cols if cols is not None else range(len(cells)):
            cells[c] = "NaN"
        lines[r] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def _header_only(path) -> None:
    path.write_text(path.read_text().splitlines()[0] + "\n")


def _keep_rows(path, n: int) -> None:
    path.write_text("\n".join(path.read_text().splitlines()[: n + 1]) + "\n")


def _fails(trial, capsys, match: str) -> None:
    """validate raises TrialError matching ``match``; run exits 2 and writes nothing."""
    with pytest.raises(TrialError, match=match):
        validate_trial(load_trial(trial))
    capsys.readouterr()
    assert main(["validate", str(trial)]) == 2
    assert main(["run", str(trial), "--quiet"]) == 2
    assert re.search(match, capsys.readouterr().err)
    assert not (trial / "dfpipe").exists()


def test_the_good_trial_validates(tmp_path):
    _body_trial(tmp_path)
    notes = validate_trial(load_trial(tmp_path))
    assert "tracks: 6 points, 30 frames" in notes and "anatomy: 8 frames" in notes
    assert "centre of mass: 2 hangs in 10 rows" in notes


# --------------------------------------------------------------------------------------
# 1. a bad cell anywhere is found by validate, not partway through a run

NOT_A_NUMBER = r"{}: .*\b(row|line) {}\b.*not a number: 'abc'"


@pytest.mark.parametrize(
    ("name", "row"),
    [("tracks_xypts.csv", 12), ("anatomy_xypts.csv", 5), ("com_xypts.csv", 7)],
)
def test_bad_cell_in_tracks_anatomy_or_com(tmp_path, capsys, name, row):
    _body_trial(tmp_path)
    _set_cell(tmp_path / name, row, 3, "abc")
    _fails(tmp_path, capsys, NOT_A_NUMBER.format(re.escape(name), row + 1))


WAND = """[trial]
fps = 1000

[cameras]
names = ["cam1", "cam2", "cam3"]
image_size = [[1024, 1024], [1024, 1024], [1024, 1024]]

[calibration]
wand = "calibration/wand_xypts.csv"
wand_length = 20.0
axes = "calibration/axes_xypts.csv"
gravity = "calibration/plumb_xypts.csv"
background = "calibration/background_xypts.csv"
"""


def _wand_trial(folder):
    """A wand calibration trial (validation only: the files are random pixels)."""
    (folder / "calibration").mkdir(parents=True)
    (folder / "trial.toml").write_text(WAND)
    rng = np.random.default_rng(0)
    for name, shape in (
        ("wand", (40, 2)),
        ("axes", (4, 3)),
        ("plumb", (1, 4)),
        ("background", (6, 1)),
    ):
        write_xypts(
            folder / "calibration" / f"{name}_xypts.csv", rng.uniform(0, 1024, (*shape, 3, 2))
        )


@pytest.mark.parametrize("name", ["wand", "axes", "plumb", "background"])
def test_bad_cell_in_calibration_files(tmp_path, capsys, name):
    _wand_trial(tmp_path)
    validate_trial(load_trial(tmp_path))
    path = tmp_path / "calibration" / f"{name}_xypts.csv"
    _set_cell(path, 1, 2, "abc")
    _fails(tmp_path, capsys, NOT_A_NUMBER.format(re.escape(f"{name}_xypts.csv"), 2))


def test_bad_cell_in_control_file(tmp_path, capsys):
    write_dlt_trial(tmp_path)
    toml = tmp_path / "trial.toml"
    toml.write_text(toml.read_text().replace("dlt = ", 'control = "control.csv"\n# dlt = '))
    header = "X,Y,Z," + ",".join(f"cam{c}_{a}" for c in (1, 2, 3) for a in "XY")
    rows = np.random.default_rng(0).uniform(0, 100, (8, 9))
    (tmp_path / "control.csv").write_text(
        header + "\n" + "\n".join(",".join(f"{x:.3f}" for x in r) for r in rows) + "\n"
    )
    validate_trial(load_trial(tmp_path))
    _set_cell(tmp_path / "control.csv", 4, 5, "abc")
    _fails(tmp_path, capsys, NOT_A_NUMBER.format(r"control\.csv", 5))


def test_validate_reads_the_3d_files_in_full(tmp_path, capsys):
    (tmp_path / "trial.toml").write_text(
        '[trial]\nfps = 200\n\n[tracks]\nfile3d = "tracks_xyz.csv"\n\n'
        + BODY.replace('file = "', 'file3d = "').replace("_xypts", "_xyz")
    )
    rng = np.random.default_rng(0)
    write_xyz(tmp_path / "tracks_xyz.csv", rng.normal(size=(20, 6, 3)))
    write_xyz(tmp_path / "anatomy_xyz.csv", rng.normal(size=(8, 6, 3)))
    write_xyz(tmp_path / "com_xyz.csv", rng.normal(size=(10, 3, 3)))
    validate_trial(load_trial(tmp_path))
    _set_cell(tmp_path / "com_xyz.csv", 3, 1, "abc")
    _fails(tmp_path, capsys, NOT_A_NUMBER.format(r"com_xyz\.csv", 4))


# --------------------------------------------------------------------------------------
# 1. too few frames, and files whose rows never show the points they are read for


def test_minimum_frames_are_tied_to_the_smoother():
    assert MIN_BODY_FRAMES == window_samples(1e-9, 4000.0, 35.0) >= 7
    assert MIN_FRAMES == 2


def test_tracks_without_rows(tmp_path, capsys):
    write_dlt_trial(tmp_path)
    _header_only(tmp_path / "tracks_xypts.csv")
    _fails(tmp_path, capsys, r"tracks_xypts\.csv: no frames")


def test_one_frame_is_too_few_for_a_triangulation_trial(tmp_path, capsys):
    write_dlt_trial(tmp_path, n_frames=1)
    _fails(tmp_path, capsys, r"tracks_xypts\.csv: 1 frame, dfpipe needs at least 2")


def test_two_frames_triangulate(tmp_path):
    write_dlt_trial(tmp_path, n_frames=MIN_FRAMES)
    validate_trial(load_trial(tmp_path))
    assert main(["run", str(tmp_path), "--quiet"]) == 0


def test_body_needs_the_smallest_window_of_frames(tmp_path, capsys):
    _body_trial(tmp_path, n_frames=MIN_BODY_FRAMES - 1)
    _fails(
        tmp_path,
        capsys,
        rf"tracks_xypts\.csv: {MIN_BODY_FRAMES - 1} frames, the body stage needs at least "
        rf"{MIN_BODY_FRAMES}",
    )


def test_3d_tracks_without_rows(tmp_path, capsys):
    (tmp_path / "trial.toml").write_text('[trial]\nfps = 200\n[tracks]\nfile3d = "t.csv"\n')
    (tmp_path / "t.csv").write_text("pt1_X,pt1_Y,pt1_Z\n")
    _fails(tmp_path, capsys, r"t\.csv: no frames")


def test_anatomy_without_rows(tmp_path, capsys):
    _body_trial(tmp_path)
    _header_only(tmp_path / "anatomy_xypts.csv")
    _fails(tmp_path, capsys, r"anatomy_xypts\.csv: no frames")


def test_anatomy_point_missing_in_every_row(tmp_path, capsys):
    _body_trial(tmp_path)
    # front_left is point 4: columns 18–23 (2 per camera); two cameras lost → not triangulable
    _nan_rows(tmp_path / "anatomy_xypts.csv", range(1, 9), range(18, 22))
    _fails(
        tmp_path,
        capsys,
        r"anatomy_xypts\.csv: rows 1–8: \[anatomy\] front_left point 4 is missing "
        r"\(NaN, or seen by fewer than 2 cameras\) in every row",
    )


def test_anatomy_without_a_row_that_shows_every_point(tmp_path, capsys):
    _body_trial(tmp_path)
    # point 1 missing in rows 1–4, point 6 in rows 5–8: each is seen, never together
    _nan_rows(tmp_path / "anatomy_xypts.csv", range(1, 5), range(0, 6))
    _nan_rows(tmp_path / "anatomy_xypts.csv", range(5, 9), range(30, 36))
    _fails(tmp_path, capsys, r"anatomy_xypts\.csv: rows 1–8: no row shows points 1, 2, 3, 4, 5, 6")


def test_one_camera_less_still_validates(tmp_path):
    _body_trial(tmp_path)
    _nan_rows(tmp_path / "anatomy_xypts.csv", range(1, 9), range(18, 20))  # point 4, cam1
    validate_trial(load_trial(tmp_path))


def test_hang_rows_all_nan(tmp_path, capsys):
    _body_trial(tmp_path)
    _nan_rows(tmp_path / "com_xypts.csv", range(6, 11))  # the second hang, rows 6–10
    _fails(
        tmp_path,
        capsys,
        r"com_xypts\.csv: rows 6–10: \[center_of_mass\] yframe point 1 is missing .* in every "
        r"row; \[center_of_mass\] hangs\[1\] needs them",
    )


def test_hang_rows_beyond_the_file(tmp_path, capsys):
    _body_trial(tmp_path)
    _keep_rows(tmp_path / "com_xypts.csv", 8)
    _fails(
        tmp_path,
        capsys,
        r"trial\.toml: \[center_of_mass\] hangs\[1\] frames: rows 6–10 requested, "
        r"com_xypts\.csv has 8",
    )


def test_axes_point_never_seen(tmp_path, capsys):
    _wand_trial(tmp_path)
    _nan_rows(tmp_path / "calibration" / "axes_xypts.csv", range(1, 5), range(6, 12))
    _fails(
        tmp_path,
        capsys,
        r"axes_xypts\.csv: rows 1–4: \[calibration\] axes \+x point 2 is missing",
    )


@pytest.mark.parametrize("name", ["wand", "plumb"])
def test_calibration_file_without_rows(tmp_path, capsys, name):
    _wand_trial(tmp_path)
    _header_only(tmp_path / "calibration" / f"{name}_xypts.csv")
    _fails(tmp_path, capsys, rf"{name}_xypts\.csv: no frames")


# --------------------------------------------------------------------------------------
# 9. a smoothing window longer than the trial is a note (the smoother clamps it)


def test_long_window_is_a_note(tmp_path):
    _body_trial(
        tmp_path,
        extra="[wings.LF]\nspan = [4, 5]\n[smoothing]\nbody_window = 0.5\nwing_window = 2.0\n",
    )
    toml = tmp_path / "trial.toml"
    toml.write_text(toml.read_text().replace("fps = 1000\n", "fps = 1000\nwingbeat_hz = 50\n"))
    notes = validate_trial(load_trial(tmp_path))
    # 2 wingbeats at 1000 fps and 50 Hz: 41 samples > 30 frames; 0.5 wingbeats: 11 ≤ 30
    long = [n for n in notes if "longer than" in n]
    assert long == [
        "note: [smoothing] wing_window = 2 wingbeats is 41 samples (1000 fps, 50 Hz), longer "
        "than the trial's 30 frames: each fit spans the whole trial (29 samples)"
    ]


def test_run_prints_the_notes_of_validation(tmp_path, capsys):
    from dfpipe.pipeline.cli import main

    _body_trial(tmp_path, extra="[wings.LF]\nspan = [4, 5]\n[smoothing]\nwing_window = 2.0\n")
    toml = tmp_path / "trial.toml"
    toml.write_text(toml.read_text().replace("fps = 1000\n", "fps = 1000\nwingbeat_hz = 50\n"))
    main(["run", str(tmp_path), "--stages", "triangulation"])
    err = capsys.readouterr().err
    assert "note: [smoothing] wing_window = 2 wingbeats is 41 samples" in err
    assert "tracks:" not in err  # the inventory is validate's, not run's


# --------------------------------------------------------------------------------------
# 10. calibration data that cannot give a camera: refused by validate, as run would


def _control_trial(folder, X, uv, distortion: str = "none"):
    """A control-point trial (validation only) from X (N, 3) and uv (N, 3, 2), NaN unseen."""
    write_dlt_trial(folder)
    toml = folder / "trial.toml"
    toml.write_text(
        toml.read_text().replace(
            "dlt = ", f'control = "control.csv"\ndistortion = "{distortion}"\n# dlt = '
        )
    )
    header = "X,Y,Z," + ",".join(f"cam{c}_{a}" for c in (1, 2, 3) for a in "XY")
    rows = np.concatenate([X, uv.reshape(len(X), 6)], axis=1)
    (folder / "control.csv").write_text(
        header + "\n" + "\n".join(",".join(f"{x:.6g}" for x in r) for r in rows) + "\n"
    )


def _control_points(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 100, (n, 3)), rng.uniform(0, 1024, (n, 3, 2))


@pytest.mark.parametrize(("distortion", "n_min"), [("none", 6), ("radial2", 8)])
def test_too_few_control_points(tmp_path, capsys, distortion, n_min):
    # calibrate_control's minimum: one equation more than the model's 11 or 15 parameters
    _control_trial(tmp_path, *_control_points(n_min), distortion=distortion)
    validate_trial(load_trial(tmp_path))
    _control_trial(tmp_path, *_control_points(n_min - 1), distortion=distortion)
    _fails(
        tmp_path,
        capsys,
        rf"control\.csv: camera cam1 \(cam1_X/Y\): sees {n_min - 1} control points; "
        rf"distortion='{distortion}' needs at least {n_min}",
    )


def test_a_control_point_counts_for_the_cameras_that_see_it(tmp_path, capsys):
    X, uv = _control_points(8)
    uv[:3, 1] = np.nan  # cam2 sees 5 of the 8
    _control_trial(tmp_path, X, uv)
    _fails(tmp_path, capsys, r"control\.csv: camera cam2 \(cam2_X/Y\): sees 5 control points")


def test_a_camera_that_sees_no_control_point(tmp_path, capsys):
    X, uv = _control_points(20)
    uv[:, 2] = np.nan
    _control_trial(tmp_path, X, uv)
    _fails(
        tmp_path,
        capsys,
        r"control\.csv: camera cam3 \(cam3_X/Y\): sees no control point \(its cells are all "
        r"empty or NaN\)",
    )


@pytest.mark.parametrize(
    ("depth", "kind"),
    [
        (0.0, "coplanar"),  # a flat target: the audit's case
        (0.01, "coplanar"),  # 1e-4 of the width: calibrate_control's 1e-6 test lets it by
        (None, "collinear"),
    ],
)
def test_coplanar_control_points(tmp_path, capsys, depth, kind):
    X, uv = _control_points(30)
    if depth is None:
        X[:, 1] = X[:, 2] = X[:, 0]
    else:
        X[:, 2] = np.random.default_rng(1).uniform(0, depth, len(X))
    _control_trial(tmp_path, X, uv)
    _fails(
        tmp_path,
        capsys,
        rf"control\.csv: camera cam1 \(cam1_X/Y\): the 30 control points it sees are \(nearly\) "
        rf"{kind}: RMS extents .* mm along their principal axes; an 11-parameter DLT needs "
        r"points spanning a volume",
    )


@pytest.mark.parametrize("scale", [1.0, 1e-3, 1e3])
def test_the_coplanarity_test_is_relative(tmp_path, capsys, scale):
    # the same points in any unit get the same decision: a ratio of principal extents
    X, uv = _control_points(30)
    X[:, 2] = 50.0 + 0.2 * X[:, 2]  # 20 mm deep over 100 mm: a volume
    _control_trial(tmp_path, X * scale, uv)
    validate_trial(load_trial(tmp_path))
    X[:, 2] = 50.0 + 1e-4 * X[:, 2]  # 10 µm deep: nearly flat
    _control_trial(tmp_path, X * scale, uv)
    _fails(tmp_path, capsys, r"control\.csv: camera cam1 .* \(nearly\) coplanar")


def _wand(tmp_path):
    return tmp_path / "calibration" / "wand_xypts.csv"


def test_wand_with_too_few_usable_frames(tmp_path, capsys):
    from dfpipe.calibration.wand import WandOptions

    need = WandOptions().min_pair_frames  # calibrate_wand's minimum, not a copy
    only_cam1 = [*range(2, 6), *range(8, 12)]  # each end then seen by cam1 alone
    _wand_trial(tmp_path)
    _nan_rows(_wand(tmp_path), range(need + 1, 41), only_cam1)
    validate_trial(load_trial(tmp_path))  # rows 1…need: just enough
    _nan_rows(_wand(tmp_path), range(need, need + 1), only_cam1)
    _fails(
        tmp_path,
        capsys,
        rf"wand_xypts\.csv: rows 1–40: {need - 1} of 40 wand frames \(rows\) have each end seen by "
        rf"2 or more cameras; a wand calibration needs at least {need}",
    )


@pytest.mark.parametrize("keep", [None, range(0, 2)], ids=["all NaN", "cam1 only"])
def test_wand_never_seen_by_two_cameras(tmp_path, capsys, keep):
    _wand_trial(tmp_path)
    cols = [c for c in range(12) if keep is None or c % 6 not in keep]
    _nan_rows(_wand(tmp_path), range(1, 41), cols)
    _fails(
        tmp_path, capsys, r"wand_xypts\.csv: rows 1–40: 0 of 40 wand frames \(rows\) have each end"
    )


def test_a_camera_that_never_sees_the_wand_with_another(tmp_path, capsys):
    _wand_trial(tmp_path)
    # cam3 (columns 4, 5 and 10, 11) sees the wand only in rows 21–40, where no other does
    _nan_rows(_wand(tmp_path), range(1, 21), [4, 5, 10, 11])
    _nan_rows(_wand(tmp_path), range(21, 41), [0, 1, 2, 3, 6, 7, 8, 9])
    _fails(
        tmp_path,
        capsys,
        r"wand_xypts\.csv: rows 1–40: camera cam3: no wand end seen in a frame where another "
        r"camera also sees it",
    )


def test_no_camera_pair_sees_both_wand_ends_together(tmp_path, capsys):
    _wand_trial(tmp_path)
    # end 1 seen by cam1 and cam2, end 2 by cam2 and cam3: every row usable, but only cam2
    # ever sees both ends, so no pair gives a relative pose
    _nan_rows(_wand(tmp_path), range(1, 41), [4, 5, 6, 7])
    _fails(
        tmp_path,
        capsys,
        r"wand_xypts\.csv: rows 1–40: no camera pair sees both wand ends together in 8 or more "
        r"frames \(best: cam1 and cam2 in 0\)",
    )
