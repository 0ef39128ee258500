"""Benchmark: `dfpipe report` on a 2,000-frame synthetic trial (goal ≤ 5 s).

    python workflows/bench_report.py [--frames 2000] [--repeats 3] [--keep DIR]

Makes a default small-arena trial (3 cameras, 39 markers, wand calibration), runs the
pipeline once (not timed), then times `dfpipe report TRIAL` as a fresh process each repeat
(so the imports are counted, as a user pays them), with the default two processes and with
--jobs 1, and the page alone in-process after a warm-up (one process). Prints wall time and
CPU time (of the command and its helper); CPU time is the steadier number on a shared
machine, and the load average before and after says how shared it was.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dfpipe.pipeline.cli import main as dfpipe
from dfpipe.pipeline.report import write_trial_report
from dfpipe.pipeline.synth import make_trial, write_trial


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--keep", help="make the trial in this folder (default: a temporary one)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        trial = Path(args.keep or tmp) / "bench-trial"
        write_trial(make_trial(seed=0, n_frames=args.frames), trial)
        assert dfpipe(["run", str(trial), "--quiet"]) == 0
        cmd = [sys.executable, "-m", "dfpipe.pipeline.cli", "report", str(trial)]
        # As a user's installed dfpipe runs: bytecode cached (see bench_run.py's _ENV).
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONWARNINGS"] = "ignore"
        load0 = os.getloadavg()[0]
        runs = {}
        for jobs in (2, 1):
            runs[jobs] = []
            for _ in range(args.repeats):
                c0, t0 = _child_cpu(), time.perf_counter()
                subprocess.run(
                    [*cmd, "--jobs", str(jobs)], check=True, stdout=subprocess.DEVNULL, env=env
                )
                runs[jobs].append((time.perf_counter() - t0, _child_cpu() - c0))
        write_trial_report(trial, jobs=1)  # warm-up: imports, font cache
        warm = []
        for _ in range(args.repeats):
            c0, t0 = time.process_time(), time.perf_counter()
            page = write_trial_report(trial, jobs=1)
            warm.append((time.perf_counter() - t0, time.process_time() - c0))
        size = page.stat().st_size / 1e6
    load = os.getloadavg()[0]
    print(
        f"report of a {args.frames}-frame trial (39 markers, 3 cameras), "
        f"load {load0:.1f} → {load:.1f} on {os.cpu_count()} cores:"
    )
    for label, r in (
        ("dfpipe report (new process, 2 jobs)", runs[2]),
        ("dfpipe report --jobs 1 (new process)", runs[1]),
        ("in-process, warm, 1 job", warm),
    ):
        wall = ", ".join(f"{w:.2f}" for w, _ in r)
        cpu = ", ".join(f"{c:.2f}" for _, c in r)
        print(f"  {label}: wall {wall} s; CPU {cpu} s")
    print(f"  page {size:.1f} MB; goal ≤ 5 s")


if __name__ == "__main__":
    main()
