"""The stage runner: plan, decide, run, record.

A stage is a plain function of a ``Context`` that returns tables; it never touches the
output folder itself. The runner

1. checks the requested stage names against the registry ("did you mean"),
2. closes the plan over each stage's upstream stages,
3. decides per stage (a pure function, ``stage_key``) whether the outputs on disk are up
   to date: same stage version, parameters, input-file hashes and upstream keys, and the
   outputs still hash as recorded → reused; otherwise run,
4. runs the rest as one transaction (``outdir``): under the output folder's lock, new
   tables go to a staging folder and enter the output folder with the new
   ``manifest.json`` only when every planned stage has finished, so a failed or killed
   run leaves the previous complete set as it was.

A stage whose inputs are absent from the trial (``skip`` returns a reason) is skipped
with that note in the manifest, not an error.
"""

from __future__ import annotations

import contextlib
import difflib
import hashlib
import json
import platform
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pandas as pd

from . import __version__
from .config import TrialConfig
from .errors import TrialError, printable
from .formats.cache import parse_once
from .fsguard import regular_size
from .io import (
    MAX_TABLE_BYTES,
    file_sha256,
    read_table,
    read_verified,
    write_parts,
    write_table,
)
from .outdir import FolderLock, Staging, output_folder, recover
from .parallel import release_memory
from .validate import validate_trial

__all__ = ["Context", "Stage", "StageResult", "Table", "run_trial", "stage_key"]

MANIFEST = "manifest.json"
MAX_MANIFEST_BYTES = 64 << 20  # a manifest is kilobytes; a larger "manifest" is not one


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
    # str: written as UTF-8; bytes, or a list or iterator of parts: as they are (an
    # iterator's parts are written and dropped as they come, never all held at once)
    texts: dict[str, str | bytes | Iterable[bytes | memoryview]] = field(default_factory=dict)


@dataclass
class Context:
    """What a stage sees: the trial, its upstream tables, and a sink for warnings."""

    config: TrialConfig
    out_dir: Path
    log: Callable[[str], None]
    warnings: list[str] = field(default_factory=list)
    # table → (file, sha256): the runner's record of this run's upstream tables (staged or
    # reused); None reads ``out_dir`` by name (library use outside a run).
    sources: Mapping[str, tuple[Path, str]] | None = None
    _cache: dict[tuple[str, tuple[str, ...] | None], pd.DataFrame] = field(default_factory=dict)

    def table(
        self, name: str, columns: Iterable[str] | None = None, *, keep: bool = True
    ) -> pd.DataFrame:
        """An upstream stage's output table (read once, then cached). In a run it is parsed
        from bytes checked against the hash recorded when it was written or reused, so it
        is the table the manifest names, never one another process put there since.

        columns : only these (a stage that needs the numbers of points3d need not hold its
        millions of marker names). keep : False for a large table read once (not cached:
        its memory goes when the stage drops it).
        """
        key = (name, None if columns is None else tuple(columns))
        if key in self._cache:
            return self._cache[key]
        table = self._read(name, key)
        if keep:
            self._cache[key] = table
        return table

    def _read(self, name: str, key: tuple[str, tuple[str, ...] | None]) -> pd.DataFrame:
        cols = None if key[1] is None else list(key[1])
        if self.sources is None:
            return read_table(self.out_dir / name, columns=cols)
        if name not in self.sources:
            raise TrialError(self.out_dir / name, None, "not written by an upstream stage")
        return read_verified(*self.sources[name], columns=cols)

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
    """Versions of Python, dfpipe and the libraries it computes with.

    From the modules themselves (a run has imported them all, and the statsmodels package
    itself is light), not from ``importlib.metadata``, which scans the installed
    distributions (~20 ms of every run). OpenCV's is the library's version (the wheel adds
    a build number: opencv-python-headless 5.1.0.95 holds OpenCV 5.1.0)."""
    import importlib

    out = {"python": platform.python_version(), "dfpipe": __version__}
    for key, module in _VERSIONED:
        try:
            out[key] = str(importlib.import_module(module).__version__)
        except (ImportError, AttributeError):
            out[key] = "not installed"
    return out


