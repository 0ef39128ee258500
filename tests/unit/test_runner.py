"""The stage runner on a small DLT trial: what enters a stage's key, and what a failed stage
leaves behind."""

from __future__ import annotations

import json
from dataclasses import replace

import pandas as pd
import pytest

from dfpipe.pipeline.cli import main
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.errors import TrialError
from dfpipe.pipeline.runner import run_trial
from dfpipe.pipeline.stages import REGISTRY
from tests.conftest import write_dlt_trial


def _statuses(manifest: dict) -> dict[str, str]:
    return {e["name"]: e["status"] for e in manifest["stages"]}


def _quiet(msg: str) -> None:
    pass


def test_trial_name_and_units_enter_every_stage_key(tmp_path):
    write_dlt_trial(tmp_path)
    assert main(["run", str(tmp_path), "--quiet"]) == 0
    toml = tmp_path / "trial.toml"
    toml.write_text(toml.read_text().replace("[trial]\n", '[trial]\nname = "renamed"\n'))
    man = run_trial(load_trial(tmp_path), REGISTRY, log=_quiet)
    assert _statuses(man)["calibration"] == "run" and _statuses(man)["triangulation"] == "run"
    pts = pd.read_parquet(tmp_path / "dfpipe" / "points3d.parquet")
    assert set(pts["trial"]) == {"renamed"}
    toml.write_text(toml.read_text().replace('units = "mm"', 'units = "m"'))
    man = run_trial(load_trial(tmp_path), REGISTRY, log=_quiet)
    assert _statuses(man)["triangulation"] == "run"


def _folder(out) -> dict[str, bytes]:
    """Every file of an output folder (hidden ones too) and its bytes."""
    return {p.name: p.read_bytes() for p in sorted(out.iterdir())}


def test_a_failed_stage_leaves_the_previous_complete_set_as_it_was(tmp_path):
    write_dlt_trial(tmp_path)
    cfg = load_trial(tmp_path)
    out = tmp_path / "dfpipe"
    run_trial(cfg, REGISTRY, log=_quiet)
    before = _folder(out)
    assert {"calibration.parquet", "points3d.parquet", "manifest.json"} <= set(before)

    def broken(ctx):
        raise TrialError(ctx.config.toml_path, "tracks", "made to fail")

    for failing in ("calibration", "triangulation"):
        registry = dict(REGISTRY)
        registry[failing] = replace(REGISTRY[failing], compute=broken, version=99)
        with pytest.raises(TrialError, match="made to fail"):
            run_trial(cfg, registry, log=_quiet)
        # nothing committed: the same files, byte for byte, no staging folder, no lock
        assert _folder(out) == before
    # the next good run finds everything up to date
    man = run_trial(cfg, REGISTRY, log=_quiet)
    assert _statuses(man)["calibration"] == _statuses(man)["triangulation"] == "reused"


def test_a_stage_that_becomes_skipped_removes_its_old_outputs(tmp_path):
    write_dlt_trial(tmp_path)
    out = tmp_path / "dfpipe"
    run_trial(load_trial(tmp_path), REGISTRY, log=_quiet)
    assert (out / "points3d.parquet").exists()
    toml = tmp_path / "trial.toml"
    toml.write_text(toml.read_text().split("[tracks]")[0])  # now a calibration alone
    (tmp_path / "tracks_xypts.csv").unlink()
    man = run_trial(load_trial(tmp_path), REGISTRY, log=_quiet)
    assert _statuses(man)["triangulation"] == "skipped"
    assert sorted(p.name for p in out.iterdir()) == ["calibration.parquet", "manifest.json"]


def test_a_failure_outside_the_full_plan_keeps_every_table(tmp_path):
    write_dlt_trial(tmp_path)
    cfg = load_trial(tmp_path)
    out = tmp_path / "dfpipe"
    run_trial(cfg, REGISTRY, log=_quiet)
    before = _folder(out)

    def broken(ctx):
        raise RuntimeError("a bug")

    registry = dict(REGISTRY)
    registry["calibration"] = replace(REGISTRY["calibration"], compute=broken, version=99)
    with pytest.raises(RuntimeError):
        run_trial(cfg, registry, stages=["calibration"], log=_quiet)  # triangulation not planned
    assert _folder(out) == before


def test_manifest_is_strict_json(tmp_path):
    from dfpipe.pipeline.io import write_json

    write_json(tmp_path / "m.json", {"a": float("nan"), "b": [1.0, float("inf")], "c": 2})
    text = (tmp_path / "m.json").read_text()
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": 2}
    assert "NaN" not in text and "Infinity" not in text


def test_rerunning_an_upstream_stage_alone_removes_the_stale_stages_after_it(tmp_path):
    from dfpipe.pipeline.runner import Stage, StageResult, Table

    write_dlt_trial(tmp_path)
    out = tmp_path / "dfpipe"

    def after(ctx):  # a stage built on points3d
        n = len(ctx.table("points3d.parquet"))
        return StageResult({"after.parquet": Table(pd.DataFrame({"n": [n]}), {})})

    registry = dict(REGISTRY)
    registry["after"] = Stage(
        name="after", outputs=("after.parquet",), compute=after, inputs=lambda c: [],
        params=lambda c: {}, skip=lambda c: None, requires=("triangulation",),
    )  # fmt: skip
    run_trial(load_trial(tmp_path), registry, log=_quiet)
    assert (out / "after.parquet").exists()
    tracks = tmp_path / "tracks_xypts.csv"
    lines = tracks.read_text().splitlines()
    tracks.write_text("\n".join(lines[:-1]) + "\n")  # one frame fewer
    man = run_trial(load_trial(tmp_path), registry, stages=["triangulation"], log=_quiet)
    assert not (out / "after.parquet").exists()  # built on the old points3d
    assert "after" not in _statuses(man) and man["removed"] == ["after"]
    # reusing (or forcing the same inputs) keeps it
    run_trial(load_trial(tmp_path), registry, log=_quiet)
    run_trial(load_trial(tmp_path), registry, stages=["triangulation"], force=True, log=_quiet)
    assert (out / "after.parquet").exists()


