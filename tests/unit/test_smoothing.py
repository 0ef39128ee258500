"""LOWESS local-cubic smoother: exact on cubics, both paths agree, gaps stay gaps."""

from __future__ import annotations

import numpy as np
import pytest

from dfpipe.pipeline.smoothing import lowess, window_samples

DT = 1 / 4000


def cubic(F: int, k: int = 6, seed: int = 0):
    """k random cubics of time (s) with O(1) values over the series, and their derivatives."""
    t = np.arange(F) * DT
    T = t[-1]
    c = np.random.default_rng(seed).normal(size=(4, k))
    c[1:] /= np.array([T, T**2, T**3])[:, None]
    tt = t[:, None]
    y = c[0] + c[1] * tt + c[2] * tt**2 + c[3] * tt**3
    y1 = c[1] + 2 * c[2] * tt + 3 * c[3] * tt**2
    y2 = 2 * c[2] + 6 * c[3] * tt
    return y, y1, y2


def with_gaps(y: np.ndarray) -> np.ndarray:
    g = y.copy()
    g[:7, 0] = np.nan  # at the start
    g[300:340, 1] = np.nan  # a long gap
    g[500:503] = np.nan  # a short gap in every series
    g[::37, 2] = np.nan  # scattered drop-outs
    g[-4:, 3] = np.nan  # at the end
    return g


@pytest.mark.parametrize("gaps", [False, True])
@pytest.mark.parametrize("window", [9, 41, 81])
def test_cubic_reproduced_exactly(gaps, window):
    y, y1, y2 = cubic(800)
    data = with_gaps(y) if gaps else y
    s = lowess(data, DT, window)
    ok = np.isfinite(data)
    # Rounding only: the scales are O(1), O(1/T) and O(1/T²).
    T = 800 * DT
    fit = ok & np.isfinite(s.value)
    np.testing.assert_allclose(s.value[fit], y[fit], atol=1e-11)
    np.testing.assert_allclose(s.d1[fit] * T, y1[fit] * T, atol=1e-9)
    np.testing.assert_allclose(s.d2[fit] * T**2, y2[fit] * T**2, atol=1e-7)
    assert np.isnan(s.value[~ok]).all() and np.isnan(s.d1[~ok]).all()
    # Only windows with fewer than min_points valid samples give NaN (window 9 with gaps).
    assert np.isnan(s.value[ok]).sum() <= (0.01 * ok.sum() if window == 9 and gaps else 0)


@pytest.mark.parametrize(("window", "robust", "min_points"), [(41, 0, None), (41, 2, None),
                                                             (5, 0, 5), (5, 3, 4)])  # fmt: skip
@pytest.mark.parametrize("gaps", [False, True])
def test_fast_and_per_sample_paths_agree(gaps, window, robust, min_points):
    # window 41: correlations by FFT; window 5 (the benchmark's): by shifted sums
    rng = np.random.default_rng(3)
    y = np.cumsum(rng.normal(size=(700, 6)), axis=0)  # rough data: the filters differ there
    if gaps:
        y = with_gaps(y)
    kw = dict(robust_iters=robust, min_points=min_points)
    fast = lowess(y, DT, window, **kw)
    slow = lowess(y, DT, window, **kw, fast=False)
    for a, b in (
        (fast.value, slow.value),
        (fast.d1 * DT, slow.d1 * DT),
        (fast.d2 * DT**2, slow.d2 * DT**2),
    ):
        scale = np.nanmax(np.abs(b))
        np.testing.assert_allclose(a / scale, b / scale, atol=1e-12, equal_nan=True)


def test_blocks_of_series_are_independent():
    # lowess fits wide arrays in blocks of columns: each series must come out as if alone
    rng = np.random.default_rng(5)
    y = np.cumsum(rng.normal(size=(200, 1500)), axis=0)
    y[50:60, 700] = np.nan
    whole = lowess(y, DT, 5, robust_iters=3, min_points=4)
    for k in (0, 163, 164, 700, 1499):  # 163/164: either side of a block boundary
        one = lowess(y[:, k : k + 1], DT, 5, robust_iters=3, min_points=4)
        scale = np.nanmax(np.abs(one.d1))
        np.testing.assert_allclose(whole.d1[:, k] / scale, one.d1[:, 0] / scale, atol=1e-12,
                                   equal_nan=True)  # fmt: skip


