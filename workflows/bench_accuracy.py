"""Accuracy of `dfpipe run` against the generator's truth, per seed (issue 13).

    python workflows/bench_accuracy.py [--seeds 0 1 2] [--cases small immelmann large02 large01]
        [--body-method wingbeat|lowess] [--frames N] [--anatomy-frames N] [--hinge-symmetry]

For each case and seed: a synthetic trial (``dfpipe.pipeline.synth.make_trial``), the full
`dfpipe run`, and the errors of body.parquet, hinges.parquet and wings.parquet against the
truth. Printed as one table row per case × seed. Errors over the central 90 % of frames:

- yaw/pitch/roll: RMS, deg; geo: RMS geodesic orientation error, deg; step: largest step of
  a reported angle between frames, deg (a branch flip would be ~180°);
- ωx/ωy/ωz: RMS(ω − ω_true) / RMS(ω_true), %; com: RMS distance, mm;
- hinge: largest hinge error over the four wings, mm;
- stroke/dev/pitch: RMS over the four wings at the mid station (span station in the
  two-marker layout), deg;
- t_body / t_wings: the stages' seconds from the manifest;
- tpl: the anatomy template's own orientation error (geodesic, deg; every frame shares it)
  and tpl_se its standard error as the manifest reports it (template_orientation_se_deg).

``--anatomy-frames`` changes how many still frames the anatomy scene has (the generator's
100 by default): the template's error, which no smoother removes, shrinks as 1/√N.

Cases: ``small`` (small arena, true DLT, 0.4 px, 600 frames), ``immelmann`` (the same, pitch
through 90°), ``large02`` / ``large01`` (large arena, 3D tracks at 200 fps, 0.2 / 0.1 mm).
"""

from __future__ import annotations

import argparse
import json
import re
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from dfpipe.pipeline.body import body_axes, fit_rigid, to_yframe
from dfpipe.pipeline.cli import main as dfpipe_main
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.runner import Context
from dfpipe.pipeline.stages.body import measure as measure_body
from dfpipe.pipeline.synth import make_trial, write_trial

CASES = {
    "small": ("small-arena", dict(n_frames=600, calibration="dlt")),
    "immelmann": ("small-arena", dict(n_frames=600, calibration="dlt", motion="immelmann")),
    "large02": ("large-arena", dict(n_frames=400, noise_mm=0.2)),
    "large01": ("large-arena", dict(n_frames=400)),
}
ANGLES = ["yaw_deg", "pitch_deg", "roll_deg"]
OMEGA = ["omega_x", "omega_y", "omega_z"]
COM = ["com_x", "com_y", "com_z"]
QUAT = ["qw", "qx", "qy", "qz"]


def _rms(a, axis=0):
    return np.sqrt(np.nanmean(np.asarray(a, dtype=float) ** 2, axis=axis))


def measure(trial: Path, truth: Path) -> dict:
    """The error row of one run trial against its truth."""
    got = pd.read_parquet(trial / "dfpipe" / "body.parquet")
    ref = pd.read_parquet(truth / "body.parquet")
    n = len(got)
    c = slice(int(0.05 * n), int(0.95 * n))
    row: dict = {}
    e = _rms((got[ANGLES].to_numpy() - ref[ANGLES].to_numpy())[c])
    row |= dict(zip(("yaw", "pitch", "roll"), e, strict=True))
    ok = got[QUAT].notna().all(axis=1).to_numpy().copy()
    ok[: c.start] = ok[c.stop :] = False
    rg = Rotation.from_quat(got.loc[ok, QUAT].to_numpy(), scalar_first=True)
    rt = Rotation.from_quat(ref.loc[ok, QUAT].to_numpy(), scalar_first=True)
    row["geo"] = float(np.degrees(_rms((rg * rt.inv()).magnitude())))
    row["step"] = float(np.nanmax(np.abs(np.diff(got[ANGLES].to_numpy(), axis=0))))
    w, wt = got[OMEGA].to_numpy()[c], ref[OMEGA].to_numpy()[c]
    rel = 100 * _rms(w - wt) / _rms(wt)
    row |= dict(zip(("wx%", "wy%", "wz%"), rel, strict=True))
    row["com"] = float(_rms(np.linalg.norm((got[COM].to_numpy() - ref[COM].to_numpy())[c], axis=1)))
    h = pd.read_parquet(trial / "dfpipe" / "hinges.parquet").set_index("wing")
    hr = pd.read_parquet(truth / "hinges.parquet").set_index("wing")
    xyz = ["x", "y", "z"]
    row["hinge"] = float(np.linalg.norm(h[xyz] - hr.loc[h.index, xyz], axis=1).max())
    wg = pd.read_parquet(trial / "dfpipe" / "wings.parquet")
    wr = pd.read_parquet(truth / "wings.parquet")
    m = wg.merge(wr, on=["frame", "wing", "station"], suffixes=("", "_true"))
    m = m[m.station.isin(["mid", "span"])]
    for col, key in (("stroke_deg", "stroke"), ("deviation_deg", "dev"), ("pitch_deg", "wpitch")):
        row[key] = float(_rms(m[col] - m[f"{col}_true"]))
    man = json.loads((trial / "dfpipe" / "manifest.json").read_text())
    st = {s["name"]: s for s in man["stages"]}
    row["tpl"] = _template_error(trial, truth)
    row["tpl_se"] = st["body"]["summary"].get("template_orientation_se_deg")
    row["t_body"] = st["body"].get("seconds", np.nan)
    row["t_wings"] = st["wings"].get("seconds", np.nan)
    return row


