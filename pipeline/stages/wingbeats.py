"""Wingbeats stage adapter: wings.parquet + body.parquet → wingbeats.parquet.

One row per wing × station × complete wingbeat (spec "Per-wingbeat table"). The
reversals come from ``wingbeat_table.find_reversals`` on each series' stroke angle,
smoothed over ``[smoothing] wing_window`` wingbeats; the wingbeat frequency that sets the
windows is ``[trial] wingbeat_hz``, else the one the wings stage settled (its table's
parameters), else an estimate from the stroke angles. Per wingbeat: the half-strokes'
mid-60 % pitch means, stroke and deviation extents, the phase against LF of the same
station, and the body's mean ω.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..config import WINGS, TrialConfig
from ..io import read_metadata
from ..parallel import thread_map
from ..runner import Context, Stage, StageResult, Table
from ..smoothing import lowess, window_samples
from ..wingbeat import estimate_wingbeat
from ..wingbeat_table import find_reversals, longest_gap, mid_mean, range_extent, wingbeat_rows
from . import wings as wings_stage

__all__ = ["COLUMNS", "STAGE", "wingbeat_table"]

COLUMNS = (
    "wing", "station", "wingbeat", "frame_start", "frame_end", "t_start_s", "period_s",
    "frequency_hz", "downstroke_fraction", "stroke_amplitude_deg", "stroke_mean_deg",
    "deviation_amplitude_deg", "deviation_mean_deg", "pitch_down_deg", "pitch_up_deg",
    "phase_deg", "roll_rate_mean", "pitch_rate_mean", "yaw_rate_mean",
)  # fmt: skip
UNITS = {
    "wingbeat": "count", "frame_start": "frame", "frame_end": "frame", "t_start_s": "s",
    "period_s": "s", "frequency_hz": "Hz", "downstroke_fraction": "1",
    "stroke_amplitude_deg": "deg", "stroke_mean_deg": "deg", "deviation_amplitude_deg": "deg",
    "deviation_mean_deg": "deg", "pitch_down_deg": "deg", "pitch_up_deg": "deg",
    "phase_deg": "deg", "roll_rate_mean": "rad/s", "pitch_rate_mean": "rad/s",
    "yaw_rate_mean": "rad/s",
}  # fmt: skip
MAX_GAP = 0.1  # longest NaN gap inside a listed wingbeat, periods (the spec)
MIN_HALF = 0.2  # shortest half-stroke, periods (shorter ones are noise wiggles)
MIN_SWEEP = 0.2  # smallest stroke sweep of a half-stroke, × the series' 5–95 % stroke range
PEAK_HALF = 0.2  # half-width of the fit at a reversal, periods
DEVIATION_WINDOW = 0.2  # LOWESS window for the deviation's extent, wingbeats (2 cycles/beat)


def _series(
    frames: np.ndarray,
    stroke: np.ndarray,
    deviation: np.ndarray,
    pitch: np.ndarray,
    omega: np.ndarray,
    fps: float,
    hz: float,
    smooth_window: int,
    smoothed: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """One wing × station → (columns of its complete wingbeats, every downstroke start, s).

    frames (F,) consecutive; stroke, deviation, pitch (F,) deg; omega (F, 3) rad/s body
    frame; smoothed : the stroke's LOWESS value and rate, the deviation's short-window
    LOWESS value (F,) each; times are (frame − frames[0]) / fps, shifted by the caller.
    """
    period = fps / hz  # samples
    finite = stroke[np.isfinite(stroke)]
    sweep = MIN_SWEEP * float(np.subtract(*np.percentile(finite, [95, 5]))) if finite.size else 0
    rev = find_reversals(
        stroke,
        fps,
        smooth_window=smooth_window,
        max_gap=int(MAX_GAP * period),
        min_half=MIN_HALF * period,
        min_sweep=sweep,
        peak_half=PEAK_HALF * period,
        period=period,
        smoothed=smoothed[:2],
    )
    times = np.arange(len(frames)) / fps
    t0, t1, t2, starts, down_falling = wingbeat_rows(rev, times, pitch)
    i0 = np.ceil(t0 * fps - 1e-9).astype(int)
    i2 = np.ceil(t2 * fps - 1e-9).astype(int)  # first frame of the next downstroke
    missing = ~(np.isfinite(stroke) & np.isfinite(deviation) & np.isfinite(pitch))
    keep = longest_gap(missing, i0, i2) <= MAX_GAP * period
    t0, t1, t2, i0, i2 = t0[keep], t1[keep], t2[keep], i0[keep], i2[keep]
    # The reversal values: a wingbeat's extent is from its ends' extreme to its middle one.
    at = {float(t): float(v) for t, v in zip(rev.t, rev.value, strict=True)}
    v0, v1, v2 = (np.array([at[float(x)] for x in ts]) for ts in (t0, t1, t2))
    ends = np.fmax(v0, v2) if down_falling else np.fmin(v0, v2)
    amp = np.abs(ends - v1)
    dev_amp, _ = range_extent(smoothed[2], i0, i2)
    _, dev_mean = range_extent(deviation, i0, i2)
    _, stroke_mean = range_extent(stroke, i0, i2)
    om = [range_extent(omega[:, k], i0, i2)[1] for k in range(3)]
    period_s = t2 - t0
    cols = {
        "frame_start": frames[0] + i0,
        "frame_end": frames[0] + i2 - 1,
        "t_start_s": t0,
        "period_s": period_s,
        "frequency_hz": 1.0 / period_s,
        "downstroke_fraction": (t1 - t0) / period_s,
        "stroke_amplitude_deg": amp,
        "stroke_mean_deg": stroke_mean,
        "deviation_amplitude_deg": dev_amp,
        "deviation_mean_deg": dev_mean,
        "pitch_down_deg": mid_mean(times, pitch, t0, t1),
        "pitch_up_deg": mid_mean(times, pitch, t1, t2),
        "roll_rate_mean": om[0],
        "pitch_rate_mean": om[1],
        "yaw_rate_mean": om[2],
    }
    return cols, starts


def phase_deg(t: np.ndarray, period: np.ndarray, ref_starts: np.ndarray) -> np.ndarray:
    """360 · (t − nearest reference start) / period wrapped into (−180°, 180°] (NaN without
    a reference). t, period (W,) s; ref_starts (R,) s, increasing."""
    if not len(ref_starts):
        return np.full(len(t), np.nan)
    j = np.clip(np.searchsorted(ref_starts, t), 1, max(len(ref_starts) - 1, 1))
    lo, hi = ref_starts[j - 1], ref_starts[np.minimum(j, len(ref_starts) - 1)]
    near = np.where(np.abs(t - lo) <= np.abs(hi - t), lo, hi)
    x = 360.0 * (t - near) / period
    return 180.0 - np.mod(180.0 - x, 360.0)


def wingbeat_table(
    wings: pd.DataFrame, body: pd.DataFrame, fps: float, hz: float, smooth_window: int
) -> tuple[pd.DataFrame, list[str]]:
    """wings.parquet and body.parquet rows → (wingbeats rows without ``trial``, warnings)."""
    omega_of = body.drop_duplicates("frame").set_index("frame")[["omega_x", "omega_y", "omega_z"]]
    # frame × series arrays, so that each LOWESS runs once over every series.
    # One row per (frame, wing, station) in wings.parquet: a pivot, no aggregation
    # (pivot_table's groupby is 3.5x slower at 100k frames).
    piv = wings.pivot(
        index="frame",
        columns=["wing", "station"],
        values=["stroke_deg", "deviation_deg", "pitch_deg", "time_s"],
    ).sort_index()
    frames_all = np.arange(piv.index.min(), piv.index.max() + 1) if len(piv) else np.empty(0, int)
    piv = piv.reindex(frames_all)
    series = list(dict.fromkeys((w, st) for _, w, st in piv.columns))
    arr = {
        c: piv[c][series].to_numpy(dtype=float)
        for c in ("stroke_deg", "deviation_deg", "pitch_deg")
    }
    dt = 1.0 / fps
    F = len(frames_all)
    if F >= 8:
        sm = lowess(arr["stroke_deg"], dt, smooth_window)
        dev_s = lowess(arr["deviation_deg"], dt, window_samples(DEVIATION_WINDOW, fps, hz)).value
        sm_v, sm_d = sm.value, sm.d1
    else:
        sm_v, sm_d, dev_s = (
            arr["stroke_deg"],
            np.full((F, len(series)), np.nan),
            arr["deviation_deg"],
        )
    omega = omega_of.reindex(frames_all).to_numpy(dtype=float)
    time0 = float(np.nanmin(piv["time_s"].to_numpy(dtype=float))) if F else 0.0
    parts, starts, notes = {}, {}, []
    order = {w: i for i, w in enumerate(WINGS)}

    def one(j: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
        return _series(
            frames_all,
            arr["stroke_deg"][:, j],
            arr["deviation_deg"][:, j],
            arr["pitch_deg"][:, j],
            omega,
            fps,
            hz,
            smooth_window,
            (sm_v[:, j], sm_d[:, j], dev_s[:, j]),
        )

    # The series are independent and their work is NumPy's: in threads, one per core.
    for (w, st), (cols, s) in zip(series, thread_map(one, range(len(series))), strict=True):
        cols["t_start_s"] = cols["t_start_s"] + time0
        parts[(w, st)], starts[(w, st)] = cols, s + time0
        if not len(cols["t_start_s"]):
            notes.append(f"{w} {st}: no complete wingbeat (stroke reversals not found or gaps)")
    rows = []
    for (w, st), cols in sorted(parts.items(), key=lambda kv: (order.get(kv[0][0], 9), kv[0][1])):
        n = len(cols["t_start_s"])
        ref = starts.get(("LF", st), np.empty(0))
        df = pd.DataFrame({"wing": w, "station": st, "wingbeat": np.arange(n), **cols})
        df["phase_deg"] = phase_deg(df["t_start_s"].to_numpy(), df["period_s"].to_numpy(), ref)
        rows.append(df)
    out = pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(columns=list(COLUMNS))
    out = out[list(COLUMNS)].astype(
        {"wingbeat": "int64", "frame_start": "int64", "frame_end": "int64"}
    )
    return out, notes


def _wingbeat_hz(ctx: Context, wings: pd.DataFrame) -> tuple[float | None, str]:
    cfg = ctx.config
    if cfg.wingbeat_hz is not None:
        return cfg.wingbeat_hz, "trial.toml"
    try:
        hz = read_metadata(ctx.out_dir / "wings.parquet").get("params", {}).get("wingbeat_hz_used")
    except (OSError, ValueError):
        hz = None
    if hz:
        return float(hz), "wings stage"
    piv = wings.pivot(index="frame", columns=["wing", "station"], values="stroke_deg").sort_index()
    est = estimate_wingbeat(piv.to_numpy(dtype=float), cfg.fps)
    return (est.hz, "stroke angle") if est else (None, f"none ({est.reason})")


def compute(ctx: Context) -> StageResult:
    cfg = ctx.config
    wings = ctx.table("wings.parquet")
    body = ctx.table("body.parquet")
    hz, source = _wingbeat_hz(ctx, wings)
    if hz is None or len(wings) == 0:
        ctx.warn(f"no wingbeat frequency ({source}): no wingbeats listed")
        table = pd.DataFrame({c: pd.Series(dtype=float) for c in COLUMNS})
        table = table.astype({"wing": object, "station": object})
        table = table.astype({c: "int64" for c in ("wingbeat", "frame_start", "frame_end")})
    else:
        window = window_samples(cfg.wing_window, cfg.fps, hz)
        table, notes = wingbeat_table(wings, body, cfg.fps, hz, window)
        for n in notes:
            ctx.warn(n)
    counts = table.groupby(["wing", "station"]).size()
    summary = {
        "wingbeat_hz": hz,
        "wingbeat_source": source,
        "wingbeats": {f"{w} {s}": int(n) for (w, s), n in counts.items()},
        "frequency_hz_median": float(table["frequency_hz"].median()) if len(table) else None,
    }
    return StageResult(
        {"wingbeats.parquet": Table(table, UNITS)},
        summary=summary,
        params={"wingbeat_hz_used": hz, "wingbeat_source": source},
    )


def _params(cfg: TrialConfig) -> dict:
    return {
        "fps": cfg.fps,
        "first_frame": cfg.first_frame,
        "wingbeat_hz": cfg.wingbeat_hz,
        "wing_window": cfg.wing_window,
        "max_gap_periods": MAX_GAP,
        "min_half_periods": MIN_HALF,
        "min_sweep": MIN_SWEEP,
    }


STAGE = Stage(
    name="wingbeats",
    outputs=("wingbeats.parquet",),
    compute=compute,
    inputs=lambda cfg: [],
    params=_params,
    skip=wings_stage.STAGE.skip,
    requires=("wings", "body"),
)
