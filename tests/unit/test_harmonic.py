"""The wingbeat-aware smoother (``pipeline/harmonic.py``) against exact answers.

Tolerances: float64 rounding through P × P solves of tricube-weighted normal matrices
(condition ≲ 1e6 for the windows here), so 1e-8 relative for values and their derivatives.
"""

from __future__ import annotations

import numpy as np
import pytest

from dfpipe.pipeline.harmonic import (
    choose,
    choose_each,
    choose_many,
    harmonic_smooth,
    max_harmonics,
    n_params,
)
from dfpipe.pipeline.smoothing import _tricube, lowess

FPS, HZ = 1000.0, 35.0
DT = 1.0 / FPS


def _reference(y: np.ndarray, n: int, H: int, min_points: int) -> np.ndarray:
    """Every sample's window built and solved on its own (3, F): value, d/dt, d²/dt²."""
    F = len(y)
    half = (n - 1) // 2
    out = np.full((3, F), np.nan)
    w0 = 2 * np.pi * HZ * DT
    for i in range(F):
        if not np.isfinite(y[i]):
            continue
        s = min(max(i - half, 0), F - n)
        k = np.arange(s, s + n) - i
        h = np.abs(k).max() + 1.0
        ok = np.isfinite(y[s : s + n])
        if ok.sum() < min_points:
            continue
        u = k / h
        cols = [u**p for p in range(4)]
        for m in range(1, H + 1):
            cols += [np.cos(m * w0 * k), np.sin(m * w0 * k)]
        X = np.stack(cols, axis=1)[ok]
        wt = _tricube(u)[ok]
        beta = np.linalg.solve(X.T @ (wt[:, None] * X), X.T @ (wt * y[s : s + n][ok]))
        ms = np.arange(1, H + 1) * w0
        out[0, i] = beta[0] + beta[4::2].sum()
        out[1, i] = (beta[1] / h + (ms * beta[5::2]).sum()) / DT
        out[2, i] = (2 * beta[2] / h**2 - (ms**2 * beta[4::2]).sum()) / DT**2
    return out


def _signal(t: np.ndarray) -> tuple[np.ndarray, ...]:
    """A cubic trend plus two wingbeat harmonics, its first and second derivatives."""
    w = 2 * np.pi * HZ
    c = np.array([0.3, -1.0, 4.0, -20.0])
    y = c[0] + c[1] * t + c[2] * t**2 + c[3] * t**3
    y = y + 0.5 * np.cos(w * t + 0.3) + 0.2 * np.sin(2 * w * t)
    d1 = c[1] + 2 * c[2] * t + 3 * c[3] * t**2
    d1 = d1 - 0.5 * w * np.sin(w * t + 0.3) + 0.4 * w * np.cos(2 * w * t)
    d2 = 2 * c[2] + 6 * c[3] * t - 0.5 * w**2 * np.cos(w * t + 0.3) - 0.8 * w**2 * np.sin(2 * w * t)
    return y, d1, d2


@pytest.mark.parametrize("gaps", [False, True])
def test_trend_plus_harmonics_reproduced_exactly(gaps):
    t = np.arange(400) * DT
    y, d1, d2 = _signal(t)
    if gaps:
        y = y.copy()
        y[[50, 51, 52, 200, 390]] = np.nan
    sm = harmonic_smooth(y, DT, 85, HZ, 2)
    ok = np.isfinite(y)
    np.testing.assert_allclose(sm.value[ok], y[ok], atol=1e-9)
    np.testing.assert_allclose(sm.d1[ok], d1[ok], rtol=1e-7, atol=1e-6 * np.abs(d1).max())
    np.testing.assert_allclose(sm.d2[ok], d2[ok], rtol=1e-7, atol=1e-6 * np.abs(d2).max())
    assert np.isnan(sm.value[~ok]).all()


@pytest.mark.parametrize("H", [0, 1, 3])
@pytest.mark.parametrize("gaps", [False, True])
def test_correlation_form_equals_the_per_sample_fits(H, gaps):
    rng = np.random.default_rng(3)
    F, n = 300, 61
    y = np.cumsum(rng.normal(size=F)) + rng.normal(size=F)
    if gaps:
        y[rng.random(F) < 0.08] = np.nan
        y[100:130] = np.nan  # a gap longer than half the window: NaN next to it
    mp = max(n_params(H) + 2, n // 2)
    sm = harmonic_smooth(y, DT, n, HZ, H)
    ref = _reference(y, n, H, mp)
    for got, want in zip((sm.value, sm.d1, sm.d2), ref, strict=True):
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        ok = np.isfinite(want)
        np.testing.assert_allclose(got[ok], want[ok], rtol=1e-8, atol=1e-8 * np.abs(want[ok]).max())


def test_no_harmonics_is_the_lowess_cubic():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(200, 3))
    a, b = harmonic_smooth(y, DT, 41, HZ, 0), lowess(y, DT, 41)
    for u, v in ((a.value, b.value), (a.d1, b.d1), (a.d2, b.d2)):
        np.testing.assert_allclose(u, v, rtol=1e-9, atol=1e-9 * np.abs(v).max())


