"""Audit defects of the inputs (issue 10): numbers that pass the checks but break a stage or
give useless output (3, 4), degenerate geometry (5), the wrong camera dropped (6), size
limits and quadratic headers (7), hostile paths and names (12). Each case must end in a
one-line message naming the key or file (exit 2), and the previous outputs stay."""

from __future__ import annotations

import os
import re
import shutil
import threading
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline.cli import main
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.errors import TrialError
from dfpipe.pipeline.pointfiles import read_dlt, read_xypts, read_xypts_header, write_dlt
from dfpipe.pipeline.synth import make_trial, write_trial
from tests.conftest import set_toml_key, write_dlt_trial


def _folder(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir())} if out.exists() else {}


def _fails(trial: Path, capsys, *needles: str) -> str:
    """`dfpipe run` exits 2 with one line naming every needle, and no traceback."""
    out = trial / "dfpipe"
    before = _folder(out)
    assert main(["run", str(trial), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, (n, err)
    assert _folder(out) == before  # the previous run's outputs, untouched
    return err


@pytest.fixture
def dlt(tmp_path, capsys) -> Path:
    """A small DLT trial with a complete earlier run."""
    trial = tmp_path / "t"
    write_dlt_trial(trial)
    assert main(["run", str(trial), "--quiet"]) == 0
    capsys.readouterr()
    return trial


@pytest.fixture(scope="module")
def synth_inputs(tmp_path_factory) -> Path:
    """The small-arena synthetic trial (40 frames): its wand, anatomy and hang files."""
    folder = tmp_path_factory.mktemp("synth") / "s"
    trial, _ = write_trial(make_trial(preset="small-arena", seed=1, n_frames=40), folder)
    return trial


@pytest.fixture
def synth(synth_inputs, tmp_path) -> Path:
    trial = tmp_path / "s"
    shutil.copytree(synth_inputs, trial)
    return trial


# --- defects 3, 4: numbers ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("section", "key", "value", "needle"),
    [
        ("trial", "fps", "inf", "must be a finite number"),
        ("trial", "fps", "1e-300", "must be within 1–1e+07 fps"),
        ("trial", "fps", "1e300", "must be within"),
        ("trial", "fps", "nan", "must be a finite number"),
        ("trial", "wingbeat_hz", "inf", "must be a finite number"),
        ("trial", "wingbeat_hz", "900", "above half the frame rate"),
        ("trial", "first_frame", str(2**63 - 1), "must be ≤"),
        ("trial", "first_frame", str(-(2**63)), "must be ≥"),
        ("smoothing", "body_window", "inf", "must be a finite number"),
        ("smoothing", "wing_window", "1e300", "must be within"),
        ("triangulation", "outlier_px", "inf", "must be a finite number"),
        ("triangulation", "outlier_px", "-1", "must be within"),
    ],
)
def test_defect4_absurd_numbers_are_named(dlt, capsys, section, key, value, needle):
    set_toml_key(dlt / "trial.toml", section, key, value)
    _fails(dlt, capsys, "trial.toml", f"[{section}] {key}", needle)


def test_defect4_com_in_yframe_must_be_finite_and_near(tmp_path):
    write_dlt_trial(tmp_path, extra_toml="[center_of_mass]\ncom_in_yframe = [inf, 0, 0]\n")
    with pytest.raises(TrialError, match=r"\[center_of_mass\] com_in_yframe: must be a finite"):
        load_trial(tmp_path)
    toml = tmp_path / "trial.toml"
    toml.write_text(toml.read_text().replace("[inf, 0, 0]", "[0, 2000, 0]"))
    with pytest.raises(TrialError, match="com_in_yframe: must be within -1000–1000 mm"):
        load_trial(tmp_path)


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("wand_length", "inf", "[calibration] wand_length: must be a finite number"),
        ("wand_length", "1e-9", "[calibration] wand_length: must be within 1–10000 mm"),
        ("focal_px", "inf", "[calibration] focal_px: must be a finite number"),
        ("focal_px", "[1000, 1000, 1e300]", "[calibration] focal_px: must be within"),
    ],
)
def test_defect3_wand_numbers_fail_before_any_stage(synth, capsys, key, value, needle):
    set_toml_key(synth / "trial.toml", "calibration", key, value)
    _fails(synth, capsys, "trial.toml", needle)


def test_defect3_an_absurd_image_size_is_named(synth, capsys):
    set_toml_key(
        synth / "trial.toml", "cameras", "image_size", "[[1024, 1024], [1e15, 1024], [1024, 1024]]"
    )
    _fails(synth, capsys, "[cameras] image_size", "camera cam2: sides must be within 1–100000 px")


# --- defects 3, 5: geometry -----------------------------------------------------------------


def test_defect5_identical_dlt_columns_are_refused(dlt, capsys):
    path = dlt / "calibration" / "dlt_coefs.csv"
    L = read_dlt(path)
    write_dlt(path, np.stack([L[0], L[0], L[0]]))
    _fails(dlt, capsys, "dlt_coefs.csv", "columns 1 and 2 (cameras cam1, cam2)", "identical")


