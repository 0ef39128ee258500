"""`dfpipe init` on folders of DLTdv, Argus and DeepLabCut exports: a trial.toml that
`dfpipe run` accepts as it is, giving the 3D points of the flight."""

from __future__ import annotations

import tomllib

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline.cli import main
from tests.synthetic.formats_writers import (
    flip_dlt,
    make_flight,
    to_top,
    write_argus,
    write_dlc,
    write_dlt,
    write_dltdv_csv,
    write_dltdv_tsv,
)


@pytest.fixture(scope="module")
def flight():
    return make_flight()


def _init_and_run(folder, capsys, *extra) -> tuple[dict, str, np.ndarray]:
    assert main(["init", str(folder), *extra]) == 0
    out = capsys.readouterr().out
    doc = tomllib.loads((folder / "trial.toml").read_text())
    assert main(["run", str(folder), "--quiet"]) == 0
    pts = pd.read_parquet(folder / "dfpipe" / "points3d.parquet")
    xyz = pts[["x", "y", "z"]].to_numpy().reshape(pts["frame"].nunique(), -1, 3)
    return doc, out, xyz


def _close(got, truth):
    ok = np.isfinite(got).all(axis=-1)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(got[ok], truth[ok], atol=1e-6)  # noise-free, true cameras


def test_dltdv_folder(flight, tmp_path, capsys):
    names, L, uv, xyz = flight
    (tmp_path / "calibration").mkdir()
    write_dltdv_csv(tmp_path / "flight07_xypts.csv", uv, names)
    write_dlt(tmp_path / "calibration" / "cal01_dltCoefs.csv", L)
    write_dltdv_csv(tmp_path / "calibration" / "wand_xypts.csv", uv[:, :2])  # not the tracks
    doc, out, got = _init_and_run(tmp_path, capsys, "--fps", "4000")
    assert doc["tracks"] == {"format": "dltdv", "file": "flight07_xypts.csv"}
    assert doc["calibration"] == {"dlt": "calibration/cal01_dltCoefs.csv"}
    assert doc["cameras"]["names"] == ["cam1", "cam2", "cam3"] and doc["trial"]["fps"] == 4000
    # dfpipe's own point names carry their roles
    assert doc["markers"]["yframe"] == [1, 2, 3] and doc["wings"]["LF"]["inner"] == [4, 5, 6]
    _close(got, xyz)
    assert "to do: set [trial] fps" not in out


def test_argus_folder_without_roles_says_how_to_add_them(flight, tmp_path, capsys):
    names, L, uv, xyz = flight
    write_argus(tmp_path / "trial-xypts.csv", uv, [f"t{p + 1:02d}" for p in range(len(names))])
    write_dlt(tmp_path / "trial-dlt-coefficients.csv", L)
    doc, out, got = _init_and_run(tmp_path, capsys)
    assert doc["tracks"]["format"] == "argus" and doc["cameras"]["origin"] == "bottom-left"
    assert "markers" not in doc
    assert "to do: no y-frame or wing roles known: add [markers] yframe" in out
    assert "to do: set [trial] fps" in out
    assert "#   2 = t02" in (tmp_path / "trial.toml").read_text()
    _close(got, xyz)


def test_dlc_folder(flight, tmp_path, capsys):
    names, L, uv, xyz = flight
    rng = np.random.default_rng(0)
    files = write_dlc(tmp_path, to_top(uv), names, rng)
    if __import__("importlib").util.find_spec("tables"):  # DeepLabCut writes both
        write_dlc(tmp_path, to_top(uv), names, rng, ext="h5")
    write_dlt(tmp_path / "cal_dltCoefs.csv", flip_dlt(L))  # top-left, as DeepLabCut's pixels
    doc, _, got = _init_and_run(tmp_path, capsys, "--fps", "4000")
    assert doc["tracks"]["format"] == "dlc" and doc["tracks"]["files"] == files  # .csv over .h5
    assert doc["cameras"] == {"names": ["cam1", "cam2", "cam3"], "origin": "top-left"}
    _close(got, xyz)


def test_dltdv_tsv_folder(flight, tmp_path, capsys):
    names, L, uv, xyz = flight
    write_dltdv_tsv(tmp_path / "f01xypts.tsv", to_top(uv), names)
    write_dlt(tmp_path / "f01_dltCoefs.csv", flip_dlt(L))
    doc, _, got = _init_and_run(tmp_path, capsys, "--fps", "4000")
    assert doc["tracks"]["format"] == "dltdv-tsv"
    np.testing.assert_allclose(got[np.isfinite(got)], xyz[np.isfinite(got)], atol=1e-3)


def test_init_keeps_an_existing_trial_toml(flight, tmp_path, capsys):
    names, L, uv, _ = flight
    write_dltdv_csv(tmp_path / "t_xypts.csv", uv, names)
    write_dlt(tmp_path / "d_dltCoefs.csv", L)
    (tmp_path / "trial.toml").write_text("# mine\n")
    assert main(["init", str(tmp_path)]) == 2
    assert "trial.toml: exists; dfpipe init keeps it (--force" in capsys.readouterr().err
    assert (tmp_path / "trial.toml").read_text() == "# mine\n"
    assert main(["init", str(tmp_path), "--force"]) == 0


def test_init_without_tracks_or_calibration_writes_nothing(flight, tmp_path, capsys):
    names, L, uv, _ = flight
    write_dlt(tmp_path / "d_dltCoefs.csv", L)
    assert main(["init", str(tmp_path)]) == 2
    assert "no tracks found" in capsys.readouterr().err
    write_dltdv_csv(tmp_path / "t_xypts.csv", uv, names)
    (tmp_path / "d_dltCoefs.csv").unlink()
    assert main(["init", str(tmp_path)]) == 2  # no calibration: it would not validate
    assert "[calibration]" in capsys.readouterr().err
    assert not (tmp_path / "trial.toml").exists()