def test_choose_widens_the_window_with_the_noise_and_finds_the_harmonics():
    rng = np.random.default_rng(1)
    t = np.arange(2000) * DT
    # Outside the model: the oscillation's amplitude drifts (by half in 0.2 s), so a long
    # window is biased, and only noise makes it worth that.
    y = _signal(t)[0] + 0.3 * np.sin(2 * np.pi * 5 * t) * np.cos(2 * np.pi * HZ * t)
    windows = np.round(np.array([0.5, 1, 2, 3, 4, 6]) * FPS / HZ)
    low = choose(y + rng.normal(0, 1e-3, t.size), DT, HZ, windows, (0, 1, 2, 3))
    high = choose(y + rng.normal(0, 0.1, t.size), DT, HZ, windows, (0, 1, 2, 3))
    assert low.harmonics >= 2 and high.harmonics >= 2  # the signal holds two
    assert high.window > low.window
    # The residual RMS of the chosen fit estimates the noise (within 15 %).
    assert high.noise == pytest.approx(0.1, rel=0.15)
    assert max_harmonics(200.0, 35.0) == 2


def test_undetermined_windows_are_nan():
    y = np.full(200, np.nan)
    y[::9] = 1.0  # 7 valid samples per 61-sample window: below min_points
    sm = harmonic_smooth(y, DT, 61, HZ, 1)
    assert np.isnan(sm.value).all()


def test_choose_each_is_choose_per_record():
    rng = np.random.default_rng(4)
    t = np.arange(600) * DT
    y = _signal(t)[0] + 0.3 * np.sin(2 * np.pi * 5 * t) * np.cos(2 * np.pi * HZ * t)
    recs = np.stack([y + rng.normal(0, s, t.size) for s in (1e-3, 0.03, 0.3)], axis=1)
    recs = np.stack([recs, 2 * recs], axis=2)  # (F, 3 records, 2 series)
    recs[100:110, 1] = np.nan
    windows = np.round(np.array([0.5, 1, 2, 3, 6]) * FPS / HZ)
    win, H = choose_each(recs, DT, HZ, windows, (0, 1, 2))
    for n in range(3):
        one = choose(recs[:, n], DT, HZ, windows, (0, 1, 2))
        assert (win[n], H[n]) == (one.window, one.harmonics)
    assert win[2] > win[0]  # more noise, a longer window


def test_choose_many_is_choose_per_array():
    """One pass over the candidates for several arrays (the body's quaternion and centre of
    mass) gives each the choice, score and noise ``choose`` gives it alone."""
    rng = np.random.default_rng(8)
    t = np.arange(600) * DT
    y = _signal(t)[0]
    a = np.stack([y + rng.normal(0, 1e-3, t.size), -y + rng.normal(0, 1e-3, t.size)], axis=1)
    b = (3 * y + rng.normal(0, 0.3, t.size))[:, None] * np.ones(3)
    a[200:215] = b[200:215] = np.nan
    windows = np.round(np.array([0.5, 1, 2, 3, 6]) * FPS / HZ)
    many = choose_many([a, b], DT, HZ, windows, (0, 1, 2))
    for arr, got in zip((a, b), many, strict=True):
        one = choose(arr, DT, HZ, windows, (0, 1, 2))
        assert (got.window, got.harmonics) == (one.window, one.harmonics)
        assert got.gcv == pytest.approx(one.gcv, rel=1e-12)
        assert got.noise == pytest.approx(one.noise, rel=1e-12)
    assert many[1].window > many[0].window  # more noise, a longer window


def test_series_sharing_gaps_reuse_the_row_solves_exactly():
    """The per-row solves of a gap pattern are cached (the quaternion and the Euler angles
    share theirs); a second series with the same gaps gets its own fit, not the first's."""
    from dfpipe.pipeline import harmonic

    rng = np.random.default_rng(3)
    F, dt, hz = 700, 1 / 4000, 35.0
    t = np.arange(F) * dt
    gaps = rng.random(F) < 0.05
    gaps[:4] = gaps[-9:-6] = True
    y1 = np.sin(2 * np.pi * hz * t) + 40 * t**2 + rng.normal(0, 0.01, F)
    y2 = np.cos(4 * np.pi * hz * t) - 3 * t + rng.normal(0, 0.01, F)
    y1[gaps] = y2[gaps] = np.nan
    a, b = (harmonic_smooth(y, dt, 301, hz, 2) for y in (y1, y2))
    for cache in harmonic._SOLVERS.values():
        cache.clear()
    both = harmonic_smooth(np.stack([y1, y2], axis=1), dt, 301, hz, 2)
    for k in ("value", "d1", "d2"):
        ref = getattr(both, k)
        scale = np.nanmax(np.abs(ref))
        np.testing.assert_allclose(getattr(a, k), ref[:, 0], rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(getattr(b, k), ref[:, 1], rtol=0, atol=1e-12 * scale)
        assert np.isfinite(ref[~gaps]).mean() > 0.95  # the gaps' neighbours are fitted too