def test_a_tampered_manifest_cannot_delete_other_files(tmp_path):
    write_dlt_trial(tmp_path)
    out = tmp_path / "dfpipe"
    run_trial(load_trial(tmp_path), REGISTRY, log=_quiet)
    man = json.loads((out / "manifest.json").read_text())
    for e in man["stages"]:
        if e["name"] == "triangulation":
            e["outputs"].append("../tracks_xypts.csv")
    (out / "manifest.json").write_text(json.dumps(man))
    toml = tmp_path / "trial.toml"
    toml.write_text(toml.read_text().split("[tracks]")[0])  # triangulation now skipped
    run_trial(load_trial(tmp_path), REGISTRY, log=_quiet)
    assert (tmp_path / "tracks_xypts.csv").exists()
    for bad in ("[]", '{"stages": [1, {"x": 2}]}', "not json"):
        (out / "manifest.json").write_text(bad)
        run_trial(load_trial(tmp_path), REGISTRY, log=_quiet)  # as if there were none


def test_an_empty_stage_list_is_an_error(tmp_path):
    write_dlt_trial(tmp_path)
    with pytest.raises(TrialError, match="no stage named"):
        run_trial(load_trial(tmp_path), REGISTRY, stages=[], log=_quiet)


def test_up_to_date_is_what_the_next_run_would_find(tmp_path):
    # up_to_date (batch drivers' look before starting a worker) says "nothing to do"
    # exactly when run_trial would reuse every stage.
    from dfpipe.pipeline import runner
    from dfpipe.pipeline.runner import up_to_date

    write_dlt_trial(tmp_path)
    cfg = load_trial(tmp_path)
    assert up_to_date(cfg, REGISTRY) is None  # never run
    run_trial(cfg, REGISTRY, log=_quiet)
    man = up_to_date(cfg, REGISTRY)
    assert man is not None and set(_statuses(man).values()) <= {"run", "skipped"}
    assert set(_statuses(run_trial(cfg, REGISTRY, log=_quiet)).values()) <= {"reused", "skipped"}
    assert up_to_date(cfg, REGISTRY) is not None

    def changes(edit) -> bool:
        edit()
        verdict = up_to_date(load_trial(tmp_path), REGISTRY) is None
        statuses = _statuses(run_trial(load_trial(tmp_path), REGISTRY, log=_quiet))
        assert verdict == any(s == "run" for s in statuses.values())
        assert up_to_date(load_trial(tmp_path), REGISTRY) is not None  # settled again
        return verdict

    tracks = tmp_path / "tracks_xypts.csv"
    lines = tracks.read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[0], "321.5", 1)
    assert changes(lambda: tracks.write_text("\n".join(lines) + "\n"))  # an input edited
    toml = tmp_path / "trial.toml"
    assert changes(lambda: toml.write_text(toml.read_text().replace('units = "mm"', 'units = "m"')))
    assert changes(lambda: (tmp_path / "dfpipe" / "points3d.parquet").unlink())  # output lost
    assert not changes(lambda: tracks.touch())  # a new time, the same bytes
    pts = tmp_path / "dfpipe" / "points3d.parquet"
    pts.write_bytes(pts.read_bytes()[:-8] + b"\0" * 8)  # an output damaged
    assert up_to_date(load_trial(tmp_path), REGISTRY) is None
    run_trial(load_trial(tmp_path), REGISTRY, log=_quiet)
    man_path = tmp_path / "dfpipe" / "manifest.json"
    man_path.write_text(man_path.read_text().replace(runner.__version__, "0.0.0-other"))
    assert up_to_date(load_trial(tmp_path), REGISTRY) is None  # run by another dfpipe


def test_a_stage_reads_only_the_columns_it_asks_for(tmp_path):
    from dfpipe.pipeline.io import file_sha256
    from dfpipe.pipeline.runner import Context

    write_dlt_trial(tmp_path)
    cfg = load_trial(tmp_path)
    run_trial(cfg, REGISTRY, log=_quiet)
    path = tmp_path / "dfpipe" / "points3d.parquet"
    ctx = Context(cfg, path.parent, _quiet, sources={path.name: (path, file_sha256(path))})
    full = ctx.table(path.name)
    part = ctx.table(path.name, ("frame", "point", "x"))
    assert list(part.columns) == ["frame", "point", "x"]
    pd.testing.assert_frame_equal(part, full[["frame", "point", "x"]])
    assert ctx.table(path.name, ("frame", "point", "x")) is part  # cached per column set
    stale = Context(cfg, path.parent, _quiet, sources={path.name: (path, "0" * 64)})
    with pytest.raises(TrialError, match="changed since the manifest recorded it"):
        stale.table(path.name, ("x",))


def test_manifest_versions_are_the_installed_distributions():
    """The manifest's versions (read from the modules) are what pip installed."""
    from importlib import metadata

    from dfpipe.pipeline.runner import _versions

    v = _versions()
    for pkg in ("numpy", "scipy", "pandas", "pyarrow", "statsmodels"):
        assert v[pkg] == metadata.version(pkg)
    # The OpenCV wheel's version is the library's plus a build number (5.1.0 → 5.1.0.95).
    wheel = metadata.version("opencv-python-headless")
    assert wheel.startswith(v["opencv"] + ".") or wheel == v["opencv"]
