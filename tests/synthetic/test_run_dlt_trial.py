"""`dfpipe run` end to end on a small DLT trial: outputs, metadata, reuse, atomicity, errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline import io
from dfpipe.pipeline.cli import main
from tests.conftest import write_dlt_trial


@pytest.mark.parametrize("origin", ["top-left", "bottom-left"])
def test_points3d_recover_truth(tmp_path, origin):
    X, _ = write_dlt_trial(tmp_path, origin=origin, n_frames=12, n_points=4)
    assert main(["run", str(tmp_path), "--quiet"]) == 0
    out = tmp_path / "dfpipe"
    pts = pd.read_parquet(out / "points3d.parquet")
    assert list(pts.columns[:10]) == [
        "trial",
        "frame",
        "time_s",
        "point",
        "name",
        "x",
        "y",
        "z",
        "residual_px",
        "n_cams",
    ]
    assert len(pts) == 12 * 4
    assert pts["frame"].iloc[0] == 1 and pts["time_s"].iloc[4] == pytest.approx(1e-3)
    got = pts[["x", "y", "z"]].to_numpy().reshape(12, 4, 3)
    np.testing.assert_allclose(got, X, atol=1e-8)
    assert (pts["n_cams"] == 3).all() and pts["residual_px"].max() < 1e-6
    meta = io.read_metadata(out / "points3d.parquet")
    assert meta["stage"] == "triangulation" and meta["units"]["x"] == "mm"
    assert meta["params"]["outlier_px"] == "auto"
    cal = pd.read_parquet(out / "calibration.parquet")
    assert list(cal["camera"]) == ["cam1", "cam2", "cam3"]
    assert cal["reproj_rms_px"].max() < 1e-6 and (cal["n_points"] == 48).all()


def _status(manifest) -> list[str]:
    """Statuses of the calibration and triangulation stages."""
    by_name = {s["name"]: s["status"] for s in manifest["stages"]}
    return [by_name["calibration"], by_name["triangulation"]]


def test_rerun_reuses_and_changes_rerun(tmp_path):
    write_dlt_trial(tmp_path, noise_px=0.3)
    assert main(["run", str(tmp_path), "--quiet"]) == 0
    man = json.loads((tmp_path / "dfpipe" / "manifest.json").read_text())
    # No y-frame and no wings: the kinematics stages are skipped with a reason.
    assert _status(man) == ["run", "run"]
    assert all(s["status"] == "skipped" and s["reason"] for s in man["stages"][2:])
    assert man["stages"][1]["inputs"]["tracks_xypts.csv"] == io.file_sha256(
        tmp_path / "tracks_xypts.csv"
    )
    assert "numpy" in man["versions"] and man["stages"][0]["seconds"] >= 0

    assert main(["run", str(tmp_path), "--quiet"]) == 0
    man = json.loads((tmp_path / "dfpipe" / "manifest.json").read_text())
    assert _status(man) == ["reused", "reused"]

    # A changed parameter reruns the stage it affects, and only that one.
    toml = tmp_path / "trial.toml"
    toml.write_text(toml.read_text() + "\n[triangulation]\noutlier_px = 5.0\n")
    assert main(["run", str(tmp_path), "--quiet"]) == 0
    man = json.loads((tmp_path / "dfpipe" / "manifest.json").read_text())
    assert _status(man) == ["reused", "run"]

    # A damaged output is noticed and rebuilt; --force reruns everything requested.
    (tmp_path / "dfpipe" / "points3d.parquet").write_bytes(b"garbage")
    assert main(["run", str(tmp_path), "--quiet"]) == 0
    assert len(pd.read_parquet(tmp_path / "dfpipe" / "points3d.parquet")) == 30 * 6
    before = json.loads((tmp_path / "dfpipe" / "manifest.json").read_text())["stages"][1]
    assert main(["run", str(tmp_path), "--quiet", "--force", "--stages", "calibration"]) == 0
    man = json.loads((tmp_path / "dfpipe" / "manifest.json").read_text())
    # Only calibration was in the plan; triangulation keeps its record from the last run.
    assert man["stages"][0]["status"] == "run" and man["stages"][1] == before
    # No temporary files are left behind.
    assert not [p for p in (tmp_path / "dfpipe").iterdir() if p.name.startswith(".")]


def test_unknown_stage_suggests(tmp_path, capsys):
    write_dlt_trial(tmp_path)
    assert main(["run", str(tmp_path), "--stages", "triangulaton"]) == 2
    assert "did you mean 'triangulation'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        (
            lambda t: t.joinpath("trial.toml").write_text(
                t.joinpath("trial.toml").read_text().replace("fps = 1000\n", "")
            ),
            r"trial\.toml: \[trial\] fps: required key is missing",
        ),
        (
            lambda t: t.joinpath("tracks_xypts.csv").write_text(
                "pt1_cam1_X,pt1_cam1_Y,pt1_cam2_X,pt1_cam2_Y\n1,2,3,4\n"
            ),
            r"tracks_xypts\.csv: header: 4 columns for 1 points and 3 cameras; expected 6",
        ),
        (
            lambda t: t.joinpath("trial.toml").write_text(
                t.joinpath("trial.toml").read_text().replace('"tracks_xypts.csv"', '"../x.csv"')
            ),
            r"\[tracks\] file: path '\.\./x\.csv' leaves the trial folder",
        ),
        (
            lambda t: t.joinpath("calibration", "dlt_coefs.csv").write_text("1,2\n3,4\n"),
            r"dlt_coefs\.csv: expected 11 rows",
        ),
    ],
)
def test_bad_input_exits_nonzero_without_output(tmp_path, capsys, damage, match):
    write_dlt_trial(tmp_path)
    damage(tmp_path)
    assert main(["run", str(tmp_path)]) == 2
    import re

    assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "dfpipe").exists()


def test_console_script_subprocess(tmp_path):
    write_dlt_trial(tmp_path)
    res = subprocess.run(
        [sys.executable, "-m", "dfpipe.pipeline.cli", "validate", str(tmp_path)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    assert "trial folder is valid" in res.stdout and "6 points" in res.stdout


def _warnings(trial) -> list[str]:
    return json.loads((trial / "dfpipe" / "manifest.json").read_text())["warnings"]


def test_warns_when_points_fit_the_other_origin(tmp_path):
    write_dlt_trial(tmp_path, origin="bottom-left", noise_px=0.2)
    # The tracks were saved top-left (DLTdv 8) while the trial says bottom-left (DLTdv 5).
    from dfpipe.pipeline.pointfiles import read_xypts, write_xypts

    uv = read_xypts(tmp_path / "tracks_xypts.csv", 3).data
    uv[..., 1] = 1024 - uv[..., 1]
    write_xypts(tmp_path / "tracks_xypts.csv", uv)
    assert main(["run", str(tmp_path), "--quiet"]) == 0
    assert any("markedly better with a top-left pixel origin" in w for w in _warnings(tmp_path))


def test_warns_on_left_handed_dlt(tmp_path):
    from dfpipe.pipeline.pointfiles import read_dlt, write_dlt

    write_dlt_trial(tmp_path)
    assert main(["run", str(tmp_path), "--quiet"]) == 0
    assert not any("left-handed" in w for w in _warnings(tmp_path))
    L = read_dlt(tmp_path / "calibration" / "dlt_coefs.csv", 3)
    L[:, [0, 4, 8]] *= -1  # the same cameras in a lab frame with x mirrored
    write_dlt(tmp_path / "calibration" / "dlt_coefs.csv", L)
    assert main(["run", str(tmp_path), "--quiet"]) == 0
    assert any("left-handed lab frame" in w for w in _warnings(tmp_path))


@pytest.mark.parametrize("origin", ["top-left", "bottom-left"])
def test_export_dlt_round_trips_the_calibration(tmp_path, origin):
    from dfpipe.pipeline.pointfiles import read_dlt

    _, L = write_dlt_trial(tmp_path / "t", origin=origin)
    assert main(["run", str(tmp_path / "t"), "--quiet"]) == 0
    out = tmp_path / "coefs.csv"
    assert main(["export-dlt", str(tmp_path / "t"), str(out)]) == 0
    # the given coefficients, in the trial's pixel origin and camera order, at full precision
    np.testing.assert_array_equal(
        read_dlt(out, 3), read_dlt(tmp_path / "t" / "calibration" / "dlt_coefs.csv", 3)
    )
    np.testing.assert_allclose(read_dlt(out, 3), L, rtol=1e-15)


def test_export_dlt_needs_a_calibration(tmp_path, capsys):
    write_dlt_trial(tmp_path)
    assert main(["export-dlt", str(tmp_path), str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert "calibration.parquet" in err and "run `dfpipe run`" in err
    assert not (tmp_path / "x.csv").exists()


def test_calibration_alone_writes_calibration_parquet_only(tmp_path):
    # trial-format.md: "A trial may also be a calibration alone (no [tracks]): dfpipe run
    # then writes calibration.parquet only" (and the run's manifest).
    write_dlt_trial(tmp_path)
    toml = tmp_path / "trial.toml"
    toml.write_text(toml.read_text().split("[tracks]")[0])
    (tmp_path / "tracks_xypts.csv").unlink()
    assert main(["run", str(tmp_path), "--quiet"]) == 0
    assert sorted(p.name for p in (tmp_path / "dfpipe").iterdir()) == [
        "calibration.parquet",
        "manifest.json",
    ]
    cal = pd.read_parquet(tmp_path / "dfpipe" / "calibration.parquet")
    assert list(cal.columns[:15]) == ["trial", "camera", *[f"L{i}" for i in range(1, 12)],
                                      "reproj_rms_px", "n_points"]  # fmt: skip


def test_export_dlt_refuses_stale_or_missing_calibrations(tmp_path, capsys):
    write_dlt_trial(tmp_path / "t")
    t = tmp_path / "t"
    assert main(["run", str(t), "--quiet"]) == 0
    assert main(["export-dlt", str(t), str(tmp_path)]) == 2  # a folder, not a file
    assert "is a folder" in capsys.readouterr().err
    toml = t / "trial.toml"
    toml.write_text(toml.read_text().replace('origin = "top-left"', 'origin = "bottom-left"'))
    assert main(["export-dlt", str(t), str(tmp_path / "c.csv")]) == 2  # not rerun since
    assert "other trial.toml settings" in capsys.readouterr().err
    assert not (tmp_path / "c.csv").exists()


def test_run_rejects_an_empty_stage_list_and_an_out_that_is_a_file(tmp_path, capsys):
    write_dlt_trial(tmp_path / "t")
    assert main(["run", str(tmp_path / "t"), "--stages", ","]) == 2
    assert "no stage named" in capsys.readouterr().err
    (tmp_path / "f").write_text("x")
    assert main(["run", str(tmp_path / "t"), "--out", str(tmp_path / "f")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
