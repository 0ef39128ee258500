"""``dfpipe summarize DATASET``: a per-trial summary and the asymmetry regressions.

Writes ``DATASET/summary.parquet`` (one row per trial of trials.parquet) and
``DATASET/regressions.parquet`` (one row per pair: the body's mean roll rate per wingbeat
against the left − right mean-pitch difference, thesis Fig. 5.6), both atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from ..batch.dataset import TRIALS, load
from ..errors import TrialError
from ..io import write_table
from .stats import PAIRS, asymmetry, regress

__all__ = ["REGRESSIONS", "SUMMARY", "regression_rows", "summarize"]

SUMMARY = "summary.parquet"
REGRESSIONS = "regressions.parquet"


def _station(beats: pd.DataFrame) -> str | None:
    """The one station the summary uses per wingbeat (stations are repeated measures of one
    wing): mid when the trial has it, else span, else the first there is."""
    have = set(beats["station"])
    for st in ("mid", "span", "inner", "outer"):
        if st in have:
            return st
    return None


def regression_rows(asym: pd.DataFrame, pair: str) -> pd.DataFrame:
    """The rows of ``asymmetry(...)`` that the regression of ``pair`` uses: that pair's, at
    one station per trial (``_station``; the stations are repeated measures of one wing)."""
    a = asym[asym["pair"] == pair] if len(asym) else asym
    if len(a):
        keep = [_station(g) for _, g in a.groupby("trial")]
        a = a[a["station"].isin(set(keep))]
    return a


def _per_trial(trials: pd.DataFrame, beats: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for _, t in trials.iterrows():
        row = {k: t[k] for k in ("trial", "status", "fps", "n_frames", "wingbeat_hz")}
        b = beats[beats["trial"] == t["trial"]]
        st = _station(b) if len(b) else None
        b = b[b["station"] == st]
        row["station"] = st
        row["n_wingbeats"] = int((b["wing"] == "LF").sum()) if len(b) else 0
        row["frequency_hz_median"] = float(b["frequency_hz"].median()) if len(b) else np.nan
        for pair, (lw, rw) in PAIRS.items():
            lb = b[b["wing"].isin((lw, rw))]
            for col, name in (
                ("stroke_amplitude_deg", "stroke_amplitude_deg"),
                ("pitch_down_deg", "pitch_down_deg"),
                ("pitch_up_deg", "pitch_up_deg"),
            ):
                row[f"{pair}_{name}"] = float(lb[col].mean()) if len(lb) else np.nan
        lf = b[b["wing"] == "LF"]
        for k in ("roll_rate_mean", "pitch_rate_mean", "yaw_rate_mean"):
            row[k] = float(lf[k].mean()) if len(lf) else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def summarize(dataset: str | Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The per-trial summary and the regressions of a dataset → (summary, regressions),
    also written to DATASET/summary.parquet and DATASET/regressions.parquet.

    Per trial (at one station, see ``_station``): wingbeats of LF, median frequency, mean
    stroke amplitude and half-stroke pitch per pair, mean body rates. Regressions (per
    pair, over every wingbeat of every trial at that station): roll_rate_mean on
    pitch_mean_diff_deg by OLS, standard errors clustered by trial when there are several.
    """
    root = Path(dataset)
    if not (root / TRIALS).is_file():
        raise TrialError(root / TRIALS, None, "not a dataset: run `dfpipe batch --out` first")
    trials = pq.read_table(root / TRIALS).to_pandas()
    ok = trials[trials["status"] != "failed"]
    if (root / "wingbeats").is_dir() and len(ok):
        beats = load(root, "wingbeats")
    else:
        beats = pd.DataFrame(columns=["trial", "wing", "station", "frequency_hz"])
    summary = _per_trial(trials, beats)
    asym = asymmetry(beats) if len(beats) else pd.DataFrame()
    regs = []
    for pair in PAIRS:
        a = regression_rows(asym, pair)
        fit = (
            regress(a, "pitch_mean_diff_deg", "roll_rate_mean", groups="trial") if len(a) else None
        )
        regs.append(
            {
                "pair": pair,
                "x": "pitch_mean_diff_deg",
                "y": "roll_rate_mean",
                "slope": fit.slope if fit else np.nan,
                "slope_ci_low": fit.slope_ci[0] if fit else np.nan,
                "slope_ci_high": fit.slope_ci[1] if fit else np.nan,
                "intercept": fit.intercept if fit else np.nan,
                "r": fit.r if fit else np.nan,
                "p": fit.p if fit else np.nan,
                "n": fit.n if fit else 0,
                "n_trials": int(a["trial"].nunique()) if len(a) else 0,
            }
        )
    regressions = pd.DataFrame(regs)
    units = {"fps": "1/s", "n_frames": "count", "wingbeat_hz": "Hz", "n_wingbeats": "count",
             "frequency_hz_median": "Hz", "roll_rate_mean": "rad/s", "pitch_rate_mean": "rad/s",
             "yaw_rate_mean": "rad/s"}  # fmt: skip
    units |= {c: "deg" for c in summary.columns if c.endswith("_deg")}
    write_table(root / SUMMARY, summary, units=units, stage="summarize")
    write_table(
        root / REGRESSIONS,
        regressions,
        units={
            "slope": "rad/s per deg",
            "slope_ci_low": "rad/s per deg",
            "slope_ci_high": "rad/s per deg",
            "intercept": "rad/s",
            "r": "1",
            "p": "1",
            "n": "count",
            "n_trials": "count",
        },
        stage="summarize",
    )
    return summary, regressions


def format_summary(summary: pd.DataFrame, regressions: pd.DataFrame) -> str:
    """Both tables as text for the terminal."""
    cols = ["trial", "status", "n_wingbeats", "frequency_hz_median", "fore_stroke_amplitude_deg",
            "fore_pitch_down_deg", "fore_pitch_up_deg", "roll_rate_mean"]  # fmt: skip
    lines = ["per trial:", summary[[c for c in cols if c in summary]].to_string(index=False,
             float_format=lambda v: f"{v:.3g}")]  # fmt: skip
    lines.append("roll rate (rad/s) on left − right mean pitch (deg), per wingbeat:")
    for _, r in regressions.iterrows():
        lines.append(
            f"  {r['pair']}: slope {r['slope']:.4g} rad/s per deg (95 % CI {r['slope_ci_low']:.4g}"
            f" to {r['slope_ci_high']:.4g}), r = {r['r']:.3f}, p = {r['p']:.3g}, "
            f"n = {r['n']} wingbeats in {r['n_trials']} trials"
        )
    return "\n".join(lines)
