"""The helper process of a trial's page: draws some of its sections beside the page's process.

    python -m dfpipe.pipeline.report.helper TRIAL OUT SECTION,SECTION,...

TRIAL and OUT as ``write_trial_report`` takes them (OUT empty: the default). It is started
first (``start``), imports what its sections need while the page's process imports its own,
then waits for a line "go" on stdin, which the page's process sends once it holds the
output folder's lock, and only then reads the tables. It writes the sections as JSON on
stdout, [{"name", "toc", "sections", "data"}, ...] in the order asked, and exits 1 on any
failure (the page's process then draws them itself). This module imports nothing heavy.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

__all__ = ["HELPER_SECTIONS", "Helper", "default_jobs", "start"]

# The wing angles and the ensembles: they share one figure (figures.reusing_figures), and
# are 45 % of the page's drawing, as the helper starts drawing later: it imports as much
# as the page's process and scipy.interpolate for phase_average (which imports all of
# scipy.optimize, 0.5–1 s), which the page's process then never imports.
HELPER_SECTIONS = ("_sec_wings", "_sec_wingbeats")
TIMEOUT_S = 600.0  # a helper that has not answered by then is taken for stuck


class Helper:
    """The helper process for one page (see the module doc)."""

    def __init__(self, trial: str | Path, out: str | Path | None) -> None:
        cmd = [sys.executable, "-m", "dfpipe.pipeline.report.helper", str(trial)]
        cmd += [str(out) if out else "", ",".join(HELPER_SECTIONS)]
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL
        )

    def go(self) -> None:
        """Let it read the tables (the caller holds the output folder's lock)."""
        try:
            self.proc.stdin.write(b"go\n")
            self.proc.stdin.flush()
        except OSError:  # it has died: result() says so
            pass

    def result(self) -> list[dict[str, Any]] | None:
        """Its sections, or None when it failed (the caller then draws them)."""
        try:
            out, _ = self.proc.communicate(timeout=TIMEOUT_S)
        except (OSError, subprocess.TimeoutExpired):  # stuck: the caller draws them
            self.stop()
            return None
        if self.proc.returncode != 0:
            return None
        try:
            return json.loads(out)
        except ValueError:
            return None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None and not f.closed:
                f.close()


def default_jobs() -> int:
    """2 when this process may run on two cores or more and one of them is idle (the load
    average of the last minute is at most cores − 1), else 1.

    On a busy machine a helper only adds its imports (about 1.5 s of CPU) to the work: the
    two processes then took 8–9 s where one took 5.3 s (2,000 frames, 2 cores, load 2.6).
    """
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except OSError:  # not available here
        load = 0.0
    return 2 if cores >= 2 and load <= cores - 1 else 1


def start(trial: str | Path, out: str | Path | None, jobs: int | None) -> Helper | None:
    """A helper for the page of ``trial`` when ``jobs`` (default ``default_jobs()``) is 2."""
    return Helper(trial, out) if (jobs or default_jobs()) > 1 else None


def main(argv: list[str]) -> int:
    trial, out, names = argv
    # Imports first, while the page's process does its own.
    from ..analysis import phase_average  # noqa: F401  (scipy.interpolate)
    from . import figures
    from .trial import _draw, _resolve, load_tables

    figures.Figure(1, 1)  # matplotlib and its Agg canvas
    if sys.stdin.readline().strip() != "go":
        return 1  # the page's process did not get the lock, or went away
    cfg, out_dir = _resolve(trial, out or None)
    parts = _draw(load_tables(out_dir, cfg), names.split(","))
    sys.stdout.write(json.dumps(parts, allow_nan=False, separators=(",", ":")))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except Exception:  # reported by the page's process, which draws these sections again
        sys.exit(1)