def _template_error(trial: Path, truth: Path) -> float:
    """Geodesic error (deg) of the body orientation the run's template gives an exact
    y-frame: the constant part of every frame's orientation error."""
    cfg = load_trial(trial)
    tpl = measure_body(Context(cfg, trial / "dfpipe", log=lambda msg: None)).template
    bf = json.loads((truth / "truth.json").read_text())["body_frame"]
    Y = np.array(bf["yframe"])
    lm = to_yframe(np.array([bf[k] for k in ("FL", "FR", "R")]), Y)
    R_fit, _, _ = fit_rigid(tpl.yframe, to_yframe(Y, Y)[None])
    off = body_axes(*lm).T @ R_fit[0] @ body_axes(*tpl.landmarks[:3])
    return float(np.degrees(Rotation.from_matrix(off).magnitude()))


def run_case(
    case: str,
    seed: int,
    base: Path,
    body_method: str | None,
    frames: int | None,
    anatomy_frames: int | None = None,
    hinge_symmetry: bool = False,
):
    preset, kw = CASES[case]
    kw = dict(kw)
    if frames:
        kw["n_frames"] = frames
    if anatomy_frames:
        kw["n_anatomy_frames"] = anatomy_frames
    trial, truth = write_trial(make_trial(preset, seed=seed, **kw), base / f"{case}-{seed}")
    toml = (trial / "trial.toml").read_text()
    if body_method is not None:
        if "[smoothing]" in toml:
            toml = re.sub(r"\[smoothing\]\n", f'[smoothing]\nbody_method = "{body_method}"\n', toml)
        else:
            toml += f'\n[smoothing]\nbody_method = "{body_method}"\n'
    if hinge_symmetry:
        toml = toml.replace("[wings.LF]", "[wings]\nhinge_symmetry = true\n\n[wings.LF]", 1)
    (trial / "trial.toml").write_text(toml)
    assert dfpipe_main(["run", str(trial), "--quiet"]) == 0
    return measure(trial, truth)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--body-method", default=None, help="[smoothing] body_method to write")
    ap.add_argument("--frames", type=int, default=None, help="override n_frames")
    ap.add_argument("--anatomy-frames", type=int, default=None, help="override n_anatomy_frames")
    ap.add_argument("--hinge-symmetry", action="store_true", help="[wings] hinge_symmetry = true")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases:
            for seed in args.seeds:
                r = run_case(
                    case,
                    seed,
                    Path(tmp),
                    args.body_method,
                    args.frames,
                    args.anatomy_frames,
                    args.hinge_symmetry,
                )
                rows.append({"case": case, "seed": seed, **r})
                print(f"{case} seed {seed} done", flush=True)
    pd.set_option("display.width", 250)
    print(pd.DataFrame(rows).round(3).to_string(index=False))


if __name__ == "__main__":
    main()
