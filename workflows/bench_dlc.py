"""Benchmark: read 4 cameras × 100,000 frames × 20 bodyparts of DeepLabCut CSV (goal ≤ 2 s).

    python workflows/bench_dlc.py [--frames 100000] [--bodyparts 20] [--cameras 4]
                                  [--repeats 3] [--dir DIR]

The files are written once into DIR (default: a temporary folder, removed afterwards) as
DeepLabCut writes them: the scorer/bodyparts/coords header rows, then per frame the index
and x, y, likelihood of every bodypart at full precision (float32 predictions printed as
float64, ~17 significant digits; 110 MB per camera). Timed: ``read_tracks`` of a trial
naming the files (``[tracks] format = "dlc"``), i.e. parsing, checks (index, likelihood
range, x with y), the likelihood threshold and the (F, P, C, 2) array. Each repeat is a new
run (nothing cached between repeats).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.formats import parse_once, read_tracks


def write_dlc_csv(path: Path, n_frames: int, n_parts: int, rng: np.random.Generator) -> None:
    """A DeepLabCut-like CSV: pyarrow writes the body (fast), the header rows are DLC's."""
    scorer = "DLC_resnet50_benchJan1shuffle1_500000"
    parts = [f"bodypart{b + 1}" for b in range(n_parts)]
    head = [
        ",".join(["scorer", *[scorer] * (3 * n_parts)]),
        ",".join(["bodyparts", *[p for p in parts for _ in range(3)]]),
        ",".join(["coords", *["x", "y", "likelihood"] * n_parts]),
    ]
    xy = rng.uniform(0, 1024, (n_frames, n_parts, 2)).astype(np.float32)
    lik = rng.uniform(0.5, 1, (n_frames, n_parts, 1)).astype(np.float32)
    vals = np.concatenate([xy, lik], axis=-1).reshape(n_frames, -1).astype(np.float64)
    cols = {"i": pa.array(np.arange(n_frames))}
    cols.update({f"c{j}": pa.array(vals[:, j]) for j in range(vals.shape[1])})
    body = path.with_suffix(".body")
    pacsv.write_csv(pa.table(cols), body, write_options=pacsv.WriteOptions(include_header=False))
    with open(path, "wb") as out:
        out.write(("\n".join(head) + "\n").encode())
        with open(body, "rb") as fh:
            shutil.copyfileobj(fh, out)
    body.unlink()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--bodyparts", type=int, default=20)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dir", help="keep the files here (reused when present)")
    args = ap.parse_args(argv)
    root = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="bench_dlc_"))
    root.mkdir(parents=True, exist_ok=True)
    try:
        rng = np.random.default_rng(0)
        files = [root / f"cam{c + 1}DLC_resnet50_bench.csv" for c in range(args.cameras)]
        t0 = time.perf_counter()
        for f in files:
            if not f.exists():
                write_dlc_csv(f, args.frames, args.bodyparts, rng)
        mb = sum(f.stat().st_size for f in files) / 1e6
        print(f"files: {len(files)} × {args.frames} frames × {args.bodyparts} bodyparts, "
              f"{mb:.0f} MB (ready in {time.perf_counter() - t0:.1f} s)")  # fmt: skip
        names = ", ".join(f'"cam{c + 1}"' for c in range(args.cameras))
        listed = ", ".join(f'"{f.name}"' for f in files)
        (root / "trial.toml").write_text(
            f'[trial]\nfps = 500\n\n[cameras]\nnames = [{names}]\norigin = "top-left"\n\n'
            f'[calibration]\ndlt = "dlt.csv"\n\n[tracks]\nformat = "dlc"\nfiles = [{listed}]\n'
        )
        cfg = load_trial(root)
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            with parse_once():
                tab = read_tracks(cfg)
            times.append(time.perf_counter() - t)
        runs = ", ".join(f"{s:.2f}" for s in times)
        print(f"read_tracks → {tab.data.shape}: {runs} s (best {min(times):.2f} s; goal ≤ 2 s); "
              f"load {os.getloadavg()[0]:.1f}")  # fmt: skip
    finally:
        if not args.dir:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