def test_defect3_an_all_zero_dlt_column_is_refused(dlt, capsys):
    path = dlt / "calibration" / "dlt_coefs.csv"
    L = read_dlt(path)
    L[1] = 0.0
    write_dlt(path, L)
    _fails(dlt, capsys, "dlt_coefs.csv", "column 2 (camera cam2)", "describe no camera")


def test_defect5_cameras_at_one_centre_are_refused(dlt, capsys):
    """Different coefficients, one centre: rotated cameras at the same place."""
    from dfpipe.calibration.dlt import decompose, from_krt

    path = dlt / "calibration" / "dlt_coefs.csv"
    L = read_dlt(path)
    K, R, t = decompose(L[0])
    centre = -R.T @ t
    Ls = [L[0]]
    for ang in (0.2, -0.3):
        c, s = np.cos(ang), np.sin(ang)
        R2 = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R
        Ls.append(from_krt(K, R2, -R2 @ centre))
    write_dlt(path, np.stack(Ls))
    _fails(dlt, capsys, "dlt_coefs.csv", "same centre")


def test_defect5_a_wand_that_never_moves_is_refused(synth, capsys):
    path = synth / "calibration" / "wand_xypts.csv"
    df = pd.read_csv(path)
    row = df.dropna().iloc[0].to_numpy()
    rng = np.random.default_rng(0)
    still = row + rng.normal(0, 0.3, (len(df), len(row)))
    pd.DataFrame(still, columns=df.columns).to_csv(path, index=False)
    _fails(synth, capsys, "wand_xypts.csv", "the wand hardly moves")


def test_defect3_collinear_anatomy_points_are_a_trial_error(tmp_path, capsys):
    """FL, FR, R on one line: the body stage names the anatomy file; earlier outputs stay."""
    from dfpipe.pipeline.body import landmarks_spread

    assert landmarks_spread([0, 1, 0], [0, -1, 0], [0, 3, 0]) == 0.0
    assert landmarks_spread([0, 1, 0], [0, -1, 0], [-4, 0, 0]) > 0.5
    trial, _ = write_trial(make_trial(preset="large-arena", seed=0, n_frames=60), tmp_path / "l")
    assert main(["run", str(trial), "--quiet"]) == 0
    capsys.readouterr()
    cfg = load_trial(trial)
    an = cfg.anatomy
    df = pd.read_csv(an.file)
    for ax in "XYZ":  # the rear point on the line through the front points
        fl, fr = df[f"pt{an.front_left}_{ax}"], df[f"pt{an.front_right}_{ax}"]
        df[f"pt{an.rear}_{ax}"] = 3 * fl - 2 * fr
    df.to_csv(an.file, index=False, na_rep="NaN")
    _fails(trial, capsys, an.file.name, "[anatomy] front_left, front_right, rear", "one line")


def test_points_far_outside_the_image_are_named(dlt, capsys):
    path = dlt / "tracks_xypts.csv"
    df = pd.read_csv(path)
    df.loc[4, "pt2_cam3_Y"] = 1e7
    df.to_csv(path, index=False, na_rep="NaN")
    _fails(dlt, capsys, "tracks_xypts.csv", "row 5 (line 6), point 2, camera cam3 Y", "1e+07")


def test_defect6_a_1e7_px_cell_drops_that_camera(tmp_path):
    """Without image_size the cell is a legal value: the outlier rule must drop its camera,
    not a good one, and the point stays at its true place."""
    X, _ = write_dlt_trial(tmp_path, n_frames=10, noise_px=0.2, seed=3)
    toml = tmp_path / "trial.toml"
    toml.write_text(re.sub(r"image_size = .*\n", "", toml.read_text()))
    path = tmp_path / "tracks_xypts.csv"
    df = pd.read_csv(path)
    df.loc[4, "pt2_cam1_X"] = 1e7
    df.to_csv(path, index=False, na_rep="NaN")
    assert main(["run", str(tmp_path), "--quiet"]) == 0
    pts = pd.read_parquet(tmp_path / "dfpipe" / "points3d.parquet")
    row = pts[(pts["frame"] == 5) & (pts["point"] == 2)].iloc[0]
    assert row["dropped_cam"] == "cam1" and row["n_cams"] == 2
    err = np.linalg.norm(row[["x", "y", "z"]].to_numpy(float) - X[4, 1])
    assert err < 0.5  # mm; 0.2 px of noise at ≈ 0.2 mm/px from two cameras
    assert 0 < row["residual_px"] < 2


# --- defect 7: sizes ----------------------------------------------------------------------


