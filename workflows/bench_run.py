"""Benchmark: one trial end to end, its start-up, and the tracks reader (issue 11, speed).

    python workflows/bench_run.py [--frames 2000 10000 100000] [--repeats 1] [--keep DIR]

For each frame count, ``dfpipe synth`` writes the standard synthetic trial (small arena,
seed 0) into a temporary folder (or DIR), then ``dfpipe run TRIAL --force --quiet`` runs
in a subprocess: its wall time (start-up included), CPU time and peak RSS (the child's
``ru_maxrss``), and the stage seconds of its manifest. Then:

- start-up: wall time of ``dfpipe --help`` and of ``python -c "import dfpipe.pipeline.cli"``
  (and, for reference, of importing everything ``run`` needs, and of importing only the
  libraries it computes with: the floor under the latter);
- reader: ``read_xypts`` against ``pandas.read_csv(path, dtype=float)`` on the largest
  trial's tracks file, each in its own subprocess (wall, CPU, peak RSS over the imports).

Goals (2-core reference machine): 2,000 frames ≤ 2.5 s wall, imports ≤ 0.5 s, 100,000
frames ≤ 25 s and ≤ 1 GB peak RSS, time and memory linear in frames, the reader within
1.5× of pandas' time and memory. Timings depend on the machine's load: the script prints
``os.getloadavg()`` beside each measurement; repeat when the load is low.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_CHILD = """
import resource, sys, time
t0 = time.perf_counter()
r0 = resource.getrusage(resource.RUSAGE_SELF)
{body}
r1 = resource.getrusage(resource.RUSAGE_SELF)
print(time.perf_counter() - t0, (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime),
      r0.ru_maxrss, r1.ru_maxrss)
"""


# The children run as a user's installed dfpipe does: with its modules' bytecode cached.
# Some shells (CI images, sandboxes) set PYTHONDONTWRITEBYTECODE=1, which makes every process
# compile dfpipe's ~60 modules from source again (≈ 0.45 s of start-up on the reference
# machine); the first child then writes the cache.
_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def _load() -> str:
    return f"load {os.getloadavg()[0]:.2f}"


def _timed(cmd: list[str]) -> tuple[float, float, float]:
    """Run cmd; (wall s, CPU s of the child, peak RSS MB of the child)."""
    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=_ENV)
        _, status, ru = os.wait4(proc.pid, 0)  # the child's own rusage (ru_maxrss in KB)
        wall = time.perf_counter() - t0
        code = os.waitstatus_to_exitcode(status)
        if code != 0:
            err.seek(0)
            text = err.read().decode(errors="replace")
            raise RuntimeError(f"{' '.join(cmd)} failed ({code}):\n{text[-2000:]}")
    return wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024


def _dfpipe() -> list[str]:
    return [sys.executable, "-m", "dfpipe.pipeline.cli"]


def _child(body: str) -> tuple[float, float, float, float]:
    """Run body in a fresh interpreter: (wall s, CPU s, RSS MB before, peak RSS MB)."""
    out = subprocess.run(
        [sys.executable, "-c", _CHILD.format(body=body)],
        capture_output=True,
        text=True,
        check=True,
        env=_ENV,
    )
    wall, cpu, r0, r1 = (float(x) for x in out.stdout.split()[-4:])
    return wall, cpu, r0 / 1024, r1 / 1024


def bench_run(root: Path, frames: int, repeats: int) -> Path:
    trial = root / f"T{frames}"
    if not (trial / "trial.toml").exists():
        t0 = time.perf_counter()
        subprocess.run(
            [*_dfpipe(), "synth", str(trial), "--frames", str(frames)],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        print(f"synth {frames} frames: {time.perf_counter() - t0:.1f} s")
    for _ in range(repeats):
        load = _load()
        wall, cpu, rss = _timed([*_dfpipe(), "run", str(trial), "--force", "--quiet"])
        man = json.loads((trial / "dfpipe" / "manifest.json").read_text())
        stages = ", ".join(f"{s['name']} {s.get('seconds', 0):.2f}" for s in man["stages"])
        print(
            f"run {frames:>7} frames: wall {wall:6.2f} s, CPU {cpu:6.2f} s, peak RSS "
            f"{rss:6.0f} MB ({stages} s; {load})"
        )
    return trial


# The libraries a wand-calibrated trial's run computes with, and nothing of dfpipe: the
# floor under the imports of run.
_LIBRARIES = (
    "import numpy, pandas, pyarrow.csv, pyarrow.parquet, cv2, scipy.fft, scipy.interpolate, "
    "scipy.optimize, scipy.sparse, scipy.spatial.transform"
)


def bench_startup(repeats: int) -> None:
    for _ in range(max(repeats, 2)):
        load = _load()
        help_wall, _, _ = _timed([*_dfpipe(), "--help"])
        imp = _child("import dfpipe.pipeline.cli")
        full = _child("import dfpipe.pipeline.runner, dfpipe.pipeline.stages")
        libs = _child(_LIBRARIES)
        print(
            f"start-up: dfpipe --help {help_wall:.2f} s wall; import dfpipe.pipeline.cli "
            f"{imp[0]:.3f} s; imports of run (runner, stages) {full[0]:.2f} s, of which the "
            f"libraries alone (numpy, pandas, pyarrow, cv2, scipy) {libs[0]:.2f} s ({load})"
        )


def bench_reader(path: Path, repeats: int) -> None:
    bodies = {
        "pandas.read_csv": (
            f"import numpy as np, pandas as pd\nt0 = time.perf_counter()\n"
            f"r0 = resource.getrusage(resource.RUSAGE_SELF)\n"
            f"x = pd.read_csv({str(path)!r}, dtype=np.float64)"
        ),
        "read_xypts": (
            "from dfpipe.pipeline.pointfiles import read_xypts\nt0 = time.perf_counter()\n"
            f"r0 = resource.getrusage(resource.RUSAGE_SELF)\nx = read_xypts({str(path)!r}, 3)"
        ),
    }
    size = path.stat().st_size / 1e6
    for _ in range(repeats):
        load = _load()
        res = {k: _child(v) for k, v in bodies.items()}
        (pw, pc, p0, p1), (dw, dc, d0, d1) = res["pandas.read_csv"], res["read_xypts"]
        print(
            f"reader, {path.name} ({size:.0f} MB): pandas.read_csv {pw:.2f} s wall / {pc:.2f} s "
            f"CPU / +{p1 - p0:.0f} MB; read_xypts {dw:.2f} s / {dc:.2f} s / +{d1 - d0:.0f} MB "
            f"(ratios {dw / pw:.2f}x wall, {dc / pc:.2f}x CPU, {(d1 - d0) / (p1 - p0):.2f}x "
            f"memory; {load})"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[2000, 10_000, 100_000])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--keep", type=Path, help="folder for the synthetic trials (kept; reused)")
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="dfpipe-bench-run-"))
    root.mkdir(parents=True, exist_ok=True)
    try:
        bench_startup(args.repeats)
        trial = None
        for n in args.frames:
            trial = bench_run(root, n, args.repeats)
        if trial is not None:
            bench_reader(trial / "tracks_xypts.csv", args.repeats)
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
