"""Wingbeat-aware smoothing: local fits of a cubic trend plus wingbeat harmonics (issue 13).

A flying dragonfly's body oscillates at the wingbeat frequency f (pitch ±1–2°, heave,
rolling and yawing a little), locked to the wings. The thesis's LOWESS (``smoothing.lowess``,
a local cubic over 0.8 wingbeat) must keep its window short enough to follow that
oscillation, so it keeps most of the noise too. Here each local fit knows the oscillation:
at sample i the n samples of its window are fitted by weighted least squares with

    y(i + k) ≈ Σ_{p=0..3} β_p u^p + Σ_{m=1..H} (a_m cos(2π m f k dt) + b_m sin(2π m f k dt)),

u = k / h (h one sample more than the window's largest |k|), tricube weights in u, so a
window of several wingbeats averages the noise away without erasing the wingbeat motion.
Value, first and second derivative at i come from the same fit (β_0 + Σ a_m, β_1 / h +
Σ 2π m f b_m, 2 β_2 / h² − Σ (2π m f)² a_m, per sample, then per s).

The fit at i is linear in the data: in the interior, where the window is gap-free, it is
one fixed kernel per output (value, d1, d2), applied to the whole series by correlation
(FFT); windows with gaps and the (n − 1)/2 samples at each end (whose windows are shifted
inward, as in ``smoothing.lowess``) solve their own P × P systems, P = 4 + 2H, from
correlations of the validity mask with the moment kernels. NaN input stays NaN, as do
samples whose window holds fewer than ``min_points`` valid samples or does not determine
the fit.

``choose`` picks the window and H by generalised cross-validation (GCV) over a grid:
GCV = mean residual² / (1 − L_ii)², L_ii the weight the fit gives a sample's own value.
The residual holds the noise and whatever the model misses, so the chosen window grows
with the noise and shrinks where the motion departs from "trend plus wingbeat harmonics".

Arrays: y (F, ...) with time on axis 0, samples uniform in time; dt in s.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.fft

from .smoothing import Smoothed, _correlate, _tricube

__all__ = [
    "HARMONICS",
    "WINDOWS_WINGBEATS",
    "Choice",
    "choose",
    "choose_each",
    "choose_many",
    "harmonic_smooth",
    "max_harmonics",
    "n_params",
    "release_solvers",
]

_DEG = 3

#: The body stage's candidates, chosen between by GCV (``harmonic.choose``): windows
#: in wingbeats (at least 7 samples), harmonics of the wingbeat (as many as the frame rate
#: resolves), windows longer than 2/3 of the record left out. Up to 32 wingbeats: at 200
#: fps with 0.2 mm of noise (the large arena) GCV takes 16–32 on seeds 100–105, where the
#: orientation error still falls from 16 to 24 wingbeats.
WINDOWS_WINGBEATS = (0.8, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0)
HARMONICS = (0, 1, 2, 3)
#: Harmonics stay below this fraction of the sampling rate (m f < 0.45 fps): above it a
#: harmonic is sampled too coarsely to tell it from its alias or from the trend.
_NYQUIST_SHARE = 0.45


def n_params(harmonics: int) -> int:
    """Coefficients of one local fit: the cubic trend and a cosine and sine per harmonic."""
    return _DEG + 1 + 2 * harmonics


def max_harmonics(fps: float, hz: float) -> int:
    """The most harmonics of the wingbeat ``hz`` that the frame rate ``fps`` resolves."""
    return max(int(np.floor(_NYQUIST_SHARE * fps / hz)), 0)


def _basis(k: np.ndarray, h: np.ndarray, harmonics: int, cps: float) -> np.ndarray:
    """Design rows (..., n, P) at offsets k (..., n) with poly scale h (...,); cps = f·dt."""
    u = k / h[..., None]
    cols = [u**p for p in range(_DEG + 1)]
    ph = 2.0 * np.pi * cps * k
    for m in range(1, harmonics + 1):
        cols += [np.cos(m * ph), np.sin(m * ph)]
    return np.stack(cols, axis=-1)


def _evaluators(h: np.ndarray, harmonics: int, cps: float) -> np.ndarray:
    """(..., 3, P): value, d/dk and d²/dk² at k = 0 of the fit's coefficients (h (...,))."""
    h = np.asarray(h, dtype=float)
    E = np.zeros(h.shape + (3, n_params(harmonics)))
    E[..., 0, 0] = 1.0
    E[..., 1, 1] = 1.0 / h
    E[..., 2, 2] = 2.0 / h**2
    for m in range(1, harmonics + 1):
        w = 2.0 * np.pi * cps * m
        E[..., 0, _DEG - 1 + 2 * m] = 1.0  # cos term at k = 0
        E[..., 1, _DEG + 2 * m] = w  # d/dk sin(w k) at 0
        E[..., 2, _DEG - 1 + 2 * m] = -(w**2)  # d²/dk² cos(w k) at 0
    return E


