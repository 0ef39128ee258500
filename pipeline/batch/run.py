"""``dfpipe batch``: many trials through ``run_trial`` into one dataset.

Each trial runs in its own output folder (TRIAL/dfpipe, reused when up to date) in a
worker — a local process pool by default, or Dask (a ``LocalCluster``, or an existing
scheduler) — which then copies its tables into the dataset's partitions (``dataset.py``).
The parent finds the trials, refuses duplicate names before anything runs, makes the rows
of trials that need no work itself (``reused_row``: no worker starts for them), reports
progress, removes the partitions of trials that failed or are no longer in the batch, and
writes ``trials.parquet``. A failing trial is recorded with its error; the others go on.
"""

from __future__ import annotations

import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import TrialError
from ..parallel import capped_threads, process_pool
from . import dataset as dset

__all__ = ["BatchResult", "find_trials", "run_batch"]


@dataclass(frozen=True)
class BatchResult:
    """rows : one dict per trial (the trials.parquet columns); dataset : its folder."""

    rows: list[dict[str, Any]]
    dataset: Path

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["status"] == "failed"]


def find_trials(paths: Iterable[str | Path]) -> list[Path]:
    """Trial folders: each path that holds trial.toml, else every folder below it that does
    (sorted; output folders named ``dfpipe`` are not searched). A path that is neither a
    folder nor a trial.toml raises TrialError."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_file() and p.name == "trial.toml":
            out.append(p.parent.resolve())
        elif (p / "trial.toml").is_file():
            out.append(p.resolve())
        elif p.is_dir():
            found = sorted(
                t.parent.resolve() for t in p.rglob("trial.toml") if "dfpipe" not in t.parts[:-1]
            )
            if not found:
                raise TrialError(p, None, "no trial folder (holding trial.toml) below it")
            out += found
        else:
            raise TrialError(p, None, "not a trial folder (no trial.toml) nor a folder of trials")
    seen: set[Path] = set()
    return [t for t in out if not (t in seen or seen.add(t))]


def _name(trial: Path) -> str:
    """The trial's name as run_trial will use it; the folder's when trial.toml is broken (its
    error is then the trial's failure)."""
    from ..config import load_trial

    try:
        return load_trial(trial).name
    except TrialError:
        return trial.name


def _n_frames(out_dir: Path) -> int | None:
    import pyarrow.parquet as pq

    for name in ("body.parquet", "points3d.parquet"):
        f = out_dir / name
        if f.is_file():
            if name == "body.parquet":
                return pq.ParquetFile(f).metadata.num_rows
            return len(set(pq.read_table(f, columns=["frame"])["frame"].to_pylist()))
    return None


def _wingbeat_hz(manifest: dict[str, Any]) -> float | None:
    for e in reversed(manifest.get("stages", [])):
        hz = (e.get("settled") or {}).get("wingbeat_hz_used") or (e.get("summary") or {}).get(
            "wingbeat_hz"
        )
        if hz:
            return float(hz)
    return None


def process_trial(trial: str, dataset: str, previous: dict[str, str]) -> dict[str, Any]:
    """One trial, in a worker: run it, copy its tables → its trials.parquet row, plus
    ``_sources`` (table → source sha256) for the reuse state. Never raises for the trial's
    own trouble: the row then has status "failed" and the error."""
    from ..startup import heavy_imports

    with heavy_imports():
        from ..config import load_trial
        from ..runner import run_trial
        from ..stages import REGISTRY

    t0 = time.perf_counter()
    row: dict[str, Any] = {"trial": Path(trial).name, "path": trial, "dfpipe_version": __version__}
    try:
        cfg = load_trial(trial)
        row.update(trial=cfg.name, fps=float(cfg.fps))
        manifest = run_trial(cfg, REGISTRY, log=lambda m: None)
        out_dir = cfg.root / "dfpipe"
        sources, changed = dset.write_partitions(Path(dataset), cfg.name, out_dir, previous)
        reused = all(e.get("status") in ("reused", "skipped") for e in manifest["stages"])
        row.update(
            status="reused" if reused and not changed else "ok",
            n_frames=_n_frames(out_dir),
            wingbeat_hz=_wingbeat_hz(manifest),
            _sources=sources,
        )
    except Exception as exc:  # a trial's failure is its row, not the batch's end
        msg = str(exc) if isinstance(exc, TrialError) else f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, TrialError):
            tb = traceback.extract_tb(exc.__traceback__)
            if tb:
                msg += f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})"
        row.update(status="failed", error=msg)
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


def reused_row(trial: str, dataset: str, previous: dict[str, str]) -> dict[str, Any] | None:
    """The trials.parquet row of a trial that needs no work, or None.

    No work: ``run_trial`` would reuse every stage (``runner.up_to_date``) and each of
    its tables is the one its partition was copied from (``previous``: table → sha256,
    with the partition still there). Looked at in the parent, so a rerun of a finished
    batch starts no worker; anything unreadable or odd means "not known": the worker
    decides, and words any error.
    """
    if not previous:  # never copied into this dataset: a worker runs it (and the parent
        return None  # need not import the stages to find that out)
    from ..config import load_trial
    from ..runner import up_to_date
    from ..stages import REGISTRY

    t0 = time.perf_counter()
    try:
        cfg = load_trial(trial)
        man = up_to_date(cfg, REGISTRY)
        if man is None:
            return None
        out_dir = cfg.root / "dfpipe"
        hashes = {}
        for e in man["stages"]:
            hashes.update(e.get("output_hashes", {}))
        tables = {t: hashes.get(f"{t}.parquet") for t in dset.TABLES}
        tables = {t: h for t, h in tables.items() if h is not None}
        if tables != previous:
            return None
        if not all(dset.partition_path(Path(dataset), t, cfg.name).is_file() for t in tables):
            return None
        row = {
            "trial": cfg.name,
            "path": str(trial),
            "dfpipe_version": __version__,
            "fps": float(cfg.fps),
            "status": "reused",
            "n_frames": _n_frames(out_dir),
            "wingbeat_hz": _wingbeat_hz(man),
            "_sources": tables,
        }
    except Exception:  # any doubt: the worker runs the trial and says why
        return None
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


