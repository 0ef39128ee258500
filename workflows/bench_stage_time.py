"""Time of the body and wings stages, wingbeat smoother against the thesis's LOWESS (issue 13).

    python workflows/bench_stage_time.py [--frames 2000] [--repeat 5]
        [--presets small-arena large-arena]

Issue 13's budget: the body and wing stages no more than 2x their time before it, i.e. with
``[smoothing] body_method = "lowess"`` on the same trial. Per preset one ``dfpipe synth``
trial (seed 0) is run once; then each repeat times the two stages' ``compute`` in a fresh
process per method (so that every cache and lazy import is paid, as in a run), with the
tables already read. Printed: median CPU seconds (``time.process_time``, robust to other
load on the machine) and wall seconds, and the ratios wingbeat / lowess. Run it with
``OMP_NUM_THREADS=1`` for CPU times that threads do not inflate.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dfpipe.pipeline.cli import main as dfpipe_main

METHODS = ("wingbeat", "lowess")


def child(trial: Path) -> None:
    """Time the body and wings stages' compute once (fresh process); print JSON."""
    from dfpipe.pipeline.config import load_trial
    from dfpipe.pipeline.runner import Context
    from dfpipe.pipeline.stages import body, wings

    cfg = load_trial(trial)
    ctx = Context(cfg, trial / "dfpipe", log=lambda msg: None)
    ctx.table("points3d.parquet")
    ctx.table("body.parquet")
    out = {}
    for name, stage in (("body", body), ("wings", wings)):
        c, w = time.process_time(), time.perf_counter()
        stage.compute(ctx)
        out[name] = {"cpu": time.process_time() - c, "wall": time.perf_counter() - w}
    print(json.dumps(out))


def _with_method(src: Path, dest: Path, method: str) -> Path:
    shutil.copytree(src, dest)
    toml = (dest / "trial.toml").read_text()
    line = f'body_method = "{method}"\n'
    if "[smoothing]" in toml:
        toml = re.sub(r"\[smoothing\]\n", "[smoothing]\n" + line, toml)
    else:
        toml += "\n[smoothing]\n" + line
    (dest / "trial.toml").write_text(toml)
    assert dfpipe_main(["run", str(dest), "--quiet"]) == 0
    return dest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--presets", nargs="+", default=["small-arena", "large-arena"])
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child)
        return
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            src = Path(tmp) / preset
            synth = ["synth", str(src), "--preset", preset, "--frames", str(args.frames)]
            assert dfpipe_main([*synth, "--seed", "0"]) == 0
            trials = {m: _with_method(src, Path(tmp) / f"{preset}-{m}", m) for m in METHODS}
            runs: dict[str, list[dict]] = {m: [] for m in METHODS}
            for _ in range(args.repeat):
                for m, trial in trials.items():
                    cmd = [sys.executable, __file__, "--child", str(trial)]
                    res = subprocess.run(cmd, check=True, capture_output=True, text=True)
                    runs[m].append(json.loads(res.stdout.strip().splitlines()[-1]))
            med = {
                m: {
                    (st, k): float(np.median([r[st][k] for r in rs]))
                    for st in ("body", "wings")
                    for k in ("cpu", "wall")
                }
                for m, rs in runs.items()
            }
            for m in METHODS:
                d = med[m]
                print(
                    f"{preset} {args.frames} frames {m:8s}: body {d['body', 'cpu']:.3f} s CPU "
                    f"({d['body', 'wall']:.3f} wall), wings {d['wings', 'cpu']:.3f} s CPU "
                    f"({d['wings', 'wall']:.3f} wall)"
                )
            wb, lw = med["wingbeat"], med["lowess"]
            both = (wb["body", "cpu"] + wb["wings", "cpu"]) / (
                lw["body", "cpu"] + lw["wings", "cpu"]
            )
            body = wb["body", "cpu"] / lw["body", "cpu"]
            wings = wb["wings", "cpu"] / lw["wings", "cpu"]
            print(
                f"{preset} wingbeat / lowess, CPU: body {body:.2f}x, wings {wings:.2f}x, "
                f"both {both:.2f}x"
            )


if __name__ == "__main__":
    main()
