"""phase_average, asymmetry and regress: DataFrames in, DataFrames (or a Regression) out.

Angles deg, rates rad/s, as in the tables they read (wings.parquet, wingbeats.parquet).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.interpolate import CubicSpline

__all__ = ["PAIRS", "Regression", "asymmetry", "phase_average", "regress"]

PAIRS = {"fore": ("LF", "RF"), "hind": ("LH", "RH")}
_MIN_SAMPLES = 4  # a half-stroke with fewer finite samples is left out of the average


def _trials(df: pd.DataFrame) -> pd.Series:
    return df["trial"].astype(str) if "trial" in df.columns else pd.Series("", index=df.index)


def phase_average(
    wings: pd.DataFrame,
    wingbeats: pd.DataFrame,
    n: int = 50,
    columns: Sequence[str] = ("stroke_deg", "deviation_deg", "pitch_deg"),
) -> pd.DataFrame:
    """Ensemble mean and SD over half-strokes, on an n-point phase grid (thesis Fig. 4.20).

    Each half-stroke of every wingbeat (downstroke: t_start to t_start + downstroke_fraction
    × period; upstroke: from there to t_start + period) is resampled at phase
    0, 1/(n−1), …, 1 by the cubic spline through its finite samples (half-strokes with
    fewer than 4 are left out; NaN where a grid point lies more than 1.5 frames beyond the
    finite samples, e.g. an end inside a gap, rather than an extrapolated value), then
    averaged per wing × station × half over wingbeats and
    trials. wings : wings.parquet rows (frame × wing × station, time_s); wingbeats :
    wingbeats.parquet rows; both may hold many trials (``trial`` column).

    Returns a long table: wing, station, half ("down" | "up"), phase (0–1), <col>_mean,
    <col>_sd (ddof 1; NaN for a single half-stroke), n_halfstrokes.
    """
    cols = list(columns)
    grid = np.linspace(0.0, 1.0, n)
    w = wings.assign(_trial=_trials(wings))
    b = wingbeats.assign(_trial=_trials(wingbeats))
    series = {k: g.sort_values("time_s") for k, g in w.groupby(["_trial", "wing", "station"])}
    curves: dict[tuple[str, str, str], list[np.ndarray]] = {}
    for key, beats in b.groupby(["_trial", "wing", "station"]):
        g = series.get(key)
        if g is None:
            continue
        t = g["time_s"].to_numpy(dtype=float)
        dt = float(np.nanmedian(np.diff(t))) if t.size > 1 else 0.0  # one frame, s
        y = g[cols].to_numpy(dtype=float)
        t0 = beats["t_start_s"].to_numpy(dtype=float)
        period = beats["period_s"].to_numpy(dtype=float)
        t1 = t0 + beats["downstroke_fraction"].to_numpy(dtype=float) * period
        uniform = t.size > 1 and np.allclose(np.diff(t), dt, rtol=1e-9, atol=0.0)
        for half, (a, e) in (("down", (t0, t1)), ("up", (t1, t0 + period))):
            lo, hi = np.searchsorted(t, a, "left"), np.searchsorted(t, e, "right")
            tqs = a[:, None] + grid * (e - a)[:, None]  # (half-strokes, n) query times
            done = _gap_free_fits(t, y, lo, hi, tqs, dt) if uniform else {}
            for h, (i, j) in enumerate(zip(lo, hi, strict=True)):  # one spline each
                if h in done:
                    if np.isfinite(done[h]).any():
                        curves.setdefault((key[1], key[2], half), []).append(done[h])
                    continue
                seg, ys = t[i:j], y[i:j]
                out = np.full((n, len(cols)), np.nan)
                tq = tqs[h]
                fin = np.isfinite(ys)
                # Columns with the same finite samples (usually all: a wing's angles come
                # from one pose) share one spline fit over their stacked values.
                for ok, cs in _same_masks(fin):
                    if ok.sum() >= _MIN_SAMPLES:
                        v = CubicSpline(seg[ok], ys[np.ix_(ok, cs)], axis=0)(tq)
                        # The sub-frame reversal times lie up to a frame beyond the samples;
                        # farther (an end inside a gap) a cubic would be extrapolated into
                        # invented values: NaN there.
                        ts = seg[ok]
                        reach = 1.5 * dt
                        v[(tq < ts[0] - reach) | (tq > ts[-1] + reach)] = np.nan
                        out[:, cs] = v
                if np.isfinite(out).any():
                    curves.setdefault((key[1], key[2], half), []).append(out)
    keys = sorted(curves)
    if not keys:
        empty = {"wing": [], "station": [], "half": [], "phase": []}
        empty |= {f"{c}_{s}": [] for c in cols for s in ("mean", "sd")}
        return pd.DataFrame({**empty, "n_halfstrokes": []})
    stats = []
    for k in keys:
        arr = np.stack(curves[k])  # (H, n, C)
        cnt = np.isfinite(arr).sum(axis=0)
        total = np.where(np.isfinite(arr), arr, 0.0).sum(axis=0)
        mean = np.where(cnt > 0, total / np.maximum(cnt, 1), np.nan)
        dev = np.where(np.isfinite(arr), arr - mean, 0.0)
        sd = np.where(cnt > 1, np.sqrt((dev**2).sum(axis=0) / np.maximum(cnt - 1, 1)), np.nan)
        stats.append((mean, sd))
    # One frame built from whole columns (a frame per wing × station × half, filled column
    # by column, took a third of the function's time).
    out: dict[str, np.ndarray] = {
        name: np.repeat([k[i] for k in keys], n)
        for i, name in enumerate(("wing", "station", "half"))
    }
    out["phase"] = np.tile(grid, len(keys))
    for c, name in enumerate(cols):
        out[f"{name}_mean"] = np.concatenate([m[:, c] for m, _ in stats])
        out[f"{name}_sd"] = np.concatenate([sd[:, c] for _, sd in stats])
    out["n_halfstrokes"] = np.repeat([len(curves[k]) for k in keys], n)
    return pd.DataFrame(out)


_CHUNK = 16  # half-strokes per stacked fit (its evaluation grows with the square)


def _gap_free_fits(
    t: np.ndarray, y: np.ndarray, lo: np.ndarray, hi: np.ndarray, tqs: np.ndarray, dt: float
) -> dict[int, np.ndarray]:
    """The half-strokes of a uniformly sampled series (t (F,), y (F, C)) with no NaN, fitted
    as in ``phase_average`` but many per CubicSpline call → {half-stroke: (n, C)}.

    On equally spaced samples a cubic spline (not-a-knot ends) is the same in the sample
    index k = (t − t_i) / dt as in time, so half-strokes with the same number of samples
    share one fit over their stacked columns, each evaluated at its own query times tqs[h]
    (the stacked fit is evaluated at all of them; each takes its own block).
    """
    C, n = y.shape[1], tqs.shape[1]
    by_len: dict[int, list[int]] = {}
    for h, (i, j) in enumerate(zip(lo, hi, strict=True)):
        if j - i >= _MIN_SAMPLES and np.isfinite(y[i:j]).all():
            by_len.setdefault(int(j - i), []).append(h)
    out, reach = {}, 1.5 * dt
    for m, hs in by_len.items():
        for c in range(0, len(hs), _CHUNK):
            ch = hs[c : c + _CHUNK]
            Y = np.concatenate([y[lo[h] : lo[h] + m] for h in ch], axis=1)  # (m, G·C)
            u = np.concatenate([(tqs[h] - t[lo[h]]) / dt for h in ch])  # (G·n,)
            V = CubicSpline(np.arange(m, dtype=float), Y, axis=0)(u)
            V = V.reshape(len(ch), n, len(ch), C)
            for k, h in enumerate(ch):
                v = V[k, :, k, :].copy()
                tq = tqs[h]
                v[(tq < t[lo[h]] - reach) | (tq > t[lo[h] + m - 1] + reach)] = np.nan
                out[h] = v
    return out


def _same_masks(fin: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Columns of a finite mask (N, C) grouped by identical masks: [(mask (N,), columns)]."""
    groups: dict[bytes, tuple[np.ndarray, list[int]]] = {}
    for c in range(fin.shape[1]):
        groups.setdefault(fin[:, c].tobytes(), (fin[:, c], []))[1].append(c)
    return [(ok, np.array(cs)) for ok, cs in groups.values()]


