"""The stage runner: plan, decide, run, record.

A stage is a plain function of a ``Context`` that returns tables; it never touches the
output folder itself. The runner

1. checks the requested stage names against the registry ("did you mean"),
2. closes the plan over each stage's upstream stages,
3. decides per stage (a pure function, ``stage_key``) whether the outputs on disk are up
   to date: same stage version, parameters, input-file hashes and upstream keys, and the
   outputs still hash as recorded → reused; otherwise run,
4. writes every output atomically (``io.write_table``) and rewrites ``manifest.json``
   after each stage, so an interrupted run leaves only whole files and a manifest that
   describes them.

A stage whose inputs are absent from the trial (``skip`` returns a reason) is skipped
with that note in the manifest, not an error.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import platform
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import pandas as pd

from . import __version__
from .config import TrialConfig
from .errors import TrialError
from .formats.cache import parse_once
from .io import atomic_write, file_sha256, read_table, write_json, write_table
from .validate import validate_trial

__all__ = ["Context", "Stage", "StageResult", "Table", "run_trial", "stage_key"]

MANIFEST = "manifest.json"


@dataclass(frozen=True)
class Table:
    """One output table and its column units."""

    df: pd.DataFrame
    units: Mapping[str, str]


@dataclass
class StageResult:
    """A stage's outputs: Parquet tables, and text files for other tools (e.g. DLTdv)."""

    tables: dict[str, Table]
    summary: dict[str, Any] = field(default_factory=dict)
    # Values the stage settled (e.g. an estimated wingbeat frequency): stored with the
    # tables' parameters and in the manifest.
    params: dict[str, Any] = field(default_factory=dict)
    texts: dict[str, str] = field(default_factory=dict)


@dataclass
class Context:
    """What a stage sees: the trial, its upstream tables, and a sink for warnings."""

    config: TrialConfig
    out_dir: Path
    log: Callable[[str], None]
    warnings: list[str] = field(default_factory=list)
    _cache: dict[str, pd.DataFrame] = field(default_factory=dict)

    def table(self, name: str) -> pd.DataFrame:
        """An upstream stage's output table (read once, then cached)."""
        if name not in self._cache:
            self._cache[name] = read_table(self.out_dir / name)
        return self._cache[name]

    def warn(self, msg: str) -> None:
        self.warnings.append(msg)
        self.log(f"  warning: {msg}")

    def progress(self, msg: str) -> None:
        self.log(f"  {msg}")


@dataclass(frozen=True)
class Stage:
    """A registered stage.

    compute : the work, Context → StageResult with exactly the ``outputs`` tables.
    inputs : the trial files it reads (their hashes decide reuse).
    params : the trial parameters it depends on (JSON-able).
    skip : None when the stage applies to the trial, else the reason it does not.
    version : bump when the method changes, so old outputs are not reused.
    """

    name: str
    outputs: tuple[str, ...]
    compute: Callable[[Context], StageResult]
    inputs: Callable[[TrialConfig], list[Path]]
    params: Callable[[TrialConfig], dict[str, Any]]
    skip: Callable[[TrialConfig], str | None]
    requires: tuple[str, ...] = ()
    version: int = 1


