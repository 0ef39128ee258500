"""Benchmark: parse the header of a very wide xypts file (issue 10, defect 7).

    python workflows/bench_header.py [--points 10000 20000 40000] [--repeats 3]

Prints the best wall time of ``read_xypts_header`` for 3 cameras × 2 coordinates per point
(10,000 points = 60,000 columns; the quadratic reader took 19.7 s there). Linear parsing
shows as a time proportional to the column count. A header beyond ``MAX_COLUMNS`` is refused
before it is split, whatever its length.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from dfpipe.pipeline.errors import TrialError
from dfpipe.pipeline.pointfiles import MAX_COLUMNS, read_xypts_header


def header(n_points: int) -> str:
    return ",".join(f"pt{p}_cam{c}_{a}" for p in range(1, n_points + 1) for c in (1, 2, 3)
                    for a in "XY")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[10_000, 20_000, 40_000])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "wide.csv"
        for n in args.points:
            path.write_text(header(n) + "\n")
            best = float("inf")
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                try:
                    read_xypts_header(path, 3)
                except TrialError:
                    pass  # beyond MAX_COLUMNS: refused (timed all the same)
                best = min(best, time.perf_counter() - t0)
            cols = 6 * n
            note = " (refused: over MAX_COLUMNS)" if cols > MAX_COLUMNS else ""
            print(
                f"{cols:>9,} columns: {best * 1e3:8.1f} ms, {best / cols * 1e6:.2f} µs/column{note}"
            )


if __name__ == "__main__":
    main()