def test_defect7_an_input_over_the_size_limit_is_refused_unread(dlt, capsys, monkeypatch):
    size = (dlt / "tracks_xypts.csv").stat().st_size
    monkeypatch.setenv("DFPIPE_MAX_INPUT_MB", str(size / 2 / (1 << 20)))
    _fails(dlt, capsys, "tracks_xypts.csv", "larger than dfpipe reads", "DFPIPE_MAX_INPUT_MB")


def test_defect7_headers_are_parsed_in_linear_time(tmp_path):
    """60,000 columns parse (the quadratic reader took 19.7 s); 10 million are refused
    before they are split (the quadratic reader never ended)."""
    cols = [f"pt{p}_cam{c}_{a}" for p in range(1, 10_001) for c in (1, 2, 3) for a in "XY"]
    path = tmp_path / "wide.csv"
    path.write_text(",".join(cols) + "\n" + ",".join(["1.5"] * len(cols)) + "\n")
    done = threading.Event()
    names: list = []

    def parse():
        names.extend(read_xypts_header(path, 3))
        done.set()

    threading.Thread(target=parse, daemon=True).start()
    assert done.wait(60), "60,000 columns took over a minute"
    assert len(names) == 10_000 and names[-1] == "pt10000"
    huge = tmp_path / "huge.csv"
    huge.write_text(",".join(["pt1_cam1_X"] * 10**6) + "\n")
    with pytest.raises(TrialError, match="more than 100000 columns"):
        read_xypts(huge, 3)


# --- defect 12: hostile paths and names -----------------------------------------------------


def test_defect12_a_nul_in_a_path_is_an_error(dlt, capsys):
    assert main(["run", str(dlt) + "\0x"]) == 2
    assert "NUL byte" in capsys.readouterr().err
    assert main(["run", str(dlt), "--out", "a\0b"]) == 2
    assert "--out" in capsys.readouterr().err
    toml = dlt / "trial.toml"
    toml.write_text(toml.read_text().replace('file = "tracks_xypts.csv"', 'file = "tr\\u0000"'))
    _fails(dlt, capsys, "[tracks] file", "NUL byte")


def test_defect12_dfpipe_being_a_file_is_an_error(tmp_path, capsys):
    write_dlt_trial(tmp_path)
    (tmp_path / "dfpipe").write_text("mine")
    assert main(["run", str(tmp_path)]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert (tmp_path / "dfpipe").read_text() == "mine"


def test_defect12_a_fifo_input_is_refused_unopened(dlt, capsys):
    path = dlt / "tracks_xypts.csv"
    path.unlink()
    os.mkfifo(path)  # opening it for reading would block until a writer comes
    _fails(dlt, capsys, "tracks_xypts.csv", "is a FIFO")
    os.unlink(path)
    os.mkfifo(path)
    assert main(["validate", str(dlt)]) == 2
    (dlt / "trial.toml").unlink()
    os.mkfifo(dlt / "trial.toml")
    assert main(["validate", str(dlt)]) == 2
    assert "is a FIFO" in capsys.readouterr().err


def test_defect12_escape_sequences_are_printed_escaped(tmp_path, capsys):
    write_dlt_trial(tmp_path / "t\x1b[2Jx")
    assert main(["run", str(tmp_path / "t\x1b[2Jx"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "t\\x1b[2Jx" in out
    toml = tmp_path / "t\x1b[2Jx" / "trial.toml"
    toml.write_text(toml.read_text().replace("[trial]\n", '[trial]\nname = "a\\u001b[31m"\n'))
    assert main(["validate", str(toml)]) == 2
    err = capsys.readouterr().err
    assert "\x1b" not in err and "[trial] name: must be printable" in err


def test_defect12_an_empty_file_key_is_named(dlt, capsys):
    toml = dlt / "trial.toml"
    toml.write_text(toml.read_text().replace('file = "tracks_xypts.csv"', 'file = ""'))
    _fails(dlt, capsys, "[tracks] file", "empty string")
    toml.write_text(toml.read_text().replace('file = ""', 'file = "calibration"'))
    _fails(dlt, capsys, "[tracks] file", "is a folder")


# --- the CLI's mapping --------------------------------------------------------------------


def test_cli_prints_a_traceback_only_with_debug(dlt, capsys, monkeypatch):
    import dfpipe.pipeline.runner as runner

    def bug(*a, **k):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(runner, "_transaction", bug)
    assert main(["run", str(dlt)]) == 1
    err = capsys.readouterr().err
    assert "internal error" in err and "ZeroDivisionError" in err and "Traceback" not in err
    assert main(["run", str(dlt), "--debug"]) == 1
    assert "Traceback" in capsys.readouterr().err
    monkeypatch.setenv("DFPIPE_DEBUG", "1")
    assert main(["run", str(dlt)]) == 1
    assert "Traceback" in capsys.readouterr().err


def test_cli_maps_keyboard_interrupt_to_130(dlt, capsys, monkeypatch):
    import dfpipe.pipeline.runner as runner

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "_transaction", interrupted)
    assert main(["run", str(dlt)]) == 130
    assert "interrupted" in capsys.readouterr().err