@functools.lru_cache(maxsize=64)
def _interior(n: int, harmonics: int, cps: float):
    """The centred window's tricube weights (n,), design (n, P), the gap-free smoother's
    kernels (3, n) and L_ii (its own-sample weight). Cached (GCV scores every candidate)."""
    half = (n - 1) // 2
    k = np.arange(-half, half + 1, dtype=float)
    h = np.array(half + 1.0)
    w = _tricube(k / h)
    X = _basis(k, h, harmonics, cps)  # (n, P)
    A = (X.T * w) @ X
    E = _evaluators(h, harmonics, cps)
    L = E @ np.linalg.solve(A, X.T * w)  # (3, n)
    for a in (w, X, L):
        a.flags.writeable = False
    return w, X, L, float(L[0, half])


@functools.lru_cache(maxsize=8)
def _moments(n: int, harmonics: int, cps: float) -> np.ndarray:
    """The moment kernels w·X_p·X_q (P, P, n) of the centred window, for windows with gaps
    (only the chosen settings need them). Cached."""
    w, X, _, _ = _interior(n, harmonics, cps)
    mom = w * X.T[:, None, :] * X.T[None, :, :]
    mom.flags.writeable = False
    return mom


@functools.lru_cache(maxsize=64)
def _edge(n: int, harmonics: int, cps: float):
    """The end rows 0…half−1, all fitted on the window 0…n−1. Cached.

    Row i's fit is in offsets k = j − i, but a cubic in k and harmonics in k span the same
    functions of j for every i (a shift of a polynomial is a polynomial, of a sinusoid a
    sinusoid), so one design X (n, P) over j serves every row; only the tricube weights
    W (half, n) and the evaluators E (half, 3, P) (value, d/dj, d²/dj² at j = i) differ.
    Then every row's normal matrix is one product W @ XX, XX (n, P²) the column products
    (with a validity mask, (W · mask) @ XX). Returns W, X, XX, E.
    """
    half = (n - 1) // 2
    i = np.arange(half)[:, None]
    k = (np.arange(n)[None, :] - i).astype(float)
    W = _tricube(k / (np.abs(k).max(axis=1, keepdims=True) + 1.0))
    c = (n - 1) / 2.0
    s = c + 1.0
    j = np.arange(n) - c  # centred sample index; the rows' points are j[:half]
    u = j / s
    P = n_params(harmonics)
    X = np.empty((n, P))
    E = np.zeros((half, 3, P))
    ui = u[:half]
    for p in range(_DEG + 1):
        X[:, p] = u**p
        E[:, 0, p] = ui**p
        if p >= 1:
            E[:, 1, p] = p * ui ** (p - 1) / s
        if p >= 2:
            E[:, 2, p] = p * (p - 1) * ui ** (p - 2) / s**2
    for m in range(1, harmonics + 1):
        w = 2.0 * np.pi * cps * m
        cos, sin = np.cos(w * j), np.sin(w * j)
        a, b = _DEG - 1 + 2 * m, _DEG + 2 * m
        X[:, a], X[:, b] = cos, sin
        E[:, 0, a], E[:, 1, a], E[:, 2, a] = cos[:half], -w * sin[:half], -(w**2) * cos[:half]
        E[:, 0, b], E[:, 1, b], E[:, 2, b] = sin[:half], w * cos[:half], -(w**2) * sin[:half]
    XX = (X[:, :, None] * X[:, None, :]).reshape(n, P * P)
    for a_ in (W, X, XX, E):
        a_.flags.writeable = False
    return W, X, XX, E


