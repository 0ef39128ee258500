"""Fault injection (issue 10): kill -9 and a full disk at every moment of a run.

``io.fault_point`` numbers every write, rename and removal of a run; ``DFPIPE_FAULT_AT=n``
kills the process (SIGKILL, in a forked child: no ``finally`` runs, as with a real kill -9)
or raises ENOSPC at the n-th. A run of the small synthetic trial (DLT calibration, body and
wings) has about 27 of them, spread over all of it (staging each output, its rename, the
manifest, the journal, each rename of the commit). kill -9 strikes at 20 of them evenly
spaced, on a first run and on a rerun after an input edit; ENOSPC at every one of a rerun.
After each fault the output folder must hold either the previous complete set or the new
one, by value (so no table of another run) and by the manifest's hashes, and the next run
must complete and equal a clean run.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import signal
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline import io as dio
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.outdir import JOURNAL, STAGING_PREFIX, recover
from dfpipe.pipeline.runner import run_trial
from dfpipe.pipeline.stages import REGISTRY
from dfpipe.pipeline.synth import make_trial, write_trial

pytestmark = pytest.mark.slow

TABLES = (
    "calibration.parquet",
    "points3d.parquet",
    "body.parquet",
    "hinges.parquet",
    "stroke_planes.parquet",
    "wings.parquet",
)


def _quiet(msg: str) -> None:
    pass


def _dlt_trial(folder: Path) -> Path:
    """The small-arena synthetic trial (40 frames) calibrated by its true DLT (no wand fit)."""
    trial, truth = write_trial(make_trial(preset="small-arena", seed=3, n_frames=40), folder)
    shutil.copy(truth / "dlt_coefs.csv", trial / "calibration" / "dlt_coefs.csv")
    toml = (trial / "trial.toml").read_text()
    toml = re.sub(
        r"\[calibration\].*?\n\n", '[calibration]\ndlt = "calibration/dlt_coefs.csv"\n\n', toml,
        flags=re.S,
    )  # fmt: skip
    (trial / "trial.toml").write_text(toml)
    return trial


def _edit_tracks(trial: Path) -> None:
    """An input edit that changes every table: camera 1 sees everything 0.3 px to the right."""
    path = trial / "tracks_xypts.csv"
    df = pd.read_csv(path)
    cols = [c for c in df.columns if c.endswith("_cam1_X")]
    df[cols] += 0.3
    df.to_csv(path, index=False, na_rep="NaN")


def _tables(out: Path) -> dict[str, pd.DataFrame]:
    return {n: pd.read_parquet(out / n) for n in TABLES}


def _same(a: dict[str, pd.DataFrame], b: dict[str, pd.DataFrame]) -> bool:
    """Equal tables, floats to 1e-9 relative (same machine, same inputs)."""
    for n in TABLES:
        try:
            pd.testing.assert_frame_equal(a[n], b[n], check_exact=False, rtol=1e-9, atol=1e-12)
        except AssertionError:
            return False
    return True


def _state(out: Path, sets: dict[str, dict[str, pd.DataFrame]]) -> str:
    """Which complete set the folder holds ("none" for an empty folder); fails on a mix."""
    entries = sorted(p.name for p in out.iterdir()) if out.exists() else []
    leftovers = [n for n in entries if n.startswith(".")]
    visible = [n for n in entries if not n.startswith(".")]
    if not visible:
        return "none"
    man = json.loads((out / "manifest.json").read_text())
    listed = {n: e["output_hashes"][n] for e in man["stages"] for n in e["outputs"]}
    assert sorted(visible) == sorted([*listed, "manifest.json"]), (visible, leftovers)
    for name, sha in listed.items():
        assert dio.file_sha256(out / name) == sha, name
    tables = _tables(out)
    matches = [k for k, ref in sets.items() if _same(tables, ref)]
    assert len(matches) == 1, f"the tables are no complete set ({leftovers})"
    return matches[0]


@pytest.fixture(scope="module")
def refs(tmp_path_factory):
    """Clean runs: set A (the trial as made), set B (after the input edit), and the trial's
    input files before and after the edit, to copy for each fault."""
    base = tmp_path_factory.mktemp("faults")
    trial = _dlt_trial(base / "ref")
    shutil.copytree(trial, base / "inputs-A")
    c0 = dio._FAULT_COUNT
    run_trial(load_trial(trial), REGISTRY, log=_quiet)
    n_first = dio._FAULT_COUNT - c0
    shutil.copytree(trial / "dfpipe", base / "A")
    _edit_tracks(trial)
    shutil.copytree(trial, base / "inputs-B", ignore=shutil.ignore_patterns("dfpipe"))
    c0 = dio._FAULT_COUNT
    run_trial(load_trial(trial), REGISTRY, log=_quiet)
    n_rerun = dio._FAULT_COUNT - c0
    shutil.copytree(trial / "dfpipe", base / "B")
    sets = {"A": _tables(base / "A"), "B": _tables(base / "B")}
    return {"base": base, "sets": sets, "n_first": n_first, "n_rerun": n_rerun}


def _scenario(refs, tmp: Path, rerun: bool) -> tuple[Path, str, str]:
    """A fresh trial folder before the faulty run → (trial, previous set, new set)."""
    if tmp.exists():
        shutil.rmtree(tmp)
    base = refs["base"]
    if not rerun:
        shutil.copytree(base / "inputs-A", tmp)
        return tmp, "none", "A"
    shutil.copytree(base / "inputs-B", tmp)
    shutil.copytree(base / "A", tmp / "dfpipe")
    return tmp, "A", "B"


def _killed_at(trial: Path, n: int) -> bool:
    """Run in a forked child that SIGKILLs itself at fault point n → True if it was killed
    (False: the run has fewer than n points and completed)."""
    pid = os.fork()
    if pid == 0:  # the child: no pytest machinery, and no cleanup after the kill
        try:
            os.environ["DFPIPE_FAULT_AT"] = str(n)
            os.environ["DFPIPE_FAULT"] = "kill"
            dio._FAULT_COUNT = 0
            run_trial(load_trial(trial), REGISTRY, log=_quiet)
            os._exit(0)
        except BaseException:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        assert os.WTERMSIG(status) == signal.SIGKILL
        return True
    assert os.WEXITSTATUS(status) == 0
    return False


def _fingerprint(out: Path) -> tuple:
    """Every entry of the folder, hidden ones included, with its content hash."""
    if not out.exists():
        return ()
    return tuple(
        (str(p.relative_to(out)), dio.file_sha256(p) if p.is_file() else "dir")
        for p in sorted(out.rglob("*"))
    )


def _check_after_fault(refs, trial: Path, prev: str, new: str, done: set | None = None) -> None:
    """The folder holds a complete set; the next run completes and gives the clean one.

    done : fingerprints of folders whose next run was already checked; a folder identical
        in every byte (hidden files too) would repeat the same run, so it is not run again.
    """
    out = trial / "dfpipe"
    staged = list(out.glob(f"{STAGING_PREFIX}*/{JOURNAL}")) if out.exists() else []
    if staged:  # killed inside the commit's renames: dfpipe's next start completes it
        recover(out)
        assert _state(out, refs["sets"]) == new
    else:
        assert _state(out, refs["sets"]) in (prev, new)
    if done is not None:
        fp = _fingerprint(out)
        if fp in done:
            return
        done.add(fp)
    man = run_trial(load_trial(trial), REGISTRY, log=_quiet)
    assert _state(out, refs["sets"]) == new
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # leftovers gone
    assert all(e["status"] in ("run", "reused") for e in man["stages"])


@pytest.mark.parametrize("rerun", [False, True], ids=["first-run", "rerun-after-edit"])
def test_kill_9_at_20_moments_keeps_a_complete_set(refs, tmp_path, rerun):
    """SIGKILL at 20 fault points evenly spaced from the first to the last of the run."""
    total = refs["n_rerun" if rerun else "n_first"]
    assert total >= 20, f"only {total} fault points"
    seen = {"prev": 0, "new": 0, "commit": 0}
    for n in np.unique(np.linspace(1, total, 20).round().astype(int)):
        trial, prev, new = _scenario(refs, tmp_path / "t", rerun)
        assert _killed_at(trial, int(n))
        out = trial / "dfpipe"
        if list(out.glob(f"{STAGING_PREFIX}*/{JOURNAL}")):
            seen["commit"] += 1
        elif _state(out, refs["sets"]) == new:
            seen["new"] += 1
        else:
            seen["prev"] += 1
        _check_after_fault(refs, trial, prev, new)
    trial, prev, new = _scenario(refs, tmp_path / "t", rerun)
    assert not _killed_at(trial, total + 1)  # the run has no further point: it completes
    # faults struck before the commit point and inside the commit
    assert sum(seen.values()) == 20 and seen["prev"] >= 10 and seen["commit"] >= 3, seen


def test_a_full_disk_at_every_write_keeps_the_previous_set(refs, tmp_path, monkeypatch):
    monkeypatch.setenv("DFPIPE_FAULT", "enospc")
    done: set = set()
    for n in range(1, refs["n_rerun"] + 1):
        trial, prev, new = _scenario(refs, tmp_path / "t", rerun=True)
        monkeypatch.setenv("DFPIPE_FAULT_AT", str(n))
        monkeypatch.setattr(dio, "_FAULT_COUNT", 0)
        try:
            run_trial(load_trial(trial), REGISTRY, log=_quiet)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
        monkeypatch.delenv("DFPIPE_FAULT_AT")
        _check_after_fault(refs, trial, prev, new, done)
    assert refs["n_rerun"] >= 2 * len(TABLES) + 6  # each table's write and rename, and more


def test_a_dfpipe_process_killed_mid_run_keeps_the_previous_set(refs, tmp_path):
    """The console command itself, SIGKILLed half-way through a rerun (DFPIPE_FAULT_AT)."""
    import subprocess
    import sys

    trial, prev, new = _scenario(refs, tmp_path / "t", rerun=True)
    env = {**os.environ, "DFPIPE_FAULT_AT": str(refs["n_rerun"] // 2), "DFPIPE_FAULT": "kill"}
    res = subprocess.run(
        [sys.executable, "-m", "dfpipe.pipeline.cli", "run", str(trial), "--quiet"],
        env=env, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert res.returncode == -signal.SIGKILL, res.stderr
    assert list((trial / "dfpipe").glob(f"{STAGING_PREFIX}*"))  # the dead run's leftovers
    _check_after_fault(refs, trial, prev, new)
