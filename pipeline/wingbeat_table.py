"""Per-wingbeat kinematics: half-strokes split at the stroke reversals (spec "Per-wingbeat table").

Pure math on one wing × station series (arrays in, arrays out); the stage
(``stages/wingbeats.py``) builds the table. Method:

1. The stroke angle φw is smoothed (local-cubic LOWESS, ``smooth_window`` samples); gaps of
   at most ``max_gap`` samples in the smoothed value and rate are bridged by a cubic spline
   through the smoothed samples, longer gaps split the series into segments.
2. Reversals are the sign changes of the smoothed stroke rate, placed between two frames
   by linear interpolation of the rate (sub-frame times: at 35 Hz and 4000 fps a frame is
   3° of phase). Noise wiggles are pruned: while a half-stroke is shorter than
   ``min_half`` samples or sweeps less than ``min_sweep`` deg, its two reversals are
   dropped (the weakest such half-stroke first), which keeps maxima and minima alternating.
   With few samples per wingbeat (the smoother spans more than half of one, e.g. 200 fps
   motion capture) the extremes of the cubic spline through the raw samples serve instead.
3. Each reversal's time and φw are the extreme of a sinusoid (at the local wingbeat
   frequency) fitted by least squares to the raw φw within ± ``peak_half`` samples of it
   (the smoothed value would be pulled in at the peak).
4. The downstroke is, per series, the kind of half-stroke (φw falling or rising) whose
   median mean pitch is lower; a wingbeat runs from a downstroke start to the next one.

Times are in s, angles in deg; F frames per series.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from .smoothing import lowess

__all__ = ["Reversals", "find_reversals", "mid_mean", "wingbeat_rows"]

MID = (0.2, 0.8)  # the middle 60 % of a half-stroke, for its mean pitch


@dataclass(frozen=True)
class Reversals:
    """Stroke reversals of one series, in time order.

    t : (R,) s, sub-frame; value : (R,) φw at the reversal, deg; is_max : (R,) bool, a
    maximum of φw (else a minimum); segment : (R,) int, the gap-free stretch it lies in.
    """

    t: np.ndarray
    value: np.ndarray
    is_max: np.ndarray
    segment: np.ndarray


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of every run of True in a 1-D mask."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _bridge(y: np.ndarray, max_gap: int) -> np.ndarray:
    """y (F,) with NaN runs of at most max_gap samples, inside the series, filled by a cubic
    spline through the finite samples; longer runs and the ends stay NaN."""
    ok = np.isfinite(y)
    if ok.sum() < 4 or ok.all():
        return y
    out = y.copy()
    idx = np.arange(len(y))
    spline = CubicSpline(idx[ok], y[ok])
    first, last = np.flatnonzero(ok)[[0, -1]]
    for a, b in _runs(~ok):
        if a > first and b <= last and b - a <= max_gap:
            out[a:b] = spline(idx[a:b])
    return out


def _prune(t: np.ndarray, v: np.ndarray, seg: np.ndarray, min_dt: float, min_sweep: float):
    """Indices of the reversals kept: drop the two ends of the weakest too-short (in time or
    sweep) half-stroke until none is left. Half-strokes across segments do not count."""
    keep = np.arange(len(t))
    while len(keep) > 1:
        dt = np.diff(t[keep])
        sweep = np.abs(np.diff(v[keep]))
        same = seg[keep][1:] == seg[keep][:-1]
        bad = same & ((dt < min_dt) | (sweep < min_sweep))
        if not bad.any():
            break
        k = int(np.flatnonzero(bad)[np.argmin(sweep[bad])])
        keep = np.delete(keep, [k, k + 1])
    return keep


def _vertices(
    times: np.ndarray,
    y: np.ndarray,
    t0: np.ndarray,
    half: float,
    w: np.ndarray,
    is_max: np.ndarray,
    fps: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The extremes near t0 (R,) → (times s, φw deg), each (R,): of the least-squares
    sinusoid a + b cos w(t − t0) + c sin w(t − t0) fitted to the finite (t, y) within ± half
    s of t0, at w (R,) rad/s; (t0, NaN) where fewer than 5 samples, or the extreme leaves the
    window. A sinusoid rather than a quadratic: exact for a sinusoidal stroke at any
    sampling, so a few samples per wingbeat (motion capture at 200 fps) still serve. All
    reversals at once: the 3 × 3 normal equations of each, solved as one batch."""
    R, F = len(t0), len(y)
    t_out, v_out = t0.astype(float).copy(), np.full(R, np.nan)
    if R == 0:
        return t_out, v_out
    k = int(np.ceil(half * fps)) + 1
    idx = np.round(t0 * fps).astype(int)[:, None] + np.arange(-k, k + 1)  # (R, K)
    inside = (idx >= 0) & (idx < F)
    idx = np.clip(idx, 0, F - 1)
    dt = times[idx] - t0[:, None]
    yy = y[idx]
    sel = inside & np.isfinite(yy) & (np.abs(dt) <= half)
    good = (sel.sum(axis=1) >= 5) & np.isfinite(w)
    if not good.any():
        return t_out, v_out
    u = np.where(np.isfinite(w), w, 0.0)[:, None] * dt
    A = np.stack([np.ones_like(u), np.cos(u), np.sin(u)], axis=-1) * sel[..., None]  # (R, K, 3)
    M = np.einsum("rki,rkj->rij", A[good], A[good])
    b = np.einsum("rki,rk->ri", A[good], np.where(sel, yy, 0.0)[good])
    coef = np.einsum("rij,rj->ri", np.linalg.pinv(M), b)  # pinv: a degenerate window → 0s
    a, bc, cs = coef.T
    sign = np.where(is_max[good], 1.0, -1.0)
    shift = np.arctan2(sign * cs, sign * bc) / w[good]
    ok = np.abs(shift) <= half
    gi = np.flatnonzero(good)
    t_out[gi[ok]] += shift[ok]
    v_out[gi[ok]] = (a + sign * np.hypot(bc, cs))[ok]
    return t_out, v_out