def stage_key(
    stage: Stage,
    params: Mapping[str, Any],
    input_hashes: Mapping[str, str],
    upstream: Mapping[str, str],
    common: Mapping[str, Any] | None = None,
) -> str:
    """The identity of one stage's result: equal keys → the outputs can be reused.

    common : what every table of the run carries besides the stage's own parameters (the
        trial name in the ``trial`` column, the length unit in the unit metadata).
    """
    blob = json.dumps(
        {
            "stage": stage.name,
            "version": stage.version,
            "params": params,
            "inputs": dict(sorted(input_hashes.items())),
            "upstream": dict(sorted(upstream.items())),
            "common": dict(common or {}),
        },
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "dfpipe": __version__}
    for pkg in ("numpy", "scipy", "pandas", "pyarrow", "statsmodels", "opencv-python-headless"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def resolve_stages(registry: Mapping[str, Stage], requested: Iterable[str] | None) -> list[Stage]:
    """Requested stage names (None: all) closed over their upstream stages, in order."""
    names = list(registry)
    if requested is None:
        return [registry[n] for n in names]
    requested = list(requested)
    if not requested:
        raise TrialError(None, "--stages", f"no stage named (stages: {', '.join(names)})")
    want: set[str] = set()
    for n in requested:
        if n not in registry:
            hint = difflib.get_close_matches(n, names, n=1)
            extra = f"; did you mean {hint[0]!r}?" if hint else ""
            raise TrialError(
                None, "--stages", f"unknown stage {n!r}{extra} (stages: {', '.join(names)})"
            )
        stack = [n]
        while stack:
            s = stack.pop()
            if s not in want:
                want.add(s)
                stack.extend(registry[s].requires)
    return [registry[n] for n in names if n in want]


def _load_manifest(out_dir: Path, registry: Mapping[str, Stage]) -> dict[str, Any]:
    """The last run's manifest, its stage entries reduced to what can be trusted: entries
    of registered stages, with outputs among those the stage declares. Anything unreadable
    counts as no manifest (every stage then runs)."""
    try:
        man = json.loads((out_dir / MANIFEST).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    if not isinstance(man, dict) or not isinstance(man.get("stages", []), list):
        return {}
    stages = []
    for e in man.get("stages", []):
        if not isinstance(e, dict) or e.get("name") not in registry:
            continue
        declared = set(registry[e["name"]].outputs)
        outs = e.get("outputs", [])
        e["outputs"] = [n for n in outs if n in declared] if isinstance(outs, list) else []
        stages.append(e)
    man["stages"] = stages
    return man


def _outputs_intact(out_dir: Path, entry: Mapping[str, Any]) -> bool:
    hashes = entry.get("output_hashes", {})
    for name in entry.get("outputs", []):
        path = out_dir / name
        if not path.exists() or hashes.get(name) != file_sha256(path):
            return False
    return True


def _downstream(registry: Mapping[str, Stage], name: str) -> list[str]:
    """The stages that need ``name``, directly or through others, in registry order."""
    below = {name}
    for n, st in registry.items():  # registry order is a topological order
        if below & set(st.requires):
            below.add(n)
    return [n for n in registry if n in below and n != name]


def _remove_outputs(out_dir: Path, entry: Mapping[str, Any] | None) -> None:
    """Delete the files an earlier manifest entry lists as the stage's outputs (only those)."""
    for name in (entry or {}).get("outputs", []):
        (out_dir / name).unlink(missing_ok=True)


def _refresh(
    manifest: dict[str, Any],
    registry: Mapping[str, Stage],
    entries: Mapping[str, dict[str, Any]],
    previous: Mapping[str, dict[str, Any]],
) -> None:
    """The manifest's stage list and warnings from this run's entries; stages outside the
    plan keep their last record, so the manifest describes the folder."""
    manifest["stages"] = [
        entries.get(n) or previous[n] for n in registry if n in entries or n in previous
    ]
    manifest["warnings"] = [
        f"{e['name']}: {w}" for e in manifest["stages"] for w in e.get("warnings", [])
    ]


def _record_failure(
    out_dir: Path,
    manifest: dict[str, Any],
    registry: Mapping[str, Stage],
    stage: Stage,
    entries: dict[str, dict[str, Any]],
    previous: dict[str, dict[str, Any]],
    exc: Exception,
) -> None:
    """A stage raised: keep the folder consistent before the error propagates.

    The failed stage's outputs from an earlier run, and those of every stage that depends on
    it, no longer follow from the inputs: they are removed (dfpipe's own files only, as the
    manifest lists them), and the manifest records the failure.
    """
    _remove_outputs(out_dir, previous.get(stage.name))
    entries[stage.name] = {"name": stage.name, "status": "failed", "error": str(exc),
                           "outputs": []}  # fmt: skip
    for n in _downstream(registry, stage.name):
        _remove_outputs(out_dir, entries.pop(n, None) or previous.get(n))
        previous.pop(n, None)
    _refresh(manifest, registry, entries, previous)
    manifest["failed"] = stage.name
    if out_dir.exists():
        write_json(out_dir / MANIFEST, manifest)


def _run_stage(
    stage: Stage,
    config: TrialConfig,
    out_dir: Path,
    params: Mapping[str, Any],
    log: Callable[[str], None],
) -> dict[str, Any]:
    """Compute one stage and write its outputs atomically → the manifest entry's results."""
    ctx = Context(config, out_dir, log)
    t0 = time.perf_counter()
    result = stage.compute(ctx)
    produced = set(result.tables) | set(result.texts)
    if produced != set(stage.outputs):
        raise RuntimeError(
            f"stage {stage.name} returned {sorted(produced)}, declared {list(stage.outputs)}"
        )
    for name, text in result.texts.items():
        with atomic_write(out_dir / name) as tmp:
            tmp.write_text(text)
    for name, table in result.tables.items():
        df = table.df
        if "trial" not in df.columns:
            df = df.assign(trial=config.name)
            df = df[["trial", *table.df.columns]]
        write_table(
            out_dir / name, df, units=table.units, stage=stage.name,
            params={**params, **result.params},
        )  # fmt: skip
    seconds = time.perf_counter() - t0
    log(f"{stage.name}: done in {seconds:.2f} s → {', '.join(stage.outputs)}")
    return {
        "status": "run",
        "outputs": list(stage.outputs),
        "output_hashes": {n: file_sha256(out_dir / n) for n in stage.outputs},
        "seconds": round(seconds, 3),
        "summary": result.summary,
        "settled": result.params,
        "warnings": ctx.warnings,
    }


def run_trial(
    config: TrialConfig,
    registry: Mapping[str, Stage],
    out_dir: Path | None = None,
    *,
    force: bool = False,
    stages: Iterable[str] | None = None,
    log: Callable[[str], None] = _stderr,
) -> dict[str, Any]:
    """Validate the trial, then run its stages into ``out_dir`` (default TRIAL/dfpipe) → the
    manifest dict. Bad input raises ``TrialError`` before anything is written.

    force : recompute the requested stages (all, when none are named) even when their
        outputs are up to date; their upstream stages are still reused when they can be.
    Each input file is parsed once (``formats.parse_once``): validation and the stages
    share the parse, which is dropped when the run ends.
    """
    with parse_once():
        return _run_trial(config, registry, out_dir, force=force, stages=stages, log=log)


def _run_trial(
    config: TrialConfig,
    registry: Mapping[str, Stage],
    out_dir: Path | None,
    *,
    force: bool,
    stages: Iterable[str] | None,
    log: Callable[[str], None],
) -> dict[str, Any]:
    out_dir = Path(out_dir) if out_dir is not None else config.root / "dfpipe"
    plan = resolve_stages(registry, stages)
    # The whole trial is checked before any stage starts, so bad input leaves no output.
    for note in validate_trial(config):
        if note.startswith("note:"):  # advice; the inventory is for `dfpipe validate`
            log(note)
    requested = {s.name for s in plan} if stages is None else set(stages)
    previous = {e["name"]: e for e in _load_manifest(out_dir, registry).get("stages", [])}
    hashes = {config.rel(p): file_sha256(p) for p in config.input_files() if p.exists()}

    manifest: dict[str, Any] = {
        "trial": config.name,
        "trial_folder": str(config.root),
        "trial_toml_sha256": file_sha256(config.toml_path),
        "started": datetime.now(UTC).isoformat(timespec="seconds"),
        "versions": _versions(),
        "stages": [],
        "warnings": [],
    }
    keys: dict[str, str] = {}
    entries: dict[str, dict[str, Any]] = {}
    common = {"trial": config.name, "units": config.units}
    t_all = time.perf_counter()
    for stage in plan:
        params = stage.params(config)
        reason = stage.skip(config)
        ins = {config.rel(p): hashes.get(config.rel(p), "missing") for p in stage.inputs(config)}
        key = stage_key(stage, params, ins, {r: keys.get(r, "") for r in stage.requires}, common)
        keys[stage.name] = key
        entry: dict[str, Any] = {"name": stage.name, "key": key, "params": params, "inputs": ins}
        old = previous.get(stage.name)
        if reason is not None:
            # An earlier run's tables no longer describe this trial: remove them.
            _remove_outputs(out_dir, old)
            entry.update(status="skipped", reason=reason, outputs=[])
            log(f"{stage.name}: skipped ({reason})")
        elif (
            not (force and stage.name in requested)
            and old is not None
            and old.get("key") == key
            and old.get("status") in ("run", "reused")
            and _outputs_intact(out_dir, old)
        ):
            entry = {**old, "status": "reused"}
            log(f"{stage.name}: up to date, reused")
        else:
            log(f"{stage.name}: running")
            try:
                entry.update(_run_stage(stage, config, out_dir, params, log))
            except Exception as exc:
                _record_failure(out_dir, manifest, registry, stage, entries, previous, exc)
                raise
        entries[stage.name] = entry
        changed = old is None or old.get("key") != key
        if entry["status"] in ("run", "skipped") and changed:
            # Stages outside this plan built on the previous result are stale now.
            planned = {st.name for st in plan}
            for n in _downstream(registry, stage.name):
                if n not in planned and previous.get(n, {}).get("status") in ("run", "reused"):
                    _remove_outputs(out_dir, previous.pop(n))
                    manifest.setdefault("removed", []).append(n)
                    log(f"{n}: removed (it was built on the previous {stage.name}; run it again)")
        _refresh(manifest, registry, entries, previous)
        if entry["status"] != "skipped" or out_dir.exists():
            write_json(out_dir / MANIFEST, manifest)
    manifest["finished"] = datetime.now(UTC).isoformat(timespec="seconds")
    manifest["seconds"] = round(time.perf_counter() - t_all, 3)
    if out_dir.exists():
        write_json(out_dir / MANIFEST, manifest)
    return manifest
