"""Audit defects of the output folder (issue 10): writes outside the trial (1), a full disk
or a failing stage deleting good results (2, 3), a read-only folder (8), a malformed
manifest (9), two runs in one folder (10), leftovers of killed runs (11), and the CLI's
one-line messages for them. Each test fails on the runner without transactions."""

from __future__ import annotations

import errno
import json
import os
import threading
from dataclasses import replace
from pathlib import Path

import pandas as pd
import pytest

from dfpipe.pipeline import io as dio
from dfpipe.pipeline.cli import main
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.errors import FolderBusy, TrialError
from dfpipe.pipeline.outdir import LOCK_NAME, STAGING_PREFIX, FolderLock
from dfpipe.pipeline.runner import run_trial
from dfpipe.pipeline.stages import REGISTRY
from tests.conftest import write_dlt_trial


def _quiet(msg: str) -> None:
    pass


def _folder(out: Path) -> dict[str, bytes]:
    """Every entry of an output folder (hidden ones too) → its bytes (unchanged files only
    are compared: this is identity of untouched files, not of computed results)."""
    return {p.name: p.read_bytes() for p in sorted(out.iterdir())}


def _consistent(out: Path) -> dict:
    """The manifest, after checking that every output it lists hashes as it says and that
    nothing else but it and those outputs is in the folder."""
    man = json.loads((out / "manifest.json").read_text())
    listed = {"manifest.json"}
    for e in man["stages"]:
        for name in e.get("outputs", []):
            assert dio.file_sha256(out / name) == e["output_hashes"][name], name
            listed.add(name)
    assert {p.name for p in out.iterdir()} == listed
    return man


@pytest.fixture
def trial(tmp_path) -> Path:
    write_dlt_trial(tmp_path / "t")
    return tmp_path / "t"


# --- defect 1: never outside -----------------------------------------------------------


def test_defect1_a_dfpipe_symlink_leaving_the_trial_is_refused(trial, tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "manifest.json").write_text("precious")
    (trial / "dfpipe").symlink_to(elsewhere)
    assert main(["run", str(trial), "--quiet"]) == 2
    assert "outside the trial folder" in capsys.readouterr().err
    assert [p.name for p in elsewhere.iterdir()] == ["manifest.json"]
    assert (elsewhere / "manifest.json").read_text() == "precious"


def test_defect1_symlinked_outputs_are_replaced_never_followed(trial, tmp_path):
    out = trial / "dfpipe"
    run_trial(load_trial(trial), REGISTRY, log=_quiet)
    victim = tmp_path / "victim.parquet"
    victim.write_text("not dfpipe's")
    (out / "calibration.parquet").unlink()
    (out / "calibration.parquet").symlink_to(victim)
    (out / "points3d.parquet").unlink()
    (out / "points3d.parquet").symlink_to("/dev/zero")  # hashing it would never end
    man = run_trial(load_trial(trial), REGISTRY, log=_quiet)
    assert [e["status"] for e in man["stages"][:2]] == ["run", "run"]
    assert victim.read_text() == "not dfpipe's"
    assert not (out / "points3d.parquet").is_symlink()
    _consistent(out)


def test_defect1_a_manifest_that_is_a_fifo_counts_as_none(trial):
    out = trial / "dfpipe"
    out.mkdir()
    os.mkfifo(out / "manifest.json")  # reading it would block
    man = run_trial(load_trial(trial), REGISTRY, log=_quiet)
    assert man["stages"][0]["status"] == "run"
    _consistent(out)


# --- defects 2, 3: a failure keeps the previous complete set ----------------------------


def _enospc_at(monkeypatch, n: int) -> None:
    monkeypatch.setattr(dio, "_FAULT_COUNT", 0)
    monkeypatch.setenv("DFPIPE_FAULT", "enospc")
    monkeypatch.setenv("DFPIPE_FAULT_AT", str(n))


def test_defect2_a_full_disk_during_force_keeps_the_earlier_run(trial, monkeypatch, capsys):
    out = trial / "dfpipe"
    assert main(["run", str(trial), "--quiet"]) == 0
    before = _folder(out)
    for n in (1, 2, 3, 4):  # the first writes: calibration, then triangulation
        _enospc_at(monkeypatch, n)
        assert main(["run", str(trial), "--force", "--quiet"]) == 1
        err = capsys.readouterr().err
        assert "No space left on device" in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1
        assert _folder(out) == before
    monkeypatch.delenv("DFPIPE_FAULT_AT")
    assert main(["run", str(trial), "--force", "--quiet"]) == 0
    _consistent(out)


