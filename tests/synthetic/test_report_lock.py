"""`dfpipe report` and `dfpipe overlay` hold the run's folder lock and read one complete set."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dfpipe.pipeline.cli import main
from dfpipe.pipeline.outdir import JOURNAL, LOCK_NAME, STAGING_PREFIX, FolderLock
from dfpipe.pipeline.synth import make_trial, write_trial

pytest.importorskip("matplotlib")
cv2 = pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    """A small trial (60 frames, DLT calibration), run once; tests work on copies."""
    trial = tmp_path_factory.mktemp("lock") / "trial"
    synth = make_trial(seed=7, n_frames=60, calibration="dlt")
    write_trial(synth, trial)
    assert main(["run", str(trial), "--quiet"]) == 0
    return trial, synth.cameras[1]


@pytest.fixture
def trial(ran, tmp_path):
    src, _ = ran
    shutil.copytree(src, tmp_path / "trial")
    return tmp_path / "trial"


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_report_and_overlay_are_refused_while_a_run_holds_the_folder(ran, trial, tmp_path, capsys):
    out = trial / "dfpipe"
    frames = tmp_path / "frames"
    frames.mkdir()
    cam = ran[1]
    for f in range(3):
        cv2.imwrite(str(frames / f"f{f}.png"), np.zeros((cam.height, cam.width, 3), np.uint8))
    overlay = ["overlay", str(trial), "--camera", "cam2", "--video", str(frames),
               "--out", str(out / "overlay")]  # fmt: skip
    before = sorted(p.name for p in out.iterdir())
    with FolderLock(out):  # as `dfpipe run` holds it while it runs
        assert main(["run", str(trial), "--force", "--quiet"]) == 1
        run_says = _error_line(capsys)
        assert "in use by another dfpipe run (pid " in run_says
        assert main(["report", str(trial)]) == 1
        assert _error_line(capsys) == run_says  # refused with the run's message and exit
        assert main(overlay) == 1
        assert _error_line(capsys) == run_says
        assert main(["report", str(trial), "--jobs", "1"]) == 1
        capsys.readouterr()
        held = sorted(p.name for p in out.iterdir() if p.name != LOCK_NAME)
        assert held == before  # nothing written
    # Free again: both work, and leave no lock file behind (as a run does not).
    assert main(["report", str(trial), "--jobs", "1"]) == 0
    assert main(overlay) == 0
    assert (out / "report.html").is_file() and len(list((out / "overlay").glob("*.png"))) == 3
    assert not (out / LOCK_NAME).exists()


def test_report_completes_a_commit_cut_short_before_reading(trial):
    """A run killed inside its commit leaves the journal and the files still to move (see
    outdir.py); the report finishes that commit first, so its page shows the new set, not
    the new manifest's tables mixed with the old ones."""
    out = trial / "dfpipe"
    staging = out / f"{STAGING_PREFIX}999-test"
    staging.mkdir()
    body = pq.read_table(out / "body.parquet")  # keeps the schema's dfpipe metadata
    i = body.schema.get_field_index("com_z")
    new_z = pa.compute.add(body["com_z"], 5.0)
    pq.write_table(body.set_column(i, "com_z", new_z), staging / "body.parquet")
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["finished"] = "2031-01-01T00:00:00+00:00"
    (staging / "manifest.json").write_text(json.dumps(manifest))
    (staging / JOURNAL).write_text(json.dumps({"moves": ["body.parquet", "manifest.json"],
                                                "remove": []}))  # fmt: skip
    assert main(["report", str(trial)]) == 0
    assert not staging.exists()
    from tests.synthetic.test_report import page_data

    page = out / "report.html"
    shown = np.array(page_data(page)["flight"]["com_z"], dtype=float)
    np.testing.assert_allclose(shown, new_z.to_numpy(zero_copy_only=False), rtol=1e-6)
    assert "2031-01-01T00:00:00+00:00" in page.read_text()
    assert not (out / LOCK_NAME).exists()


def test_report_of_a_missing_output_folder_makes_none(ran, tmp_path, capsys):
    src, _ = ran
    trial = tmp_path / "t"
    shutil.copytree(src, trial, ignore=shutil.ignore_patterns("dfpipe"))
    assert main(["report", str(trial)]) == 2
    assert "run `dfpipe run` on the trial first" in capsys.readouterr().err
    assert not (trial / "dfpipe").exists()


def test_the_helper_reads_nothing_until_told_to(trial):
    """The page's helper process waits for "go", which the page's process sends once it
    holds the lock; without it (the lock was busy, or the page's process went away) it
    exits 1 having written nothing."""
    from dfpipe.pipeline.report.helper import Helper

    h = Helper(trial, None)
    h.proc.stdin.close()
    assert h.proc.wait(timeout=120) == 1
    assert h.proc.stdout.read() == b""
    h.stop()
    h = Helper(trial, None)
    h.go()
    parts = h.result()
    assert [p["name"] for p in parts] == ["_sec_wings", "_sec_wingbeats"]
    h.stop()


def test_a_stuck_helper_is_given_up(trial, monkeypatch):
    """A helper that never answers (here: never told to go) is stopped after TIMEOUT_S and
    its sections drawn by the page's process."""
    from dfpipe.pipeline.report import helper, write_trial_report
    from tests.synthetic.test_report import page_data

    monkeypatch.setattr(helper, "TIMEOUT_S", 3.0)
    monkeypatch.setattr(helper.Helper, "go", lambda self: None)
    answers = []
    result = helper.Helper.result
    monkeypatch.setattr(helper.Helper, "result", lambda self: answers.append(result(self)))
    page = write_trial_report(trial, jobs=2)
    assert answers == [None]  # given up, so drawn here
    assert "wings" in page_data(page)  # the helper's sections
    assert '<section id="wingbeats">' in page.read_text()


def test_the_command_starts_the_helper_before_importing_pandas(trial):
    """`dfpipe report TRIAL` starts its helper process before importing the page's code
    (pandas and all), so the two processes' imports overlap; a dataset is told apart
    without that import."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from dfpipe.pipeline.report import helper\n"
        "def start(*args):\n"
        "    print('pandas' in sys.modules, flush=True)\n"
        "    raise SystemExit(0)\n"
        "helper.start = start\n"
        "from dfpipe.pipeline.cli import main\n"
        f"main(['report', {str(trial)!r}, '--jobs', '2'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False"]