ASYM_COLUMNS = (
    "trial", "pair", "station", "wingbeat", "t_start_s", "pitch_down_diff_deg",
    "pitch_up_diff_deg", "pitch_mean_diff_deg", "stroke_amplitude_diff_deg", "phase_deg",
    "roll_rate_mean", "pitch_rate_mean", "yaw_rate_mean",
)  # fmt: skip


def asymmetry(wingbeats: pd.DataFrame) -> pd.DataFrame:
    """Left − right per wingbeat: one row per trial × pair × station × left-wing wingbeat.

    Each left wingbeat is paired with the right wingbeat of the same trial and station
    whose start is nearest in time, within half a period (else it is left out). Columns:
    pitch_down_diff_deg, pitch_up_diff_deg, pitch_mean_diff_deg (the mean of the two
    half-stroke means, left − right), stroke_amplitude_diff_deg, phase_deg (left − right,
    in (−180°, 180°]), and the body's roll/pitch/yaw_rate_mean over the left wingbeat.
    """
    b = wingbeats.assign(trial=_trials(wingbeats))
    b = b.assign(pitch_mean=(b["pitch_down_deg"] + b["pitch_up_deg"]) / 2)
    parts = []
    for pair, (lw, rw) in PAIRS.items():
        left = b[b["wing"] == lw].sort_values("t_start_s")
        right = b[b["wing"] == rw].sort_values("t_start_s")
        if left.empty or right.empty:
            continue
        cols = ["trial", "station", "t_start_s", "pitch_down_deg", "pitch_up_deg",
                "pitch_mean", "stroke_amplitude_deg", "phase_deg"]  # fmt: skip
        m = pd.merge_asof(
            left,
            right[cols].assign(t_right=right["t_start_s"]),
            on="t_start_s",
            by=["trial", "station"],
            direction="nearest",
            suffixes=("", "_r"),
        )
        m = m[(m["t_start_s"] - m["t_right"]).abs() <= m["period_s"] / 2]
        dphase = m["phase_deg"] - m["phase_deg_r"]
        parts.append(
            pd.DataFrame(
                {
                    "trial": m["trial"],
                    "pair": pair,
                    "station": m["station"],
                    "wingbeat": m["wingbeat"],
                    "t_start_s": m["t_start_s"],
                    "pitch_down_diff_deg": m["pitch_down_deg"] - m["pitch_down_deg_r"],
                    "pitch_up_diff_deg": m["pitch_up_deg"] - m["pitch_up_deg_r"],
                    "pitch_mean_diff_deg": m["pitch_mean"] - m["pitch_mean_r"],
                    "stroke_amplitude_diff_deg": m["stroke_amplitude_deg"]
                    - m["stroke_amplitude_deg_r"],
                    "phase_deg": 180.0 - np.mod(180.0 - dphase, 360.0),
                    "roll_rate_mean": m["roll_rate_mean"],
                    "pitch_rate_mean": m["pitch_rate_mean"],
                    "yaw_rate_mean": m["yaw_rate_mean"],
                }
            )
        )
    if not parts:
        return pd.DataFrame({c: [] for c in ASYM_COLUMNS})
    return pd.concat(parts, ignore_index=True)[list(ASYM_COLUMNS)]