def test_defect2_a_full_disk_on_a_first_run_leaves_no_partial_set(trial, monkeypatch):
    out = trial / "dfpipe"
    _enospc_at(monkeypatch, 3)  # after calibration.parquet was staged
    with pytest.raises(OSError) as exc:
        run_trial(load_trial(trial), REGISTRY, log=_quiet)
    assert exc.value.errno == errno.ENOSPC
    assert not out.exists()  # no table, no staging folder, no lock: not even the folder


def test_defect3_an_error_inside_a_stage_keeps_the_previous_outputs(trial, capsys):
    out = trial / "dfpipe"
    assert main(["run", str(trial), "--quiet"]) == 0
    before = _folder(out)

    def bad(ctx):
        raise TrialError(ctx.config.toml_path, "[triangulation]", "made to fail inside")

    registry = dict(REGISTRY)
    registry["triangulation"] = replace(REGISTRY["triangulation"], compute=bad, version=99)
    with pytest.raises(TrialError):
        run_trial(load_trial(trial), registry, log=_quiet)
    assert _folder(out) == before


# --- defect 8: a read-only folder -------------------------------------------------------


def _read_only(monkeypatch, folder: Path) -> None:
    """Every write, rename, removal and mkdir inside ``folder`` fails as on a read-only
    mount (chmod alone does not stop root, who runs CI)."""
    folder = str(folder)

    def inside(p) -> bool:
        return os.fspath(p).startswith(folder)

    def deny(p):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(p))

    real_open, real_mkdir, real_replace, real_unlink = os.open, os.mkdir, os.replace, os.unlink
    writing = os.O_WRONLY | os.O_RDWR | os.O_CREAT

    def fake_open(p, flags, *a, **k):
        if inside(p) and flags & writing:
            deny(p)
        return real_open(p, flags, *a, **k)

    monkeypatch.setattr(os, "open", fake_open)
    monkeypatch.setattr(
        os, "mkdir", lambda p, *a, **k: deny(p) if inside(p) else real_mkdir(p, *a, **k)
    )
    monkeypatch.setattr(
        os, "replace", lambda a, b, **k: deny(b) if inside(b) else real_replace(a, b, **k)
    )
    monkeypatch.setattr(os, "unlink", lambda p, **k: deny(p) if inside(p) else real_unlink(p, **k))


