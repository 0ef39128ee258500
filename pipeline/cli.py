"""The ``dfpipe`` command line: a thin layer over the library.

    dfpipe run TRIAL [--out DIR] [--force] [--stages a,b] [--report]
    dfpipe validate TRIAL
    dfpipe init FOLDER [--fps N] [--force]
    dfpipe export-dlt TRIAL FILE [--out DIR]
    dfpipe report TRIAL [--out DIR] [--jobs 1|2]
    dfpipe overlay TRIAL --camera NAME --video FILE [--frames a:b] --out FILE
    dfpipe synth OUT [--preset small-arena|large-arena] [--seed N] [...]
    dfpipe bench angular-velocity [--repeats 500] [--seed N] [--out DIR] [--jobs N]
    dfpipe batch TRIALS... --out DATASET [--jobs N] [--dask | --scheduler ADDRESS]
    dfpipe summarize DATASET

Exit codes: 0 success, 2 bad input (the message names the file and key), 1 other errors
(the output folder in use, a full disk, no permission, a bug), 130 interrupted. Every
expected failure is one line on stderr; ``--debug`` (anywhere on the line) or
``DFPIPE_DEBUG=1`` adds the traceback.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path

from . import __version__
from .errors import FolderBusy, MissingExtra, TrialError, printable

__all__ = ["main"]


def _cmd_run(args: argparse.Namespace) -> int:
    from .startup import heavy_imports

    with heavy_imports():
        from .config import load_trial
        from .runner import run_trial
        from .stages import REGISTRY

    cfg = load_trial(args.trial)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()] if args.stages else None
    if args.stages is not None and not stages:
        raise TrialError(None, "--stages", "no stage named")
    out = Path(args.out) if args.out else None
    kw = {"log": lambda msg: None} if args.quiet else {}
    manifest = run_trial(cfg, REGISTRY, out, force=args.force, stages=stages, **kw)
    out_dir = out or cfg.root / "dfpipe"
    ran = [f"{e['name']} ({e['status']})" for e in manifest["stages"]]
    print(printable(f"{cfg.name}: {', '.join(ran)} → {out_dir}"))
    for e in manifest["stages"]:
        summ = e.get("summary") or {}
        if e["name"] == "calibration" and "reproj_rms_px" in summ:
            rms = ", ".join(f"{k} {v:.3f}" for k, v in summ["reproj_rms_px"].items())
            extra = ""
            if "wand_score_pct" in summ:
                extra = (
                    f"; wand score {summ['wand_score_pct']:.3f} %, "
                    f"{summ['wand_frames_rejected']} wand frames rejected"
                )
            print(f"  calibration: reprojection RMS px: {rms}{extra}")
        if e["name"] == "triangulation" and "triangulated" in summ:
            med = summ.get("residual_px_median")
            print(
                f"  triangulation: {summ['triangulated']} marker-frames triangulated, "
                f"{summ['not_triangulated']} NaN (< 2 cameras), {summ.get('outlier_drops', 0)} "
                f"outlier views dropped" + (f", median residual {med:.3f} px" if med else "")
            )
        if e["name"] == "body" and "frames" in summ:
            print(
                f"  body: pose in {summ['frames'] - summ['frames_without_pose']} of "
                f"{summ['frames']} frames, wingbeat {summ['wingbeat_hz']:.2f} Hz "
                f"({summ['wingbeat_source']}), mirrored Euler branch in "
                f"{summ['mirrored_frames']} frames, ω from quaternions in "
                f"{summ['omega_source_frames'].get('quaternion', 0)} frames"
            )
        if e["name"] == "wings" and "stroke_planes" in summ:
            planes = "; ".join(
                f"{pair} γ {p['gamma_deg']:.1f}° β {p['beta_deg']:.1f}° η {p['eta_deg']:.1f}° "
                f"(rms deviation {p['rms_deviation_deg']:.2f}°)"
                for pair, p in summ["stroke_planes"].items()
            )
            print(f"  wings: stroke planes {planes}")
    if manifest["warnings"]:
        print(f"  {len(manifest['warnings'])} warnings (see manifest.json)")
    if args.report:
        from .report import write_trial_report

        print(f"  report → {write_trial_report(cfg.root, out_dir)}")
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    from .config import load_trial
    from .validate import validate_trial

    cfg = load_trial(args.trial)
    notes = validate_trial(cfg)
    print(printable(f"{cfg.name}: trial folder is valid"))
    for n in notes:
        print(printable(f"  {n}"))
    return 0


def _cmd_init(args: argparse.Namespace) -> int:
    from .formats.init import init_trial

    if args.fps is not None and not args.fps > 0:
        raise TrialError(None, "--fps", f"must be positive, got {args.fps:g}")
    path, notes, advice = init_trial(args.folder, force=args.force, fps=args.fps)
    print(f"wrote {path} (validated: dfpipe run accepts it)")
    for n in notes:
        print(f"  {n}")
    for a in advice:
        print(f"  to do: {a}")
    return 0


def _cmd_export_dlt(args: argparse.Namespace) -> int:
    import json

    from dfpipe.calibration.camera import DLT_COLUMNS

    from .config import load_trial
    from .io import read_metadata, read_table
    from .pointfiles import write_dlt
    from .stages import REGISTRY

    cfg = load_trial(args.trial)
    if cfg.calibration is None:
        raise TrialError(cfg.toml_path, "[calibration]", "the trial has no calibration to export")
    if Path(args.file).is_dir():
        raise TrialError(Path(args.file), None, "is a folder: give the name of the file to write")
    src = (Path(args.out) if args.out else cfg.root / "dfpipe") / "calibration.parquet"
    if not src.is_file():
        raise TrialError(src, None, "no calibration: run `dfpipe run` on the trial first")
    df = read_table(src)
    missing = [c for c in ["camera", *DLT_COLUMNS] if c not in df.columns]
    if missing:
        raise TrialError(src, missing[0], "column missing: not a dfpipe calibration table")
    # Only a table made from the trial as it is now: same cameras, origin and sources.
    want = json.loads(json.dumps(REGISTRY["calibration"].params(cfg), default=str))
    made = read_metadata(src).get("params", {})
    stale = sorted(k for k, v in want.items() if made.get(k) != v)
    if stale or list(df["camera"]) != list(cfg.cameras.names):
        raise TrialError(
            src,
            stale[0] if stale else "camera",
            "made from other trial.toml settings than the current ones: run `dfpipe run` first",
        )
    write_dlt(args.file, df[DLT_COLUMNS].to_numpy(dtype=float))
    cams = ", ".join(map(str, df["camera"]))
    print(f"DLT coefficients of {len(df)} cameras ({cams}, in that column order) → {args.file}")
    if "k1" in df.columns and df["k1"].notna().any():
        print("  note: the lens distortion (k1, k2) of calibration.parquet is not in a DLT file")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from .report import is_dataset, write_trial_report

    if is_dataset(args.target):
        from .report.dataset import write_dataset_report

        if args.out:
            raise TrialError(None, "--out", "a dataset's page is written into the dataset")
        print(f"dataset report → {write_dataset_report(args.target)}")
        return 0
    print(f"report → {write_trial_report(args.target, args.out, jobs=args.jobs)}")
    return 0


def _cmd_overlay(args: argparse.Namespace) -> int:
    from .report.overlay import write_overlay

    path, n = write_overlay(
        args.trial,
        args.camera,
        args.video,
        args.out,
        frames=args.frames,
        video_start=args.video_start,
        out_dir=args.tables,
    )
    print(f"overlay of {args.camera}: {n} frames → {path}")
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from .synth import make_trial, write_trial

    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.force:
        raise TrialError(out, None, "folder exists and is not empty (use --force to overwrite)")
    overrides = {}
    if args.frames is not None:
        overrides["n_frames"] = args.frames
    if args.noise is not None:
        key = "noise_mm" if args.preset == "large-arena" else "noise_px"
        overrides[key] = args.noise
    if args.motion is not None:
        overrides["motion"] = args.motion
    overrides["pitch_asymmetry_deg"] = args.pitch_asymmetry
    overrides["pitch_asymmetry_spread_deg"] = args.asymmetry_spread
    overrides["roll_rate_per_asymmetry"] = args.roll_per_asymmetry
    synth = make_trial(preset=args.preset, seed=args.seed, **overrides)
    trial_dir, truth_dir = write_trial(synth, out)
    print(f"synthetic {args.preset} trial (seed {args.seed}) → {trial_dir}; truth → {truth_dir}")
    return 0


def _cmd_batch(args: argparse.Namespace) -> int:
    from .batch import run_batch

    res = run_batch(args.trials, args.out, jobs=args.jobs, dask=args.dask, scheduler=args.scheduler)
    counts = {s: sum(r["status"] == s for r in res.rows) for s in ("ok", "reused", "failed")}
    print(
        f"{len(res.rows)} trials → {res.dataset}: {counts['ok']} ok, {counts['reused']} reused, "
        f"{counts['failed']} failed"
    )
    for r in res.failed:
        print(f"  failed: {r['trial']} ({r['path']}): {r['error']}")
    return 1 if res.failed else 0


def _cmd_summarize(args: argparse.Namespace) -> int:
    from .analysis.summary import REGRESSIONS, SUMMARY, format_summary, summarize

    summary, regressions = summarize(args.dataset)
    print(format_summary(summary, regressions))
    print(f"→ {Path(args.dataset) / SUMMARY}, {Path(args.dataset) / REGRESSIONS}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    return run_bench(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dfpipe",
        description="Dragonfly flight kinematics from multi-camera marker tracks.",
    )
    p.add_argument("--version", action="version", version=f"dfpipe {__version__}")
    p.add_argument(
        "--debug",
        action="store_true",
        help="print the traceback of an error too (also DFPIPE_DEBUG=1; any position)",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser(
        "run",
        help="run the stages on a trial folder",
        description="Run the stages of a trial folder in order, reusing "
        "stages whose inputs and parameters are unchanged.",
    )
    r.add_argument("trial", help="the trial folder (holds trial.toml)")
    r.add_argument("--out", help="output folder (default: TRIAL/dfpipe)")
    r.add_argument(
        "--force",
        action="store_true",
        help="recompute the requested stages even when their outputs are up to date",
    )
    r.add_argument(
        "--stages",
        help="comma-separated stage names to run (their upstream "
        "stages run or are reused as needed); default: all",
    )
    r.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    r.add_argument(
        "--report",
        action="store_true",
        help="write the QA page report.html after the stages (needs dfpipe[report])",
    )
    r.set_defaults(func=_cmd_run)

    v = sub.add_parser(
        "validate",
        help="check a trial folder without computing anything",
        description="Check trial.toml and read every file it names in full, without "
        "computing anything (dfpipe run does the same first).",
    )
    v.add_argument("trial", help="the trial folder (holds trial.toml)")
    v.set_defaults(func=_cmd_validate)

    i = sub.add_parser(
        "init",
        help="write a trial.toml from the DLTdv, Argus or DeepLabCut files of a folder",
        description="Find the point files (DLTdv xypts .csv/.tsv, Argus -xypts.csv, "
        "DeepLabCut .csv/.h5 per camera), DLT coefficients and crop offsets in FOLDER, write "
        "a commented FOLDER/trial.toml (format, cameras and their order, point names) and "
        "validate it; say what to add (y-frame and wing roles, fps).",
    )
    i.add_argument("folder", help="the folder of a trial's files")
    i.add_argument("--fps", type=float, help="the cameras' frame rate (else written as 1)")
    i.add_argument("--force", action="store_true", help="overwrite an existing trial.toml")
    i.set_defaults(func=_cmd_init)

    x = sub.add_parser(
        "export-dlt",
        help="write a trial's calibration as a DLTdv coefficient file",
        description="Write the DLT coefficients of TRIAL's calibration.parquet as a DLTdv / "
        "easyWand coefficient file (11 rows, one column per camera in [cameras] order, the "
        "trial's pixel origin), e.g. to digitise with the calibration in DLTdv. Lens "
        "distortion, when modelled, is not part of a DLT file.",
    )
    x.add_argument("trial", help="the trial folder (holds trial.toml)")
    x.add_argument("file", help="the coefficient file to write (CSV)")
    x.add_argument("--out", help="the trial's output folder, if not TRIAL/dfpipe")
    x.set_defaults(func=_cmd_export_dlt)

    q = sub.add_parser(
        "report",
        help="write the QA page (report.html) of a trial",
        description="Write report.html beside a trial's tables: one self-contained page with "
        "the reprojection errors, residuals and gaps, rigid distances, flight path, body and "
        "wing angles and stroke planes. Needs matplotlib: pip install 'dfpipe[report]'.",
    )
    q.add_argument(
        "target",
        help="the trial folder (holds trial.toml), its output folder, or a dataset "
        "(holds trials.parquet: one page for all its trials)",
    )
    q.add_argument("--out", help="the trial's output folder, if not TRIAL/dfpipe")
    q.add_argument(
        "--jobs",
        type=int,
        choices=(1, 2),
        help="processes drawing a trial's figures (default: 2 when a second core is idle)",
    )
    q.set_defaults(func=_cmd_report)

    o = sub.add_parser(
        "overlay",
        help="draw digitised and reprojected markers on a camera's video",
        description="Draw each marker's digitised 2D point (green ring) and its 3D point "
        "reprojected through calibration.parquet, distortion included (magenta cross), on the "
        "frames of one camera's video or folder of images, and write a video (.avi MJPG, "
        ".mp4 mp4v, .mkv lossless FFV1) or PNG frames (for a folder).",
    )
    o.add_argument("trial", help="the trial folder (holds trial.toml), already run")
    o.add_argument("--camera", required=True, help="camera name from [cameras] names")
    o.add_argument("--video", required=True, help="the camera's video file or image folder")
    o.add_argument("--out", required=True, help="video file, or folder for PNG frames")
    o.add_argument("--frames", help="a:b trial frame numbers, inclusive (default: all)")
    o.add_argument(
        "--video-start",
        type=int,
        help="trial frame number of the video's first image (default: [trial] first_frame)",
    )
    o.add_argument("--tables", help="the trial's output folder, if not TRIAL/dfpipe")
    o.set_defaults(func=_cmd_overlay)

    s = sub.add_parser(
        "synth",
        help="write a synthetic trial and its ground truth",
        description="Write a synthetic trial to OUT and its ground truth to "
        "OUT-truth (beside it, not inside it).",
    )
    s.add_argument("out", help="the trial folder to create")
    s.add_argument(
        "--preset",
        default="small-arena",
        choices=["small-arena", "large-arena"],
        help="small-arena: 3 cameras, 4000 fps, 9 markers per wing; large-arena: "
        "3D motion-capture tracks at 200 fps, 2 markers per wing",
    )
    s.add_argument("--seed", type=int, default=0, help="random seed (same seed, same files)")
    s.add_argument("--frames", type=int, help="number of flight frames (default: the preset's)")
    s.add_argument(
        "--noise",
        type=float,
        help="digitisation noise σ: px for 2D presets, mm for 3D (0 = noise-free)",
    )
    s.add_argument(
        "--motion", choices=["cruise-turn", "immelmann"], help="body motion (default: cruise-turn)"
    )
    s.add_argument(
        "--pitch-asymmetry", type=float, help="left − right mean wing pitch, deg (default 0)"
    )
    s.add_argument(
        "--asymmetry-spread",
        type=float,
        help="draw the pitch asymmetry per seed, uniform in ± this many deg",
    )
    s.add_argument(
        "--roll-per-asymmetry",
        type=float,
        help="the body rolls at this × the pitch asymmetry, rad/s per deg (default 0)",
    )
    s.add_argument("--force", action="store_true", help="overwrite a non-empty OUT")
    s.set_defaults(func=_cmd_synth)

    b = sub.add_parser(
        "bench",
        help="accuracy benchmarks (thesis Tables 4.1, 4.2)",
        description="Reproduce the thesis's angular-velocity accuracy "
        "benchmark (§4.1.9) and compare dfpipe's own estimators.",
    )
    b.add_argument("which", choices=["angular-velocity"], help="the benchmark to run")
    b.add_argument(
        "--repeats", type=int, default=500, help="noisy repeats per motion (the thesis used 500)"
    )
    b.add_argument("--seed", type=int, default=0, help="random seed of the marker noise")
    b.add_argument("--out", default="bench-out", help="folder for angular_velocity.parquet")
    b.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="worker processes (default: one per core); the numbers do not depend on it",
    )
    b.set_defaults(func=_cmd_bench)

    bt = sub.add_parser(
        "batch",
        help="run many trials into one dataset",
        description="Run every trial folder given (or found below a folder) through the stages "
        "(each into its own TRIAL/dfpipe, reused when up to date) and gather their tables in "
        "one hive-partitioned Parquet dataset: DATASET/<table>/trial=<name>/part-0.parquet and "
        "DATASET/trials.parquet. Exit 1 when a trial failed (it is recorded with its error).",
    )
    bt.add_argument("trials", nargs="+", help="trial folders, or folders holding trial folders")
    bt.add_argument("--out", required=True, help="the dataset folder")
    bt.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    g = bt.add_mutually_exclusive_group()
    g.add_argument(
        "--dask", action="store_true", help="run on a Dask LocalCluster of --jobs workers"
    )
    g.add_argument("--scheduler", help="address of a running Dask scheduler (tcp://host:port)")
    bt.set_defaults(func=_cmd_batch)

    sm = sub.add_parser(
        "summarize",
        help="per-trial summary and asymmetry regressions of a dataset",
        description="Print and write DATASET/summary.parquet (one row per trial) and "
        "DATASET/regressions.parquet (roll rate against left − right mean pitch, per pair).",
    )
    sm.add_argument("dataset", help="a folder written by dfpipe batch")
    sm.set_defaults(func=_cmd_summarize)
    return p


# BLAS thread pools, capped before numpy is first imported: dfpipe's matrix products are
# tall and thin (N × 3 Jacobians and point sets), where OpenBLAS's threads cost more CPU
# than they save (15× for an (N, 3) @ (3, 3) product on 2 busy cores), and batch runs use
# one process per core. A value the user set is kept. (Not OMP_NUM_THREADS: pyarrow sizes
# its own thread pool by it.)
_BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _single_threaded_blas() -> None:
    if "numpy" not in sys.modules:  # later it would have no effect
        for var in _BLAS_THREADS:
            os.environ.setdefault(var, "1")


def _debug_flag(argv: list[str]) -> tuple[list[str], bool]:
    """``--debug`` anywhere before a ``--`` (so every subcommand takes it), or DFPIPE_DEBUG."""
    end = argv.index("--") if "--" in argv else len(argv)
    debug = os.environ.get("DFPIPE_DEBUG", "") not in ("", "0")
    if "--debug" in argv[:end]:
        argv = [a for i, a in enumerate(argv) if i >= end or a != "--debug"]
        debug = True
    return argv, debug


def _fail(message: str, code: int, debug: bool) -> int:
    """One line on stderr (terminal-safe), the traceback first with --debug → exit code."""
    if debug:
        traceback.print_exc()
    print(printable(f"dfpipe: {message}"), file=sys.stderr)
    return code


def _os_error(exc: OSError) -> str:
    """An OSError in words: what failed, on which file, and what to do for common ones."""
    where = " → ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
    what = exc.strerror or str(exc)
    hint = {
        errno.ENOSPC: "; free some space (the output folder keeps its last complete run)",
        errno.EDQUOT: "; free some space (the output folder keeps its last complete run)",
        errno.EACCES: "; check the folder's permissions",
        errno.EROFS: "; write the outputs elsewhere with --out",
    }.get(exc.errno, "")
    return f"error: {where + ': ' if where else ''}{what}{hint}"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code.

    Exit codes: 0 done, 2 bad input (``TrialError``), 1 anything else (folder in use, I/O
    errors such as a full disk, out of memory, a bug), 130 interrupted (Ctrl-C).
    """
    argv, debug = _debug_flag(list(sys.argv[1:] if argv is None else argv))
    _single_threaded_blas()
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except TrialError as exc:
        return _fail(f"error: {exc}", 2, debug)
    except MissingExtra as exc:
        # An optional extra that is not installed (e.g. matplotlib for `report`): one line
        # saying what to install, not a traceback.
        return _fail(f"error: {exc}", 1, debug)
    except FolderBusy as exc:
        return _fail(f"error: {exc}", 1, debug)
    except KeyboardInterrupt:
        return _fail("interrupted (the output folder keeps its last complete run)", 130, debug)
    except BrokenPipeError:
        # The reader of our output went away (e.g. `| head`): stop quietly, as Unix tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as exc:
        return _fail(_os_error(exc), 1, debug)
    except MemoryError:
        return _fail("error: out of memory (the output folder keeps its last complete run)", 1,
                     debug)  # fmt: skip
    except Exception as exc:  # a bug: say so in one line; --debug shows where
        return _fail(
            f"internal error (a bug; please report it with the output of --debug): "
            f"{type(exc).__name__}: {exc}",
            1,
            debug,
        )


if __name__ == "__main__":
    sys.exit(main())