def find_reversals(
    stroke: np.ndarray,
    fps: float,
    *,
    smooth_window: int,
    max_gap: int,
    min_half: float,
    min_sweep: float,
    peak_half: float,
    period: float = np.inf,
    smoothed: tuple[np.ndarray, np.ndarray] | None = None,
) -> Reversals:
    """The stroke reversals of one series (see the module docstring).

    stroke : (F,) φw, deg, NaN where unknown; fps : frames per s; smooth_window : LOWESS
    window, samples (≥ 7); max_gap : longest NaN run bridged, samples; min_half : shortest
    half-stroke, samples; min_sweep : smallest φw sweep of a half-stroke, deg; peak_half :
    half-width of the quadratic fit at a reversal, samples (≥ 2 used).
    """
    stroke = np.asarray(stroke, dtype=float)
    F = len(stroke)
    empty = Reversals(np.empty(0), np.empty(0), np.empty(0, bool), np.empty(0, int))
    if np.isfinite(stroke).sum() < max(smooth_window, 8):
        return empty
    idx = np.arange(F)
    ok_raw = np.isfinite(stroke)
    if 2 * smooth_window <= period:
        if smoothed is None:
            sm = lowess(stroke, 1.0 / fps, smooth_window)
            smoothed = (sm.value, sm.d1)
        sm_value, sm_rate = smoothed
        rate = _bridge(sm_rate, max_gap)
        ok = np.isfinite(rate)
        seg_of = np.cumsum(~ok)  # a new segment after every unbridged NaN
        both = ok[:-1] & ok[1:]
        r0, r1 = rate[:-1], rate[1:]
        cross = np.flatnonzero(both & (np.sign(r0) != np.sign(r1)) & (r0 != 0))
        x = cross + r0[cross] / (r0[cross] - r1[cross])  # linear zero of the rate
        is_max = r0[cross] > 0
        seg = seg_of[cross]
        value_sm = np.interp(x, idx, _bridge(sm_value, max_gap))
    else:
        # Few samples per wingbeat (the smallest smoother spans more than half of one): the
        # cubic spline through the raw samples, its extremes where its derivative vanishes.
        spline = CubicSpline(idx[ok_raw], stroke[ok_raw])
        x = spline.derivative().roots(extrapolate=False)
        x = x[np.isfinite(x)]
        is_max = spline(x, 2) < 0
        missing = ~ok_raw
        seg_of = np.zeros(F, dtype=int)
        for a, b in _runs(missing):
            if b - a > max_gap:
                seg_of[a:] += 1
        seg = seg_of[np.clip(np.round(x).astype(int), 0, F - 1)]
        near = np.abs(x[:, None] - idx[ok_raw][None, :]).min(axis=1) if x.size else x
        keep0 = near <= max(max_gap, 1)  # not inside an unbridged gap
        x, is_max, seg = x[keep0], is_max[keep0], seg[keep0]
        value_sm = spline(x)
    t = x / fps
    keep = _prune(t, value_sm, seg, min_half / fps, min_sweep)
    t, is_max, seg = t[keep], is_max[keep], seg[keep]
    times = np.arange(F) / fps
    half = max(peak_half, 2.0) / fps
    # The local angular frequency: a half-stroke is half a period (global w at the ends).
    dt = np.diff(t)
    near = np.full(len(t), np.nan)
    if len(t) > 1:
        near = np.nanmean(np.stack([np.r_[np.nan, dt], np.r_[dt, np.nan]]), axis=0)
    w = np.pi / near
    t1, v1 = _vertices(times, stroke, t, half, w, is_max, fps)
    # Refit once centred on the first fit's extreme (a centred window is least biased).
    t2, v2 = _vertices(times, stroke, t1, half, w, is_max, fps)
    first = np.isfinite(v1)
    t_fit, value = np.where(first, t2, t1), np.where(first, v2, np.nan)
    # The fitted time replaces the rate's zero only when it stays between its neighbours.
    order_ok = np.all(np.diff(t_fit) > 0) if len(t_fit) > 1 else True
    return Reversals(t_fit if order_ok else t, value, is_max, seg)


