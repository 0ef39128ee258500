"""Benchmark: `dfpipe batch` wall time with 1 and 2 workers, and the rerun that reuses.

    python workflows/bench_batch.py [--trials 10] [--frames 400] [--repeats 2]

Writes N synthetic small-arena trials (DLT-calibrated) to a temporary folder, then per
repeat: a fresh copy through ``dfpipe batch --jobs 1``, another fresh copy through
``--jobs 2``, and the second again (everything up to date: "reused"). Prints the times,
the speed-up of 2 workers (goal ≥ 1.7×), the rerun over the first run (goal ≤ 25 %) and
the machine's load average, which on a shared machine moves the numbers a lot.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dfpipe.pipeline.synth import make_trial, write_trial

# As a user's installed dfpipe runs: with its bytecode cached (see bench_run.py's _ENV); else
# each spawned worker compiles dfpipe's modules again, which --jobs 2 pays three times.
_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def _batch(trials: Path, out: Path, jobs: int) -> float:
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "dfpipe.pipeline.cli", "batch", str(trials), "--out", str(out)]
    subprocess.run([*cmd, "--jobs", str(jobs)], check=True, capture_output=True, env=_ENV)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "src"
        for k in range(args.trials):
            synth = make_trial(seed=k, calibration="dlt", n_frames=args.frames)
            write_trial(synth, src / f"flight-{k:02d}")
        for rep in range(args.repeats):
            times = {}
            for jobs in (1, 2):
                work = Path(tmp) / f"r{rep}-j{jobs}"
                shutil.copytree(src, work)
                times[jobs] = _batch(work, work.with_suffix(".ds"), jobs)
            rerun = _batch(work, work.with_suffix(".ds"), 2)
            load = os.getloadavg()
            print(
                f"repeat {rep}: {args.trials} trials × {args.frames} frames: --jobs 1 "
                f"{times[1]:.1f} s, --jobs 2 {times[2]:.1f} s (speed-up "
                f"{times[1] / times[2]:.2f}×, goal ≥ 1.7×); rerun {rerun:.1f} s = "
                f"{rerun / times[2]:.0%} of the first run (goal ≤ 25 %); load average "
                f"{load[0]:.1f} {load[1]:.1f} {load[2]:.1f} on {os.cpu_count()} cores"
            )


if __name__ == "__main__":
    main()