def _row_solvers(A: np.ndarray, E: np.ndarray) -> np.ndarray:
    """E A⁻¹ per row: A (R, P, P), E (R, 3, P) or (3, P) → G (R, 3, P), so that a row's
    value and derivatives are G B for its moments B (P, K).

    Rows whose (Jacobi-scaled) normal matrix is numerically singular (too few distinct
    samples for the fit) are NaN: no guess.
    """
    R, P = A.shape[0], A.shape[1]
    G = np.full((R, 3, P), np.nan)
    if R == 0:
        return G
    d = np.sqrt(np.clip(np.einsum("rpp->rp", A), 1e-300, None))
    S = A / d[:, :, None] / d[:, None, :]
    lam = np.linalg.eigvalsh(S)
    ok = lam[:, 0] > 1e-10 * lam[:, -1]
    if ok.any():
        Eo = np.broadcast_to(E, (R, 3, P))[ok] / d[ok][:, None, :]
        Z = np.linalg.solve(S[ok], Eo.transpose(0, 2, 1))  # S is symmetric
        G[ok] = Z.transpose(0, 2, 1) / d[ok][:, None, :]
    return G


#: Row solvers of the last gap patterns (``_cached_solvers``): the quaternion and the
#: Euler angles of a trial share their gaps and settings, so the second series reuses the
#: first's per-row solves. Two entries (the orientation's and the centre of mass's): each
#: holds (rows, 3, P) floats, 24 MB for 100,000 frames with gaps in every window. The end
#: windows' (half a window of rows each, two per series) are kept apart, four of them.
_SOLVERS: dict[str, dict[tuple, tuple]] = {"mid": {}, "end": {}}
_SOLVERS_MAX = {"mid": 2, "end": 4}


def release_solvers() -> None:
    """Drop the cached row solvers (tens of MB for a long trial): a run's body stage calls
    this when its smoothing is done, so the next stage does not carry them."""
    for cache in _SOLVERS.values():
        cache.clear()


def _cached_solvers(key: tuple, build) -> tuple:
    """(rows, G) for ``key`` (its kind "mid" or "end", the settings and the validity
    mask's bytes), from ``build()`` unless one of the last few keys of its kind."""
    cache = _SOLVERS[key[0]]
    hit = cache.pop(key, None)
    if hit is None:
        hit = build()
        while len(cache) >= _SOLVERS_MAX[key[0]]:
            cache.pop(next(iter(cache)))
    cache[key] = hit  # most recent last
    return hit


def _apply(G: np.ndarray, B: np.ndarray) -> np.ndarray:
    """G (R, 3, P) applied to moments B (R, P, K) → (3, R, K)."""
    return (G @ B).transpose(1, 0, 2)


def _fit(y: np.ndarray, n: int, harmonics: int, cps: float, min_points: int) -> np.ndarray:
    """(3, F, K) value, d/dk, d²/dk² (per sample) of the local fits of y (F, K)."""
    F, K = y.shape
    half = (n - 1) // 2
    P = n_params(harmonics)
    valid = np.isfinite(y)
    g = valid.astype(float)
    y0 = np.where(valid, y, 0.0)
    out = np.full((3, F, K), np.nan)
    if F < n:
        return out
    w, X, L, _ = _interior(n, harmonics, cps)
    csum = np.concatenate([np.zeros((1, K)), np.cumsum(valid, axis=0)])
    rows = slice(half, F - half)
    count = csum[n:] - csum[: F - n + 1]  # (F', K) valid samples per centred window
    if F - 2 * half > 0:
        # Gap-free windows: three fixed filters.
        full = _correlate(y0, L)  # (3, F, K)
        whole = count == n
        out[:, rows] = np.where(whole, full[:, rows], np.nan)
        part = ~whole & valid[rows] & (count >= min_points)
        if part.any():
            cols = np.flatnonzero(part.any(axis=0))
            # Columns with the same gaps (all pose series of a trial) share their moments.
            first: dict[bytes, int] = {}
            inv = np.array([first.setdefault(valid[:, c].tobytes(), len(first)) for c in cols])
            iu = np.unique(inv, return_index=True)[1]
            Em = _evaluators(np.array(half + 1.0), harmonics, cps)
            for u_i, c0 in enumerate(cols[iu]):
                cs = cols[inv == u_i]

                def build(c0=c0):
                    r = np.flatnonzero(part[:, c0])
                    # A[p, q] at each row: correlation of the mask with w·X_p·X_q.
                    Am = _correlate(g[:, [c0]], _moments(n, harmonics, cps).reshape(P * P, n))[
                        :, half + r, 0
                    ]
                    return r, _row_solvers(Am.T.reshape(-1, P, P), Em)

                key = ("mid", n, harmonics, cps, min_points, valid[:, c0].tobytes())
                r, G = _cached_solvers(key, build)
                if r.size == 0:
                    continue
                Bm = _correlate(y0[:, cs], (w * X.T))[:, half + r]  # (P, R, Kc)
                out[:, half + r[:, None], cs[None, :]] = _apply(G, np.moveaxis(Bm, 1, 0))
    # The ends: windows 0…n−1 and F−n…F−1, per-row asymmetric fits.
    We, Xe, XXe, Ee = _edge(n, harmonics, cps)
    for seg, rows_e, flip in (
        (slice(0, n), np.arange(half), False),
        (slice(F - n, F), np.arange(F - 1, F - half - 1, -1), True),
    ):
        gs, ys = g[seg], y0[seg]
        if flip:  # time reversal maps the last window onto the first
            gs, ys = gs[::-1], ys[::-1]
        first = {}
        inv = np.array([first.setdefault(gs[:, c].tobytes(), len(first)) for c in range(K)])
        for u_i in range(len(first)):
            cs = np.flatnonzero(inv == u_i)
            ok = valid[rows_e][:, cs] & (gs[:, cs[0]].sum() >= min_points)
            # Gap-free or not, one path: E A⁻¹ per row (cached per mask), then the moments.
            Wg = We * gs[:, cs[0]][None, :]  # (half, n): the rows' weights on valid samples
            key = ("end", n, harmonics, cps, gs[:, cs[0]].tobytes())
            _, G = _cached_solvers(
                key, lambda Wg=Wg: (None, _row_solvers((Wg @ XXe).reshape(half, P, P), Ee))
            )
            B = (Wg @ (Xe[:, :, None] * ys[:, None, cs]).reshape(n, -1)).reshape(half, P, -1)
            sub = _apply(G, B)  # (3, half, Kc)
            if flip:
                sub[1] *= -1.0  # odd derivative changes sign under time reversal
            out[:, rows_e[:, None], cs[None, :]] = np.where(ok, sub, np.nan)
    out[:, ~valid] = np.nan
    return out


