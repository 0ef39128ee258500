"""LOWESS smoothing with derivatives: local cubic fits with tricube weights (thesis §4.1.8).

At each sample i a cubic in time is fitted by weighted least squares to the n samples of
its window: the n consecutive samples centred on i, shifted inward at the two ends of
the series (so the window is asymmetric there but always n samples long). The weight of
the sample at offset k is the tricube (1 − |k/h|³)³ with h one sample more than the
largest |k| in the window (every sample of the window counts). Samples that are NaN get
weight 0: gaps are excluded from each fit. The fit's coefficients give the value and the
first two derivatives at i directly (no finite differences).

The fit at i is linear in the data: with u = k/h, the normal equations are
A_i β = b_i with A_i[p, q] = Σ_k w_k g_{i+k} u_k^(p+q) and b_i[p] = Σ_k w_k g_{i+k} u_k^p
y_{i+k}, g the per-sample weight (1 valid, 0 NaN, or the robustness weight). In the
interior every entry is a correlation along axis 0 of g (or g·y) with a fixed kernel
w·u^m, so the whole series is computed with a handful of correlations:

- gap-free windows share one A, so value and derivatives are three fixed filters;
- windows with gaps solve their own 4×4 system, from the correlations of g;
- the n/2 samples at each end have their own (asymmetric) kernels, applied directly.

``fast=False`` fits every sample on its own instead (the reference the tests compare
the correlations against). Samples that are NaN in the input stay NaN in the output (no
invented values), as do samples with fewer than ``min_points`` valid samples in their
window. Optional robustness iterations (Cleveland 1979): bisquare weights from the
residuals with scale 6 × median |residual|; a sample whose reweighted window no longer
determines a cubic keeps its previous fit.

Long arrays are fitted in blocks of series (``_BLOCK`` samples × series at a time), which
keeps every temporary of the fits in cache: on whole arrays of millions of samples the
elementwise arithmetic waits on memory (2× slower for the benchmark's 500 repeats).

Arrays: y is (F, ...) with time on axis 0; derivatives are per second (``dt`` in s).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.fft

__all__ = ["Smoothed", "lowess", "window_samples"]

_DEG = 3
_BLOCK = 32_768  # samples × series per block of lowess: the fits' temporaries stay in cache
_DENSE = 0.9  # refit share above which a block is solved whole, not gathered
_DIRECT_MAX = 9  # kernels up to this length are applied as shifted sums, not by FFT


@dataclass(frozen=True)
class Smoothed:
    """value, d1 (per s), d2 (per s²); each of the input's shape (F, ...)."""

    value: np.ndarray
    d1: np.ndarray
    d2: np.ndarray


def window_samples(window_wingbeats: float, fps: float, wingbeat_hz: float) -> int:
    """Window length in samples for a window given in wingbeats (thesis: body 0.8, wings 0.4).

    window × fps / wingbeat_hz, rounded to the nearest odd integer (a symmetric window),
    at least 7 (a cubic needs more than 4 points to smooth at all).
    """
    n = window_wingbeats * fps / wingbeat_hz
    n = int(2 * np.floor(n / 2) + 1)
    return max(n, 7)


def _tricube(u: np.ndarray) -> np.ndarray:
    a = np.abs(u)
    t = np.clip(1.0 - a * a * a, 0.0, None)  # products, not ** (pow is ~5x slower)
    return t * t * t