def mid_mean(times: np.ndarray, y: np.ndarray, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """Mean of y over the samples with time in the middle 60 % of [t0, t1] (each (H,)) → (H,).

    times : (F,) s, increasing; y : (F,) (NaN ignored; NaN when no finite sample)."""
    d = t1 - t0
    return range_mean(times, y, t0 + MID[0] * d, t0 + MID[1] * d)


def range_mean(times: np.ndarray, y: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean of the finite y with a ≤ time ≤ b, per interval (vectorised by cumulative sums)."""
    ok = np.isfinite(y)
    cs = np.concatenate([[0.0], np.cumsum(np.where(ok, y, 0.0))])
    cn = np.concatenate([[0], np.cumsum(ok)])
    i = np.searchsorted(times, a, side="left")
    j = np.searchsorted(times, b, side="right")
    n = cn[j] - cn[i]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (cs[j] - cs[i]) / np.maximum(n, 1), np.nan)


def range_extent(y: np.ndarray, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(max − min, mean) of the finite y[i:j] per interval; NaN where none is finite.

    Intervals in time order and not overlapping (a series' wingbeats) are reduced at once
    (``reduceat`` over the interleaved bounds); any others one by one."""
    i, j = np.asarray(i, dtype=int), np.asarray(j, dtype=int)
    amp, mean = np.full(len(i), np.nan), np.full(len(i), np.nan)
    if not len(i):
        return amp, mean
    bounds = np.ravel(np.column_stack([i, j]))
    if np.all(j > i) and np.all(np.diff(bounds) >= 0):
        ypad = np.append(y, np.nan)  # a bound may be len(y)
        with np.errstate(invalid="ignore"):
            hi = np.fmax.reduceat(ypad, bounds)[::2]
            lo = np.fmin.reduceat(ypad, bounds)[::2]
        amp = hi - lo
        ok = np.isfinite(y)
        cs = np.concatenate([[0.0], np.cumsum(np.where(ok, y, 0.0))])
        cn = np.concatenate([[0], np.cumsum(ok)])
        n = cn[j] - cn[i]
        mean = np.where(n > 0, (cs[j] - cs[i]) / np.maximum(n, 1), np.nan)
        return amp, mean
    for k, (a, b) in enumerate(zip(i, j, strict=True)):
        seg = y[a:b]
        seg = seg[np.isfinite(seg)]
        if seg.size:
            amp[k], mean[k] = seg.max() - seg.min(), seg.mean()
    return amp, mean


def longest_gap(missing: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Longest run of True in missing[i:j] per interval (samples)."""
    out = np.zeros(len(i), dtype=int)
    runs = _runs(missing)
    if not runs:
        return out
    a = np.array([r[0] for r in runs])
    b = np.array([r[1] for r in runs])
    for k, (lo, hi) in enumerate(zip(i, j, strict=True)):
        lens = np.minimum(b, hi) - np.maximum(a, lo)
        out[k] = max(int(lens.max()), 0)
    return out


def wingbeat_rows(
    rev: Reversals, times: np.ndarray, pitch: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """Wingbeats from reversals → (t0, t1, t2) downstroke start, upstroke start, next
    downstroke start (each (W,), s), every downstroke start found (complete wingbeat or
    not, s), and whether the downstroke is the falling half-stroke.

    The downstroke is the kind of half-stroke (φw falling from a maximum, or rising from a
    minimum) whose median mean pitch ψw is lower. Only triples of consecutive reversals in
    one segment count. times : (F,) s; pitch : (F,) ψw, deg.
    """
    t, seg = rev.t, rev.segment
    if len(t) < 3:
        e = np.empty(0)
        return e, e, e, t[rev.is_max], True
    means = range_mean(times, pitch, t[:-1], t[1:])
    ok = (seg[1:] == seg[:-1]) & np.isfinite(means)
    falling = rev.is_max[:-1]
    fall, rise = (means[ok & f] for f in (falling, ~falling))
    # Without both kinds the falling one is taken (the generator's and the thesis's sign).
    down_is_falling = not (fall.size and rise.size and np.median(rise) < np.median(fall))
    start = rev.is_max if down_is_falling else ~rev.is_max
    k = np.flatnonzero(start[:-2] & (seg[:-2] == seg[2:]))
    return t[k], t[k + 1], t[k + 2], t[start], bool(down_is_falling)
