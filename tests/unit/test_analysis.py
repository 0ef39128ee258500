"""phase_average, asymmetry and regress on tables with known answers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dfpipe.analysis import asymmetry, phase_average, regress

FPS, HZ = 4000.0, 35.0


def _tables(n_beats=6, noise=0.0, trial="t1", down_frac=0.45, seed=0):
    """A wing whose half-strokes are known functions of their own phase u in [0, 1]:
    stroke 40 cos(πu) on the downstroke, −40 cos(πu) on the upstroke; pitch 30 + 10u down,
    140 − 20u up. Returns (wings, wingbeats) for LF mid."""
    rng = np.random.default_rng(seed)
    period = 1 / HZ
    t = np.arange(int(n_beats * period * FPS) + 40) / FPS
    ph = (t / period) % 1.0
    down = ph < down_frac
    u = np.where(down, ph / down_frac, (ph - down_frac) / (1 - down_frac))
    stroke = np.where(down, 40 * np.cos(np.pi * u), -40 * np.cos(np.pi * u))
    pitch = np.where(down, 30 + 10 * u, 140 - 20 * u)
    wings = pd.DataFrame(
        {
            "trial": trial,
            "frame": np.arange(len(t)) + 1,
            "time_s": t,
            "wing": "LF",
            "station": "mid",
            "stroke_deg": stroke + rng.normal(0, noise, len(t)),
            "deviation_deg": 0.0,
            "pitch_deg": pitch + rng.normal(0, noise, len(t)),
        }
    )
    beats = pd.DataFrame(
        {
            "trial": trial,
            "wing": "LF",
            "station": "mid",
            "wingbeat": np.arange(n_beats),
            "t_start_s": np.arange(n_beats) * period,
            "period_s": period,
            "downstroke_fraction": down_frac,
        }
    )
    return wings, beats


def test_phase_average_recovers_the_half_stroke_shapes():
    wings, beats = _tables()
    pa = phase_average(wings, beats, n=50)
    assert set(pa["half"]) == {"down", "up"} and len(pa) == 100
    d = pa[pa["half"] == "down"]
    u = d["phase"].to_numpy()
    assert np.allclose(u, np.linspace(0, 1, 50))
    # cubic spline of a smooth curve at 114 samples per wingbeat: 1e-4° or better
    assert np.abs(d["stroke_deg_mean"] - 40 * np.cos(np.pi * u)).max() < 1e-3
    assert np.abs(d["pitch_deg_mean"] - (30 + 10 * u)).max() < 1e-3
    up = pa[pa["half"] == "up"]
    assert np.abs(up["pitch_deg_mean"] - (140 - 20 * up["phase"])).max() < 1e-3
    assert (pa["n_halfstrokes"] == 6).all()
    assert pa["stroke_deg_sd"].max() < 1e-3  # identical wingbeats


def test_phase_average_does_not_extrapolate_into_a_gap():
    # The end of one downstroke lies in a 10-frame gap (the stage keeps wingbeats with gaps
    # up to a tenth of a period): a cubic extrapolated over it invented values of hundreds
    # of degrees; that half-stroke is NaN there instead, and the others carry the mean.
    wings, beats = _tables()
    period = 1 / HZ
    t_rev = 2 * period + 0.45 * period  # end of the third downstroke
    gap = (wings["time_s"] > t_rev - 10 / FPS) & (wings["time_s"] <= t_rev + 1e-9)
    wings.loc[gap, ["stroke_deg", "pitch_deg"]] = np.nan
    pa = phase_average(wings, beats, n=50)
    d = pa[pa["half"] == "down"]
    u = d["phase"].to_numpy()
    assert np.abs(d["stroke_deg_mean"] - 40 * np.cos(np.pi * u)).max() < 1e-3
    assert np.abs(d["pitch_deg_mean"] - (30 + 10 * u)).max() < 1e-3


def test_phase_average_columns_are_fitted_as_if_alone():
    # Columns with the same finite samples share one spline fit; a column with its own
    # gaps (here pitch only) gets its own. Either way each column comes out as when it is
    # averaged alone.
    wings, beats = _tables(noise=0.5)
    wings.loc[wings.index[[30, 31, 200, 201, 202]], "pitch_deg"] = np.nan
    cols = ("stroke_deg", "deviation_deg", "pitch_deg")
    pa = phase_average(wings, beats, n=30, columns=cols)
    for c in cols:
        one = phase_average(wings, beats, n=30, columns=(c,))
        for s in ("mean", "sd"):
            np.testing.assert_allclose(pa[f"{c}_{s}"], one[f"{c}_{s}"], rtol=1e-12, atol=1e-12)
    assert pa["pitch_deg_mean"].notna().all()


def test_phase_average_gap_free_half_strokes_fitted_together_as_one_by_one(monkeypatch):
    # Equally spaced gap-free half-strokes share stacked spline fits in the sample index (a
    # cubic spline does not change under t = t_i + k dt); the rest, and everything when
    # that path is switched off, get one fit each. Both give the same numbers.
    from dfpipe.pipeline.analysis import stats

    wings, beats = _tables(n_beats=8, noise=0.5)
    wings.loc[wings.index[[300, 301]], "pitch_deg"] = np.nan  # one half-stroke with a gap
    batched = phase_average(wings, beats, n=40)
    fits = []
    gap_free = stats._gap_free_fits
    monkeypatch.setattr(stats, "_gap_free_fits", lambda *a: fits.append(gap_free(*a)) or {})
    general = phase_average(wings, beats, n=40)
    assert sum(map(len, fits)) == 8 * 2 - 1  # all half-strokes but the gapped one
    pd.testing.assert_frame_equal(batched, general, rtol=1e-10, atol=1e-10)
    assert batched["pitch_deg_mean"].notna().all() and (batched["n_halfstrokes"] == 8).all()


def test_phase_average_sd_is_the_noise_across_trials():
    parts = [_tables(n_beats=20, noise=1.0, trial=f"t{k}", seed=k) for k in range(3)]
    wings = pd.concat([p[0] for p in parts])
    beats = pd.concat([p[1] for p in parts])
    pa = phase_average(wings, beats, n=21, columns=("pitch_deg",))
    assert (pa["n_halfstrokes"] == 60).all()
    # the spline through noisy samples passes through them: its SD is the noise (1°)
    mid = pa[(pa["phase"] > 0.1) & (pa["phase"] < 0.9)]
    assert 0.8 < mid["pitch_deg_sd"].mean() < 1.2
    assert (
        np.abs(mid[mid["half"] == "down"]["pitch_deg_mean"] - (30 + 10 * mid["phase"])).max() < 0.6
    )


def _beats(wing, t0, pitch_down, pitch_up, amp, phase, roll):
    n = len(t0)
    return pd.DataFrame(
        {
            "trial": "t",
            "wing": wing,
            "station": "mid",
            "wingbeat": np.arange(n),
            "t_start_s": t0,
            "period_s": 1 / HZ,
            "pitch_down_deg": pitch_down,
            "pitch_up_deg": pitch_up,
            "stroke_amplitude_deg": amp,
            "phase_deg": phase,
            "roll_rate_mean": roll,
            "pitch_rate_mean": 0.0,
            "yaw_rate_mean": 0.0,
        }
    )


def test_asymmetry_pairs_nearest_wingbeats():
    t = np.arange(5) / HZ
    lf = _beats("LF", t, 35.0, 145.0, 80.0, 0.0, np.arange(5.0))
    # RF: one wingbeat missing (the left one there has no partner), starts 1 ms later
    rf = _beats("RF", np.delete(t, 2) + 0.001, 30.0, 139.0, 76.0, 12.6, 0.0)
    a = asymmetry(pd.concat([lf, rf]))
    assert list(a["wingbeat"]) == [0, 1, 3, 4] and set(a["pair"]) == {"fore"}
    assert np.allclose(a["pitch_down_diff_deg"], 5.0)
    assert np.allclose(a["pitch_up_diff_deg"], 6.0)
    assert np.allclose(a["pitch_mean_diff_deg"], 5.5)
    assert np.allclose(a["stroke_amplitude_diff_deg"], 4.0)
    assert np.allclose(a["phase_deg"], -12.6)
    assert list(a["roll_rate_mean"]) == [0.0, 1.0, 3.0, 4.0]


def test_regress_against_closed_form():
    rng = np.random.default_rng(1)
    x = rng.uniform(-10, 10, 200)
    y = 0.3 * x + 1.0 + rng.normal(0, 0.5, 200)
    df = pd.DataFrame({"x": x, "y": y})
    df.loc[3, "y"] = np.nan
    fit = regress(df, "x", "y")
    ok = np.isfinite(df["y"])
    slope, icpt = np.polyfit(x[ok], y[ok], 1)
    assert fit.n == 199
    assert fit.slope == pytest.approx(slope, rel=1e-10)
    assert fit.intercept == pytest.approx(icpt, rel=1e-10)
    assert fit.r == pytest.approx(np.corrcoef(x[ok], y[ok])[0, 1], rel=1e-10)
    assert fit.slope_ci[0] < 0.3 < fit.slope_ci[1] and fit.p < 1e-50
    # t-based CI: slope ± t(0.975, n − 2) · SE
    se = np.sqrt(
        np.sum((y[ok] - slope * x[ok] - icpt) ** 2) / 197 / np.sum((x[ok] - x[ok].mean()) ** 2)
    )
    from scipy import stats

    half = stats.t.ppf(0.975, 197) * se
    assert fit.slope_ci == pytest.approx((slope - half, slope + half), rel=1e-8)
    assert np.isnan(regress(df.iloc[:2], "x", "y").slope)