def test_robust_refit_that_is_undetermined_keeps_its_previous_fit():
    # A cubic on 5 samples has one spare degree of freedom: on smooth noise-free data the
    # bisquare weights often reject two samples of a window. Those samples keep the
    # previous fit (here: the plain one, to within the robust fit's own change), never NaN.
    t = np.arange(200) / 200
    y = np.sin(2 * np.pi * 30 * t)[:, None] * np.array([1.0, 0.5, 2.0])
    plain = lowess(y, 1 / 200, 5, min_points=4)
    robust = lowess(y, 1 / 200, 5, robust_iters=3, min_points=4)
    assert np.isfinite(robust.value).all() and np.isfinite(robust.d1).all()
    rel = np.abs(robust.d1 - plain.d1).max() / np.abs(plain.d1).max()
    assert 0 < rel < 0.5


def test_shape_and_time_axis():
    y, _, _ = cubic(300, k=12)
    s = lowess(y.reshape(300, 4, 3), DT, 21)
    assert s.value.shape == (300, 4, 3)
    np.testing.assert_allclose(s.value.reshape(300, 12), y, atol=1e-11)


def test_smooths_noise_and_robustness_rejects_outliers():
    t = np.arange(1000) * DT
    truth = np.sin(2 * np.pi * 5 * t)[:, None]
    rng = np.random.default_rng(0)
    noisy = truth + rng.normal(0, 0.05, truth.shape)
    s = lowess(noisy, DT, 81)
    assert np.sqrt(np.mean((s.value - truth) ** 2)) < 0.4 * 0.05
    spiky = noisy.copy()
    spiky[::50] += 3.0
    plain = lowess(spiky, DT, 81)
    robust = lowess(spiky, DT, 81, robust_iters=2)
    err = lambda a: np.sqrt(np.mean((a.value - truth)[1::50] ** 2))  # noqa: E731
    assert err(robust) < 0.3 * err(plain)


def test_agrees_with_statsmodels_on_lines():
    """A line is exact for both our local cubic and statsmodels' local linear LOWESS."""
    from statsmodels.nonparametric.smoothers_lowess import lowess as sm_lowess

    t = np.arange(200, dtype=float)
    y = 3.0 - 0.25 * t
    ours = lowess(y[:, None], 1.0, 41).value[:, 0]
    theirs = sm_lowess(y, t, frac=41 / 200, it=0, return_sorted=False)
    np.testing.assert_allclose(ours, theirs, atol=1e-9)
    np.testing.assert_allclose(ours, y, atol=1e-10)


def test_window_samples():
    assert window_samples(0.8, 4000, 40) == 81  # the thesis: 80 points at 40 Hz
    assert window_samples(0.4, 4000, 40) == 41
    assert window_samples(0.4, 200, 35) == 7  # floor for a cubic
    with pytest.raises(ValueError, match="at least 5 samples"):
        lowess(np.zeros((10, 1)), DT, 3)


def test_sparse_data_gives_nan_not_extrapolation():
    y = np.full((100, 1), np.nan)
    y[50:53, 0] = 1.0  # three isolated samples: too few for a cubic
    s = lowess(y, DT, 21)
    assert np.isnan(s.value).all()


def test_robust_scale_median_is_numpys_nanmedian():
    from dfpipe.pipeline.smoothing import _nanmedian0

    rng = np.random.default_rng(2)
    for F, K in [(200, 163), (7, 5), (2000, 3), (1, 4), (2, 2)]:
        a = np.abs(rng.normal(size=(F, K)))
        a[rng.random((F, K)) < 0.2] = np.nan
        a[:, 0] = np.nan  # all NaN: NaN (numpy warns; the smoother does not)
        with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
            ref = np.nanmedian(a, axis=0)
        np.testing.assert_array_equal(_nanmedian0(a), ref)