class _Progress:
    """done / failed / left on stderr, one line per finished trial."""

    def __init__(self, total: int, log: Callable[[str], None]) -> None:
        self.total, self.done, self.failed, self.log = total, 0, 0, log

    def __call__(self, row: dict[str, Any]) -> None:
        if row["status"] == "failed":
            self.failed += 1
        else:
            self.done += 1
        left = self.total - self.done - self.failed
        note = f": {row['error']}" if row["status"] == "failed" else ""
        self.log(
            f"[{self.done} done, {self.failed} failed, {left} left] {row['trial']} "
            f"{row['status']} ({row['seconds']:.1f} s){note}"
        )


def _pool(jobs, tasks, progress) -> list[dict[str, Any]]:
    rows = []
    if jobs == 1:
        for args in tasks:
            rows.append(process_trial(*args))
            progress(rows[-1])
        return rows
    with process_pool(jobs) as ex:
        pending = {ex.submit(process_trial, *a) for a in tasks}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                rows.append(f.result())
                progress(rows[-1])
    return rows


def _dask(jobs, scheduler, tasks, progress) -> list[dict[str, Any]]:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise TrialError(
            None, "--dask", "Dask is not installed: pip install 'dfpipe[dask]'"
        ) from exc
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(
            n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None
        )
        client = Client(cluster)
    else:
        client = Client(scheduler)
    rows = []
    try:
        futures = [client.submit(process_trial, *a, pure=False) for a in tasks]
        for f in as_completed(futures):
            rows.append(f.result())
            progress(rows[-1])
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return rows


def run_batch(
    trials: Sequence[str | Path],
    out: str | Path,
    *,
    jobs: int = 1,
    dask: bool = False,
    scheduler: str | None = None,
    log: Callable[[str], None] | None = None,
) -> BatchResult:
    """Run every trial found under ``trials`` into the dataset ``out`` (see module doc).

    jobs : worker processes (local pool or LocalCluster); dask : use a Dask LocalCluster;
    scheduler : address of an existing Dask scheduler (implies Dask). Duplicate trial names
    raise TrialError naming both folders before anything runs.
    """
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    if jobs < 1:
        raise TrialError(None, "--jobs", f"must be at least 1, got {jobs}")
    dataset = Path(out).resolve()
    if dataset.exists() and not dataset.is_dir():
        raise TrialError(dataset, "--out", "exists and is not a folder")
    folders = find_trials(trials)
    by_name: dict[str, Path] = {}
    for f in folders:
        n = _name(f)
        if n in by_name:
            raise TrialError(
                f / "trial.toml",
                "[trial] name",
                f"trial name {n!r} is also the name of {by_name[n]}: names must be unique "
                "within a dataset (set [trial] name in one of them)",
            )
        by_name[n] = f
    dataset.mkdir(parents=True, exist_ok=True)
    state = dset.read_state(dataset)
    prev_sources = state.get("trials", {}) if isinstance(state.get("trials"), dict) else {}
    tasks = [
        (str(f), str(dataset), (prev_sources.get(n) or {}).get("sources", {}))
        for n, f in by_name.items()
    ]
    progress = _Progress(len(tasks), log)
    log(f"batch: {len(tasks)} trials → {dataset}")
    rows, todo = [], []
    for args in tasks:  # up-to-date trials need no worker (their rows are made here)
        row = reused_row(*args)
        if row is None:
            todo.append(args)
        else:
            rows.append(row)
            progress(row)
    with capped_threads():  # Dask's workers too
        if todo and (dask or scheduler):
            rows += _dask(jobs, scheduler, todo, progress)
        elif todo:
            rows += _pool(jobs, todo, progress)
    order = {n: i for i, n in enumerate(by_name)}
    rows.sort(key=lambda r: order.get(r["trial"], len(order)))
    new_state: dict[str, Any] = {}
    for r in rows:
        sources = r.pop("_sources", None)
        if r["status"] == "failed":
            # Its tables no longer follow from its inputs: no partitions (see README).
            dset.remove_partitions(dataset, r["trial"])
        else:
            new_state[r["trial"]] = {"path": r["path"], "sources": sources or {}}
    for gone in dset.partition_trials(dataset) - set(new_state):
        dset.remove_partitions(dataset, gone)  # trials no longer in the batch
    dset.write_trials(dataset, rows, {"trials": new_state})
    n_failed = sum(r["status"] == "failed" for r in rows)
    log(f"batch: {len(rows) - n_failed} trials in {dataset}, {n_failed} failed")
    return BatchResult(rows, dataset)