_VERSIONED = (
    ("numpy", "numpy"),
    ("scipy", "scipy"),
    ("pandas", "pandas"),
    ("pyarrow", "pyarrow"),
    ("statsmodels", "statsmodels"),
    ("opencv", "cv2"),
)


def _stderr(msg: str) -> None:
    print(printable(msg), file=sys.stderr, flush=True)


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
    of registered stages, with outputs among those the stage declares, each with a recorded
    hash. Anything unreadable or of the wrong shape (a symlink, a FIFO, ``"output_hashes":
    null``, a list where a table belongs) counts as no entry; no manifest at all means every
    stage runs."""
    path = out_dir / MANIFEST
    size = regular_size(path)
    if size is None or size > MAX_MANIFEST_BYTES:
        return {}
    try:
        man = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        return {}
    if not isinstance(man, dict) or not isinstance(man.get("stages", []), list):
        return {}
    stages = []
    for e in man.get("stages", []):
        if not isinstance(e, dict) or e.get("name") not in registry:
            continue
        declared = set(registry[e["name"]].outputs)
        outs = e.get("outputs", [])
        hashes = e.get("output_hashes", {})
        if not isinstance(outs, list) or not isinstance(hashes, dict):
            continue
        e["outputs"] = [n for n in outs if isinstance(n, str) and n in declared]
        e["output_hashes"] = {
            n: h for n, h in hashes.items() if n in e["outputs"] and isinstance(h, str)
        }
        if not isinstance(e.get("key"), str) or not isinstance(e.get("status"), str):
            e["status"] = "unknown"  # not reusable; its outputs are still dfpipe's own
        warnings = e.get("warnings", [])
        if not isinstance(warnings, list) or not all(isinstance(w, str) for w in warnings):
            e["warnings"] = []
        stages.append(e)
    man["stages"] = stages
    return man


def _outputs_intact(out_dir: Path, entry: Mapping[str, Any]) -> bool:
    """Every output of the entry is a regular file (not a symlink, FIFO or device: those are
    never opened) that hashes as recorded."""
    hashes = entry.get("output_hashes", {})
    for name in entry.get("outputs", []):
        path = out_dir / name
        size = regular_size(path)
        if size is None or size > MAX_TABLE_BYTES or name not in hashes:
            return False
        if hashes[name] != file_sha256(path):
            return False
    return True


def _downstream(registry: Mapping[str, Stage], name: str) -> list[str]:
    """The stages that need ``name``, directly or through others, in registry order."""
    below = {name}
    for n, st in registry.items():  # registry order is a topological order
        if below & set(st.requires):
            below.add(n)
    return [n for n in registry if n in below and n != name]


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


def _record(entries: Iterable[Mapping[str, Any]]) -> list[tuple]:
    """What a manifest says about the folder's files (not when or how fast): equal records
    of the last and this run mean nothing to write."""
    return [
        (
            e.get("name"),
            e.get("status") == "skipped",
            e.get("key"),
            tuple(e.get("outputs", [])),
            json.dumps(e.get("output_hashes", {}), sort_keys=True),
        )
        for e in entries
    ]


def _run_stage(
    stage: Stage,
    config: TrialConfig,
    out_dir: Path,
    staging: Staging,
    sources: dict[str, tuple[Path, str]],
    params: Mapping[str, Any],
    log: Callable[[str], None],
) -> dict[str, Any]:
    """Compute one stage and write its outputs into the staging folder → the manifest
    entry's results. ``sources`` (table → where it is and its hash) gains the outputs."""
    ctx = Context(config, out_dir, log, sources=sources)
    t0 = time.perf_counter()
    result = stage.compute(ctx)
    produced = set(result.tables) | set(result.texts)
    if produced != set(stage.outputs):
        raise RuntimeError(
            f"stage {stage.name} returned {sorted(produced)}, declared {list(stage.outputs)}"
        )
    hashes: dict[str, str] = {}
    for name in list(result.texts):
        text = result.texts.pop(name)  # freed once written (xyzpts.csv can be 220 MB)
        parts = (
            [text.encode()]
            if isinstance(text, str)
            else [text]
            if isinstance(text, bytes)
            else text
        )
        hashes[name] = write_parts(staging.path(name), parts)
        del text, parts
    for name in list(result.tables):
        table = result.tables.pop(name)  # freed once written
        df = table.df
        hashes[name] = write_table(
            staging.path(name), df, units=table.units, stage=stage.name,
            params={**params, **result.params},
            constants=None if "trial" in df.columns else {"trial": config.name},
        )  # fmt: skip
        del table, df
    for name in stage.outputs:
        sources[name] = (staging.path(name), hashes[name])
    seconds = time.perf_counter() - t0
    log(f"{stage.name}: done in {seconds:.2f} s → {', '.join(stage.outputs)}")
    return {
        "status": "run",
        "outputs": list(stage.outputs),
        "output_hashes": {n: hashes[n] for n in stage.outputs},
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

    The run is a transaction (``outdir``): it holds the folder's lock (``FolderBusy`` when
    another run has it), stages every new file apart and commits them together at the end,
    so until then, and whatever fails, the folder keeps the previous complete set. A run
    that changes nothing writes nothing (it succeeds in a read-only folder).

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
    out_dir = output_folder(config.root, out_dir)
    plan = resolve_stages(registry, stages)
    # The whole trial is checked before any stage starts, so bad input leaves no output.
    for note in validate_trial(config):
        if note.startswith("note:"):  # advice; the inventory is for `dfpipe validate`
            log(note)
    release_memory()  # the parsers' scratch (the parses themselves stay in the memo)
    hashes = {config.rel(p): file_sha256(p) for p in config.input_files() if p.exists()}
    made = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        with FolderLock(out_dir, log):
            recover(out_dir, log)
            staging = Staging(out_dir)
            try:
                return _transaction(config, registry, out_dir, plan, stages, force, hashes,
                                    staging, log)  # fmt: skip
            finally:
                staging.discard()
    finally:
        if made:  # a run that committed nothing leaves no trace, not even the folder
            with contextlib.suppress(OSError):
                out_dir.rmdir()