@dataclass(frozen=True)
class Regression:
    """OLS of y on x: slope with its confidence interval (low, high), intercept, Pearson r,
    the slope's two-sided p, n points used (rows with NaN in x or y are dropped)."""

    slope: float
    slope_ci: tuple[float, float]
    intercept: float
    r: float
    p: float
    n: int


def regress(
    df: pd.DataFrame, x: str, y: str, *, alpha: float = 0.05, groups: str | None = None
) -> Regression:
    """Ordinary least squares of df[y] on df[x] with an intercept (statsmodels OLS).

    alpha : 1 − the confidence level of slope_ci (0.05: 95 %). groups : a column whose
    values are clusters (e.g. "trial" when x is constant within a trial): the slope's
    standard error is then cluster-robust (and the interval uses t with G − 1 degrees of
    freedom for G groups), as wingbeats of one flight are not independent.
    Fewer than 3 points (or x constant) give NaN.
    """
    import statsmodels.api as sm

    cols = [x, y] + ([groups] if groups else [])
    d = df[cols].dropna()
    n = len(d)
    xv, yv = d[x].to_numpy(dtype=float), d[y].to_numpy(dtype=float)
    if n < 3 or np.ptp(xv) == 0:
        nan = float("nan")
        return Regression(nan, (nan, nan), nan, nan, nan, n)
    model = sm.OLS(yv, sm.add_constant(xv))
    if groups and d[groups].nunique() > 1:
        codes = pd.factorize(d[groups])[0]
        # t quantiles with G − 1 degrees of freedom: with a few trials the normal ones
        # would make the interval too narrow.
        fit = model.fit(cov_type="cluster", cov_kwds={"groups": codes}, use_t=True)
    else:
        fit = model.fit()
    lo, hi = fit.conf_int(alpha)[1]
    r = float(np.corrcoef(xv, yv)[0, 1]) if np.ptp(yv) > 0 else float("nan")
    return Regression(
        float(fit.params[1]), (float(lo), float(hi)), float(fit.params[0]), r,
        float(fit.pvalues[1]), n,
    )  # fmt: skip