def test_defect8_an_up_to_date_run_succeeds_in_a_read_only_folder(trial, monkeypatch, capsys):
    out = trial / "dfpipe"
    assert main(["run", str(trial), "--quiet"]) == 0
    before = _folder(out)
    _read_only(monkeypatch, out)
    assert main(["run", str(trial), "--quiet"]) == 0
    assert "reused" in capsys.readouterr().out
    # with something to compute, a one-line error, exit 1, nothing changed
    assert main(["run", str(trial), "--force", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "Read-only file system" in err and len(err.strip().splitlines()) == 1
    monkeypatch.undo()
    assert _folder(out) == before


# --- defect 9: a malformed manifest counts as none --------------------------------------


@pytest.mark.parametrize(
    "edit",
    [
        lambda m: m["stages"][0].update(output_hashes=None),
        lambda m: m["stages"][0].update(output_hashes=["a"]),
        lambda m: m["stages"][1].update(outputs=[["points3d.parquet"]]),
        lambda m: m["stages"][1].update(outputs={"points3d.parquet": 1}),
        lambda m: m["stages"][0].update(key=5, status=None),
        lambda m: m["stages"][0]["output_hashes"].update({"calibration.parquet": 7}),
        lambda m: m.update(stages={"calibration": {}}),
        lambda m: m["stages"].append([1, 2]),
        lambda m: m["stages"][0].update(warnings=7),
        lambda m: m["stages"][1].update(warnings=[None, {"a": 1}]),
        lambda m: m.update(stages=None),
        lambda m: m.clear() or m.update(a=[]),
    ],
)
def test_defect9_a_malformed_manifest_counts_as_none(trial, edit, capsys):
    out = trial / "dfpipe"
    assert main(["run", str(trial), "--quiet"]) == 0
    man = json.loads((out / "manifest.json").read_text())
    edit(man)
    (out / "manifest.json").write_text(json.dumps(man))
    assert main(["run", str(trial), "--quiet"]) == 0
    assert main(["run", str(trial), "--quiet"]) == 0  # and every later run
    assert "Traceback" not in capsys.readouterr().err
    assert [e["status"] for e in _consistent(out)["stages"][:2]] == ["reused", "reused"]


# --- defect 10: one run per folder, tables as written -----------------------------------


def test_defect10_a_second_run_into_a_locked_folder_names_the_holder(trial, capsys):
    out = trial / "dfpipe"
    out.mkdir()
    with FolderLock(out):
        assert main(["run", str(trial), "--quiet"]) == 1
        err = capsys.readouterr().err
        assert f"pid {os.getpid()}" in err and "in use by another dfpipe run" in err
        with pytest.raises(FolderBusy):
            run_trial(load_trial(trial), REGISTRY, log=_quiet)
    assert main(["run", str(trial), "--quiet"]) == 0
    assert not (out / LOCK_NAME).exists()


def test_defect10_a_stale_lock_of_a_killed_run_is_taken_over(trial):
    out = trial / "dfpipe"
    out.mkdir()
    (out / LOCK_NAME).write_text("pid 999999 on elsewhere, started 2026-01-01T00:00:00+00:00")
    notes = []
    run_trial(load_trial(trial), REGISTRY, log=notes.append)
    assert any("took over the lock" in n and "999999" in n for n in notes)
    _consistent(out)


def test_defect10_concurrent_runs_of_two_trials_never_mix_tables(tmp_path):
    a, b, out = tmp_path / "a", tmp_path / "b", tmp_path / "shared"
    write_dlt_trial(a, seed=1)
    write_dlt_trial(b, seed=2, n_points=5)
    cfgs = [replace(load_trial(a), name="A"), replace(load_trial(b), name="B")]
    busy = []

    def go(cfg):
        try:
            run_trial(cfg, REGISTRY, out, log=_quiet)
        except FolderBusy:
            busy.append(cfg.name)

    for _ in range(4):
        threads = [threading.Thread(target=go, args=(c,)) for c in cfgs]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        man = _consistent(out)
        for name in ("calibration.parquet", "points3d.parquet"):
            assert set(pd.read_parquet(out / name)["trial"]) == {man["trial"]}
        n_pts = pd.read_parquet(out / "points3d.parquet").groupby("frame").size().iloc[0]
        assert n_pts == (6 if man["trial"] == "A" else 5)


def test_defect10_upstream_tables_are_the_ones_hashed(trial):
    """A table swapped on disk after the manifest recorded it is refused, not used."""
    out = trial / "dfpipe"
    run_trial(load_trial(trial), REGISTRY, log=_quiet)
    registry = dict(REGISTRY)
    real = REGISTRY["triangulation"].compute

    def swap_then_read(ctx):
        pd.DataFrame({"x": [1]}).to_parquet(out / "calibration.parquet")
        return real(ctx)

    registry["triangulation"] = replace(REGISTRY["triangulation"], compute=swap_then_read,
                                        version=99)  # fmt: skip
    with pytest.raises(TrialError, match="changed since the manifest recorded it"):
        run_trial(load_trial(trial), registry, log=_quiet)


# --- defect 11: leftovers of killed runs ------------------------------------------------


def test_defect11_leftovers_of_interrupted_runs_are_removed(trial):
    out = trial / "dfpipe"
    run_trial(load_trial(trial), REGISTRY, log=_quiet)
    (out / ".points3d.parquet.k2j3.tmp").write_bytes(b"half a table")
    stale = out / f"{STAGING_PREFIX}123-abc"
    stale.mkdir()
    (stale / "points3d.parquet").write_bytes(b"another run's table")
    notes = []
    run_trial(load_trial(trial), REGISTRY, log=notes.append)
    assert sum("left by an interrupted" in n for n in notes) == 2
    _consistent(out)


def test_defect11_a_commit_killed_half_way_is_completed_at_the_next_start(trial, monkeypatch):
    """Kill (here: stop by an exception the runner cannot catch) inside the commit's
    renames: the journal makes the next start finish the commit."""
    out = trial / "dfpipe"
    run_trial(load_trial(trial), REGISTRY, log=_quiet)
    import dfpipe.pipeline.outdir as od

    real = od._apply

    def half(staging, journal):
        os.replace(staging / journal["moves"][0], staging.parent / journal["moves"][0])
        raise SystemExit("killed")

    monkeypatch.setattr(od, "_apply", half)
    with pytest.raises(SystemExit):
        run_trial(load_trial(trial), REGISTRY, force=True, log=_quiet)
    monkeypatch.setattr(od, "_apply", real)
    # the staging folder of the dead run is still there (finally clauses ran: a real
    # kill -9 runs none, see tests/synthetic/test_faults.py) only when committed
    notes = []
    man = run_trial(load_trial(trial), REGISTRY, log=notes.append)
    assert [e["status"] for e in man["stages"][:2]] == ["reused", "reused"]
    _consistent(out)