def harmonic_smooth(
    y: np.ndarray,
    dt: float,
    window: int,
    hz: float,
    harmonics: int,
    *,
    min_points: int | None = None,
) -> Smoothed:
    """Smooth y along axis 0 by local fits of a cubic plus ``harmonics`` wingbeat harmonics.

    y : (F, ...), NaN for gaps; dt : s; window : samples per local fit (made odd, at most
    F); hz : the wingbeat frequency, Hz; harmonics : H ≥ 0 (0 is a local cubic with tricube
    weights, as ``smoothing.lowess``); min_points : fewest valid samples in a window
    (default max(P + 2, window // 2)). Returns value, d1 (per s), d2 (per s²), y's shape.
    """
    y = np.asarray(y, dtype=float)
    shape = y.shape
    F = shape[0]
    n = min(int(window) | 1, F if F % 2 else F - 1)
    P = n_params(harmonics)
    if n < P + 2:
        raise ValueError(f"window must be at least {P + 2} samples for {harmonics} harmonics")
    min_points = max(P + 2, n // 2) if min_points is None else min_points
    out = _fit(y.reshape(F, -1), n, harmonics, float(hz) * dt, min_points)
    return Smoothed(
        out[0].reshape(shape), (out[1] / dt).reshape(shape), (out[2] / dt**2).reshape(shape)
    )


@dataclass(frozen=True)
class Choice:
    """The settings ``choose`` picked: window (samples), harmonics, its GCV score, the
    residual RMS of that fit (the per-sample noise estimate, y's unit) and every candidate's
    (window, harmonics, gcv)."""

    window: int
    harmonics: int
    gcv: float
    noise: float
    scores: tuple[tuple[int, int, float], ...]


def _filled(flat: np.ndarray) -> np.ndarray:
    """Each column's gaps filled by linear interpolation (ends: nearest valid value)."""
    out = flat.copy()
    t = np.arange(flat.shape[0])
    for c in range(flat.shape[1]):
        ok = np.isfinite(flat[:, c])
        if ok.any() and not ok.all():
            out[~ok, c] = np.interp(t[~ok], t[ok], flat[ok, c])
    return out


def _scores(
    flat: np.ndarray, dt: float, hz: float, windows: np.ndarray, harmonics: tuple[int, ...]
) -> tuple[list[tuple[int, int, float]], np.ndarray]:
    """The candidates (window, H, L_ii) and each one's mean residual² per column (C, K)
    over the scored samples (see ``choose``); NaN for a column without one."""
    F = flat.shape[0]
    valid = np.isfinite(flat)
    cps = float(hz) * dt
    top = max_harmonics(1.0 / dt, hz)
    cands = [
        (n, H, _interior(n, H, cps)[3])
        for H in harmonics
        if H <= top
        for n in sorted({int(w) | 1 for w in windows})
        if n_params(H) + 2 <= n <= 2 * F // 3
    ]
    if not cands or not valid.any():
        raise ValueError("no candidate window fits the series (too short, or no data)")
    half = (max(n for n, _, _ in cands) - 1) // 2
    keep = valid.copy()
    keep[:half] = keep[F - half :] = False
    if not keep.any():
        raise ValueError("no candidate window fits the series (too short, or no data)")
    filled = _filled(flat)
    filled = np.where(np.isfinite(filled), filled, 0.0)  # columns without any data
    counts = keep.sum(axis=0)
    rss = np.empty((len(cands), flat.shape[1]))
    y0 = np.where(keep, flat, 0.0)
    # One transform of the data for every candidate's value kernel (correlation by FFT).
    nfft = scipy.fft.next_fast_len(F + 2 * half, real=True)
    Y = scipy.fft.rfft(filled, nfft, axis=0)
    for j, (n, H, _) in enumerate(cands):
        kern = _interior(n, H, cps)[2][0]
        hk = (n - 1) // 2
        fit = scipy.fft.irfft(Y * scipy.fft.rfft(kern[::-1], nfft)[:, None], nfft, axis=0)
        r = np.where(keep, y0 - fit[hk : hk + F], 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            rss[j] = np.einsum("fk,fk->k", r, r) / counts
    return cands, rss


def choose(
    y: np.ndarray,
    dt: float,
    hz: float,
    windows: np.ndarray,
    harmonics: tuple[int, ...],
) -> Choice:
    """The window (samples) and number of harmonics with the smallest GCV on y (F, ...).

    GCV = mean residual² / (1 − L_ii)², L_ii the gap-free filter's own-sample weight,
    over every series of y (they share one choice) and the measured samples at least half
    the longest window from either end (the same samples for every candidate). For the
    choice only, gaps are bridged linearly so that every candidate is one fixed filter
    (the residuals are taken at measured samples only). Candidates whose window is shorter
    than P + 2 or longer than 2F / 3, or whose harmonics the frame rate does not resolve,
    are left out. ValueError when none is left or no sample is scored.
    """
    return choose_many([y], dt, hz, windows, harmonics)[0]


def choose_many(
    ys: list[np.ndarray],
    dt: float,
    hz: float,
    windows: np.ndarray,
    harmonics: tuple[int, ...],
) -> tuple[Choice, ...]:
    """``choose`` for several arrays of one record (each (F, ...), same F), each getting
    its own choice: one pass over the candidates for all of them (the body stage's
    orientation and centre of mass). ValueError as ``choose``, for any of them."""
    flats = [np.asarray(y, dtype=float).reshape(np.shape(y)[0], -1) for y in ys]
    cands, rss = _scores(np.concatenate(flats, axis=1), dt, hz, windows, harmonics)
    out, col = [], 0
    for flat in flats:
        part = rss[:, col : col + flat.shape[1]]
        col += flat.shape[1]
        keep = np.isfinite(part[0])
        if not keep.any():
            raise ValueError("no candidate window fits the series (too short, or no data)")
        scores = [
            (
                n,
                H,
                float(np.mean(r[keep])) / (1.0 - lii) ** 2,
                np.sqrt(np.mean(r[keep])) / (1.0 - lii),
            )
            for (n, H, lii), r in zip(cands, part, strict=True)
        ]
        n, H, gcv, noise = min(scores, key=lambda s: s[2])
        out.append(Choice(n, H, gcv, float(noise), tuple((a, b, c) for a, b, c, _ in scores)))
    return tuple(out)


def choose_each(
    y: np.ndarray,
    dt: float,
    hz: float,
    windows: np.ndarray,
    harmonics: tuple[int, ...],
) -> tuple[np.ndarray, np.ndarray]:
    """``choose`` for each of N independent records at once: y (F, N, ...) → window (N,)
    and harmonics (N,), each record's series (its trailing axes) sharing one choice."""
    y = np.asarray(y, dtype=float)
    F, N = y.shape[:2]
    cands, rss = _scores(y.reshape(F, -1), dt, hz, windows, harmonics)
    per = np.nanmean(rss.reshape(len(cands), N, -1), axis=2)  # (C, N)
    gcv = per / (1.0 - np.array([c[2] for c in cands]))[:, None] ** 2
    best = np.argmin(np.where(np.isfinite(gcv), gcv, np.inf), axis=0)
    return np.array([cands[b][0] for b in best]), np.array([cands[b][1] for b in best])