def _readonly(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.flags.writeable = False


@functools.lru_cache(maxsize=32)
def _moment_kernels(n: int) -> tuple[np.ndarray, float]:
    """Kernels w·u^m, m = 0…6, (7, n) of the centred window, and its h (samples). Cached
    (read-only): every block of series of a call, and every call, shares them."""
    half = (n - 1) // 2
    k = np.arange(-half, half + 1, dtype=float)
    h = half + 1.0
    u = k / h
    kern = _tricube(u) * u ** np.arange(2 * _DEG + 1)[:, None]
    _readonly(kern)
    return kern, h


@functools.lru_cache(maxsize=32)
def _edge_kernels(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Kernels (half, 7, n) and h (half,) of the first half samples (window 0…n−1).
    Cached (read-only)."""
    half = (n - 1) // 2
    i = np.arange(half)[:, None]
    k = np.arange(n)[None, :] - i  # (half, n)
    h = np.abs(k).max(axis=1) + 1.0
    u = k / h[:, None]
    ek = _tricube(u)[:, None, :] * u[:, None, :] ** np.arange(2 * _DEG + 1)[None, :, None]
    _readonly(ek, h)
    return ek, h


def _hankel(mom: np.ndarray) -> np.ndarray:
    """Moments (..., 7) → normal matrices (..., 4, 4), A[p, q] = mom[p + q]."""
    idx = np.arange(_DEG + 1)[:, None] + np.arange(_DEG + 1)[None, :]
    return mom[..., idx]


def _solve(mom: np.ndarray, b: np.ndarray, h: np.ndarray | float, ok: np.ndarray) -> np.ndarray:
    """β of the SPD systems A β = b where ok → (3, J...) value, d/dk, d²/dk².

    mom : (7, J...) moments, A[p, q] = mom[p + q] (a Hankel matrix); b : (4, J...); h :
    scalar or broadcastable to (J...); ok : (J...). The arithmetic is elementwise, so J...
    is any shape.

    The 4×4 Cholesky factorisation and both substitutions written out term by term: the
    systems are tiny and many (one per sample and series), where LAPACK's per-matrix
    overhead dominates. A pivot that is not clearly positive means too few distinct
    samples for a cubic: NaN, not a guess.
    """
    m0, m1, m2, m3, m4, m5, m6 = mom
    b0, b1, b2, b3 = b
    tiny = 1e-12 * (np.abs(m0) + 1e-300)
    good = ok.copy()

    def pivot(d: np.ndarray) -> np.ndarray:
        nonlocal good
        good &= d > tiny
        return np.sqrt(np.where(good, d, 1.0))

    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        l00 = pivot(m0)
        l10, l20, l30 = m1 / l00, m2 / l00, m3 / l00
        l11 = pivot(m2 - l10 * l10)
        l21 = (m3 - l20 * l10) / l11
        l31 = (m4 - l30 * l10) / l11
        l22 = pivot(m4 - l20 * l20 - l21 * l21)
        l32 = (m5 - l30 * l20 - l31 * l21) / l22
        l33 = pivot(m6 - l30 * l30 - l31 * l31 - l32 * l32)
        z0 = b0 / l00
        z1 = (b1 - l10 * z0) / l11
        z2 = (b2 - l20 * z0 - l21 * z1) / l22
        z3 = (b3 - l30 * z0 - l31 * z1 - l32 * z2) / l33
        c3 = z3 / l33
        c2 = (z2 - l32 * c3) / l22
        c1 = (z1 - l21 * c2 - l31 * c3) / l11
        c0 = (z0 - l10 * c1 - l20 * c2 - l30 * c3) / l00
    out = np.stack([c0, c1 / h, 2.0 * c2 / h**2])
    out[:, ~good] = np.nan
    return out


def _correlate(y: np.ndarray, kernels: np.ndarray) -> np.ndarray:
    """Correlate y (F, K) along axis 0 with each odd kernel (m, n) → (m, F, K), zeros outside.

    Short kernels (the thesis's 5-sample window) as shifted sums, longer ones by FFT,
    transforming y once for all kernels.
    """
    F = y.shape[0]
    n = kernels.shape[1]
    half = (n - 1) // 2
    if n <= _DIRECT_MAX:
        pad = np.zeros((F + n - 1,) + y.shape[1:])
        pad[half : half + F] = y
        out = np.zeros((len(kernels), *y.shape))
        for j, kern in enumerate(kernels):
            for t in np.flatnonzero(kern):
                out[j] += kern[t] * pad[t : t + F]
        return out
    nfft = scipy.fft.next_fast_len(F + n - 1, real=True)
    Y = scipy.fft.rfft(y, nfft, axis=0)
    Kf = scipy.fft.rfft(kernels[:, ::-1], nfft, axis=1)  # correlation = convolution, reversed
    out = np.empty((len(kernels), *y.shape))
    for j in range(len(kernels)):
        out[j] = scipy.fft.irfft(Y * Kf[j][:, None], nfft, axis=0)[half : half + F]
    return out


def _fit_all(
    y: np.ndarray, valid: np.ndarray, g: np.ndarray, n: int, min_points: int, unit: bool
) -> np.ndarray:
    """The correlation form of the local fits: (3, F, K) value, d/dk, d²/dk².

    valid: finite input samples (where a result is wanted); g: their fit weights, 1 at
    every valid sample when ``unit`` (no robustness weights yet).
    """
    F, K = y.shape
    half = (n - 1) // 2
    out = np.full((3, F, K), np.nan)
    gy = g * np.where(valid, y, 0.0)
    csum = np.concatenate([np.zeros((1, K)), np.cumsum(g > 0, axis=0)])

    kern, h = _moment_kernels(n)
    rows = slice(half, F - half)
    if F - 2 * half > 0:
        B = _correlate(gy, kern[: _DEG + 1])[:, rows]  # (4, F', K)
        count = csum[n:] - csum[: F - n + 1]  # valid samples per centred window
        whole = (count == n) if unit else np.zeros(count.shape, bool)
        if unit:
            # Gap-free windows: one fixed inverse, i.e. three fixed filters.
            A0 = _hankel(kern.sum(axis=1))
            M = np.linalg.inv(A0)[:3] * np.array([1.0, 1.0 / h, 2.0 / h**2])[:, None]
            out[:, rows] = np.where(whole, np.tensordot(M, B, axes=1), np.nan)
        part = ~whole & valid[rows] & (count >= min_points)
        if part.any():
            cols = np.flatnonzero(part.any(axis=0))
            if unit:
                # Columns with the same gaps (x, y, z of one marker) share their moments.
                # (A dict on the raw bytes: np.unique(axis=0) sorts, ~20× slower here.)
                first: dict[bytes, int] = {}
                inv = np.array([first.setdefault(g[:, k].tobytes(), len(first)) for k in cols])
                uniq = g[:, cols[np.unique(inv, return_index=True)[1]]]
            else:  # robustness weights differ from column to column
                inv, uniq = np.arange(len(cols)), g[:, cols]
            Am = _correlate(uniq, kern)[:, rows]  # (7, F', unique columns)
            if part[:, cols].mean() > _DENSE:
                # Mostly refitted (robustness weights): solve the whole block in place
                # rather than gather and scatter the samples.
                Ab = Am if len(uniq) == len(cols) else Am[:, :, inv]
                Bb = B if len(cols) == K else B[:, :, cols]
                pc = part[:, cols]
                sub = _solve(Ab, Bb, h, pc)  # elementwise: any trailing shape
                blk = out[:, rows][:, :, cols]
                out[:, half : F - half, cols] = np.where(pc, sub, blk)
            else:
                r, c = np.nonzero(part[:, cols])
                sub = _solve(Am[:, r, inv[c]], B[:, r, cols[c]], h, np.ones(len(r), bool))
                out[:, half + r, cols[c]] = sub

    # The two ends: windows 0…n−1 and F−n…F−1, with per-row asymmetric kernels.
    if F >= n:
        ek, eh = _edge_kernels(n)
        for seg, rows_e, flip in (
            (slice(0, n), np.arange(half), False),
            (slice(F - n, F), np.arange(F - 1, F - half - 1, -1), True),
        ):
            gs, gys = g[seg], gy[seg]
            if flip:  # time reversal maps the last window onto the first
                gs, gys = gs[::-1], gys[::-1]
            Am = np.einsum("imj,jk->mik", ek, gs).reshape(2 * _DEG + 1, -1)  # (7, half·K)
            Bm = np.einsum("imj,jk->mik", ek[:, : _DEG + 1], gys).reshape(_DEG + 1, -1)
            cnt = np.broadcast_to((gs > 0).sum(axis=0), (half, K))
            ok = valid[rows_e] & (cnt >= min_points)
            sub = _solve(Am, Bm, np.repeat(eh, K), ok.ravel())
            sub = sub.reshape(3, half, K)
            if flip:
                sub[1] *= -1.0  # odd derivative changes sign under time reversal
            out[:, rows_e] = sub
    return out


def _fit_each(
    y: np.ndarray, valid: np.ndarray, g: np.ndarray, n: int, min_points: int, unit: bool
) -> np.ndarray:
    """Reference: every sample's window built and fitted on its own → (3, F, K)."""
    F, K = y.shape
    half = (n - 1) // 2
    out = np.full((3, F, K), np.nan)
    i = np.arange(F)
    start = np.clip(i - half, 0, max(F - n, 0))
    pos = start[:, None] + np.arange(min(n, F))  # (F, n) window positions
    k = pos - i[:, None]
    h = np.abs(k).max(axis=1) + 1.0
    u = k / h[:, None]
    X = u[..., None] ** np.arange(_DEG + 1)  # (F, n, 4)
    w0 = _tricube(u)
    for c in range(K):
        w = w0 * g[pos, c]
        vals = np.where(valid[pos, c], y[pos, c], 0.0)
        XtW = X.transpose(0, 2, 1) * w[:, None, :]
        ok = valid[:, c] & ((g[pos, c] > 0).sum(axis=1) >= min_points)
        mom = np.einsum("fj,fjm->mf", w, u[..., None] ** np.arange(2 * _DEG + 1))
        out[:, :, c] = _solve(mom, np.einsum("fmj,fj->mf", XtW, vals), h, ok)
    return out


def _nanmedian0(a: np.ndarray) -> np.ndarray:
    """``np.nanmedian(a, axis=0)`` of (F, K), bit for bit, without its warning for an
    all-NaN column (NaN there): the finite values sort first, and the median is the mean of
    the middle one or two. numpy takes its masked-array path for short series, 9× slower
    on the benchmark's 200-sample blocks."""
    s = np.sort(a, axis=0)  # NaN last
    n = np.count_nonzero(~np.isnan(a), axis=0)
    lo = np.take_along_axis(s, np.maximum((n - 1) // 2, 0)[None], axis=0)[0]
    hi = np.take_along_axis(s, np.maximum(n // 2, 0)[None], axis=0)[0]
    med = (lo + hi) / 2
    med[n == 0] = np.nan
    return med


def _robust_fit(fit, y, valid, n: int, min_points: int, robust_iters: int) -> np.ndarray:
    """``fit`` with unit weights, then ``robust_iters`` bisquare reweightings (Cleveland
    1979: scale 6 × median |residual| per series) → (3, F, K); NaN where not valid.

    A reweighted fit that is undetermined keeps the previous iteration's fit.
    """
    g = valid.astype(float)
    out = fit(y, valid, g, n, min_points, True)
    for _ in range(robust_iters):
        resid = np.abs(y - out[0])
        s = 6.0 * _nanmedian0(np.where(valid, resid, np.nan))
        with np.errstate(invalid="ignore", divide="ignore"):
            u = resid / np.where(s > 0, s, np.inf)
        g = np.where(valid & (u < 1), (1 - u**2) ** 2, 0.0)
        # Where the bisquare weights leave fewer than min_points (or a singular cubic),
        # the sample keeps its previous fit rather than becoming NaN: on a 5-sample window
        # a cubic has one spare degree of freedom, and two rejected samples are common.
        new = fit(y, valid, g, n, min_points, False)
        out = np.where(np.isnan(new), out, new)
    out[:, ~valid] = np.nan
    return out


def lowess(
    y: np.ndarray,
    dt: float,
    window: int,
    *,
    robust_iters: int = 0,
    min_points: int | None = None,
    fast: bool = True,
) -> Smoothed:
    """Smooth y along axis 0 with local cubic LOWESS; value and first two derivatives.

    Parameters
    ----------
    y : shape (F, ...), samples uniform in time, NaN for gaps.
    dt : sample interval, s.
    window : samples per local fit, made odd (see ``window_samples``); at most F.
    robust_iters : bisquare robustness iterations (0: plain weighted least squares).
    min_points : fewest valid samples in a window for a fit (default max(6, window // 2)).
    fast : the correlation form (default); False fits each sample on its own (reference).

    Returns
    -------
    Smoothed with value, d1 = dy/dt, d2 = d²y/dt², each of y's shape.
    """
    y = np.asarray(y, dtype=float)
    if window < _DEG + 2:
        raise ValueError(f"window must be at least {_DEG + 2} samples, got {window}")
    shape = y.shape
    F = shape[0]
    n = min(int(window) | 1, F if F % 2 else F - 1)
    flat = y.reshape(F, -1)
    valid = np.isfinite(flat)
    min_points = max(6, n // 2) if min_points is None else min_points
    fit = _fit_all if fast else _fit_each
    out = np.empty((3,) + flat.shape)
    # Series are independent: fit them in blocks of columns small enough that every
    # temporary of the fits stays in cache (on whole arrays the arithmetic waits on memory).
    step = max(1, _BLOCK // F)
    for c in range(0, flat.shape[1], step):
        blk = slice(c, c + step)
        out[:, :, blk] = _robust_fit(fit, flat[:, blk], valid[:, blk], n, min_points, robust_iters)
    return Smoothed(
        out[0].reshape(shape), (out[1] / dt).reshape(shape), (out[2] / dt**2).reshape(shape)
    )