def _keyed(
    config: TrialConfig, plan: Iterable[Stage], hashes: Mapping[str, str]
) -> Iterator[tuple[Stage, dict[str, Any], str | None, dict[str, str], str]]:
    """(stage, params, skip reason or None, input hashes, key) of each planned stage, in
    order; hashes : sha256 of the trial's input files by their trial-relative name."""
    keys: dict[str, str] = {}
    common = {"trial": config.name, "units": config.units}
    for stage in plan:
        params = stage.params(config)
        ins = {config.rel(p): hashes.get(config.rel(p), "missing") for p in stage.inputs(config)}
        key = stage_key(stage, params, ins, {r: keys.get(r, "") for r in stage.requires}, common)
        keys[stage.name] = key
        yield stage, params, stage.skip(config), ins, key


def _reusable(out_dir: Path, stage: Stage, key: str, old: Mapping[str, Any] | None) -> bool:
    """Whether the last run's entry of the stage stands for this run's result."""
    return (
        old is not None
        and old.get("key") == key
        and old.get("status") in ("run", "reused")
        and set(old["outputs"]) == set(stage.outputs)
        and _outputs_intact(out_dir, old)
    )


def up_to_date(
    config: TrialConfig, registry: Mapping[str, Stage], out_dir: Path | None = None
) -> dict[str, Any] | None:
    """The last manifest when ``run_trial(config, registry, out_dir)`` would reuse (or skip)
    every stage and change no file, else None.

    A cheap look (input and output hashes, no validation, no lock) for batch drivers, which
    need not start a worker for such a trial. Only a run by the same dfpipe version counts:
    a newer one may check the inputs differently.
    """
    out_dir = output_folder(config.root, out_dir)
    man = _load_manifest(out_dir, registry)
    versions = man.get("versions")
    if not isinstance(versions, dict) or versions.get("dfpipe") != __version__:
        return None
    previous = {e["name"]: e for e in man.get("stages", [])}
    hashes = {config.rel(p): file_sha256(p) for p in config.input_files() if p.exists()}
    plan = resolve_stages(registry, None)
    if set(previous) != {st.name for st in plan}:
        return None
    for stage, _params, reason, _ins, key in _keyed(config, plan, hashes):
        old = previous[stage.name]
        if reason is not None:
            if old.get("status") != "skipped" or old.get("key") != key or old.get("outputs"):
                return None
        elif not _reusable(out_dir, stage, key, old):
            return None
    return man


