"""QA report pages (``dfpipe report``) and reprojection overlays (``dfpipe overlay``).

Needs the optional extra ``dfpipe[report]`` (matplotlib), imported only when a page is built.
"""

from __future__ import annotations

from pathlib import Path

from .figures import INSTALL_HINT, MissingMatplotlib

__all__ = ["INSTALL_HINT", "MissingMatplotlib", "is_dataset", "write_trial_report"]

TRIALS = "trials.parquet"  # a dataset's table of trials (spec "Many trials: one dataset")


def is_dataset(path: str | Path) -> bool:
    """Whether ``path`` is a dataset (holds trials.parquet) rather than a trial.

    Here, not in ``report.dataset``: ``dfpipe report TRIAL`` asks it before the trial's
    helper process starts, and importing ``report.dataset`` (pandas, the page's code) first
    kept the helper from overlapping its imports with this process's.
    """
    return (Path(path) / TRIALS).is_file()


def write_trial_report(
    trial: str | Path, out: str | Path | None = None, *, jobs: int | None = None
) -> Path:
    """Write ``report.html`` into the trial's output folder and return its path.

    trial : the trial folder (with trial.toml), or an output folder itself (holding
    manifest.json; the reprojection and wand figures then need trial.toml and are skipped).
    out : the trial's output folder when not TRIAL/dfpipe.
    jobs : processes drawing the figures, 1 or 2 (default ``helper.default_jobs()``: 2 when
    a second core is idle). The page is the same either way.

    With two, the helper process starts before this one imports pandas and the page's
    code, so both processes' imports overlap (``report.helper``).
    """
    from . import helper

    h = helper.start(trial, out, jobs)
    try:
        from .trial import write_trial_report as write
    except BaseException:
        if h is not None:
            h.stop()
        raise
    return write(trial, out, jobs=jobs, helper=h if h is not None else False)