def _transaction(
    config: TrialConfig,
    registry: Mapping[str, Stage],
    out_dir: Path,
    plan: list[Stage],
    stages: Iterable[str] | None,
    force: bool,
    hashes: Mapping[str, str],
    staging: Staging,
    log: Callable[[str], None],
) -> dict[str, Any]:
    """The stages of one run, under the folder's lock; commits what changed."""
    requested = {s.name for s in plan} if stages is None else set(stages)
    last = _load_manifest(out_dir, registry).get("stages", [])
    previous = {e["name"]: e for e in last}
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
    sources: dict[str, tuple[Path, str]] = {}  # table → (file, sha256) for ctx.table
    remove: set[str] = set()  # outputs of the last run that no longer follow from the trial
    t_all = time.perf_counter()
    for stage, params, reason, ins, key in _keyed(config, plan, hashes):
        keys[stage.name] = key
        entry: dict[str, Any] = {"name": stage.name, "key": key, "params": params, "inputs": ins}
        old = previous.get(stage.name)
        if reason is not None:
            # An earlier run's tables no longer describe this trial: remove them.
            remove.update((old or {}).get("outputs", []))
            entry.update(status="skipped", reason=reason, outputs=[])
            log(f"{stage.name}: skipped ({reason})")
        elif not (force and stage.name in requested) and _reusable(out_dir, stage, key, old):
            entry = {**old, "status": "reused"}
            for n in old["outputs"]:
                sources[n] = (out_dir / n, old["output_hashes"][n])
            log(f"{stage.name}: up to date, reused")
        else:
            log(f"{stage.name}: running")
            entry.update(_run_stage(stage, config, out_dir, staging, sources, params, log))
            release_memory()
        entries[stage.name] = entry
        changed = old is None or old.get("key") != key
        if entry["status"] in ("run", "skipped") and changed:
            # Stages outside this plan built on the previous result are stale now.
            planned = {st.name for st in plan}
            for n in _downstream(registry, stage.name):
                if n not in planned and previous.get(n, {}).get("status") in ("run", "reused"):
                    remove.update(previous.pop(n).get("outputs", []))
                    manifest.setdefault("removed", []).append(n)
                    log(f"{n}: removed (it was built on the previous {stage.name}; run it again)")
    _refresh(manifest, registry, entries, previous)
    manifest["finished"] = datetime.now(UTC).isoformat(timespec="seconds")
    manifest["seconds"] = round(time.perf_counter() - t_all, 3)
    if staging.files or remove or _record(manifest["stages"]) != _record(last):
        staging.commit(manifest, remove)
        return manifest
    # Every output is as the last manifest says: the new one only says "reused". A folder
    # that cannot take it (read-only, full) keeps the last one, which is as true.
    try:
        staging.commit(manifest, remove)
    except OSError as exc:
        staging.discard()
        log(f"note: everything up to date; manifest.json left as it was ({exc.strerror})")
    return manifest
