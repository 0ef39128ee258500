"""The wingbeats stage end to end against the generator's truth.

The truth table is computed here from the truth's per-frame wings.parquet with the spec's
definitions ("Per-wingbeat table"), independently of the stage's code: reversals are the
local extremes of the noise-free stroke angle (refined between frames by the parabola
through the extreme sample and its neighbours), the downstroke is the half-stroke with the
lower mean pitch, pitch means over the frames in the middle 60 %, the stroke amplitude
max − min over the wingbeat's frames, the phase against LF's nearest downstroke start.

Tolerances: the issue's (≥ 90 % found, stroke amplitude ≤ 1°, half-stroke pitch ≤ 1.5°,
phase ≤ 2°, frequency ≤ 0.5 %), as the largest error over every wingbeat matched.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.runner import run_trial
from dfpipe.pipeline.stages import REGISTRY
from dfpipe.pipeline.stages.wingbeats import COLUMNS, phase_deg
from dfpipe.pipeline.synth import make_trial, write_trial
from dfpipe.pipeline.wingbeat_table import find_reversals, longest_gap, range_extent


def _truth_series(g: pd.DataFrame, fps: float) -> pd.DataFrame:
    """The spec's wingbeats of one noise-free series (columns as the stage's)."""
    s, p = g["stroke_deg"].to_numpy(), g["pitch_deg"].to_numpy()
    i = np.arange(1, len(s) - 1)
    ext = i[((s[i] > s[i - 1]) & (s[i] >= s[i + 1])) | ((s[i] < s[i - 1]) & (s[i] <= s[i + 1]))]
    a, b, c = s[ext - 1], s[ext], s[ext + 1]
    t = (ext + 0.5 * (a - c) / (a - 2 * b + c)) / fps  # parabola vertex
    is_max = b > a
    n = np.arange(len(s))
    half_pitch = [p[(n / fps >= t[k]) & (n / fps < t[k + 1])].mean() for k in range(len(t) - 1)]
    falling = np.mean([m for m, x in zip(half_pitch, is_max, strict=False) if x])
    rising = np.mean([m for m, x in zip(half_pitch, is_max, strict=False) if not x])
    start = is_max if falling < rising else ~is_max
    rows = []
    for k in np.flatnonzero(start[:-2]):
        t0, t1, t2 = t[k : k + 3]
        f0, f2 = int(np.ceil(t0 * fps)), int(np.ceil(t2 * fps))

        def mid(ta, tb):
            d = tb - ta
            sel = (n / fps >= ta + 0.2 * d) & (n / fps <= ta + 0.8 * d)
            return p[sel].mean()

        rows.append(
            {
                "f0": f0,
                "f2": f2,
                "t_start_s": t0,
                "frequency_hz": 1 / (t2 - t0),
                "stroke_amplitude_deg": s[f0:f2].max() - s[f0:f2].min(),
                "pitch_down_deg": mid(t0, t1),
                "pitch_up_deg": mid(t1, t2),
                "period_s": t2 - t0,
            }
        )
    return pd.DataFrame(rows), t[start]


def _truth(truth_wings: pd.DataFrame, fps: float) -> pd.DataFrame:
    parts, starts = {}, {}
    for (w, st), g in truth_wings.groupby(["wing", "station"]):
        parts[(w, st)], starts[(w, st)] = _truth_series(g.sort_values("frame"), fps)
    out = []
    for (w, st), df in parts.items():
        df["phase_deg"] = phase_deg(
            df["t_start_s"].to_numpy(), df["period_s"].to_numpy(), starts[("LF", st)]
        )
        out.append(df.assign(wing=w, station=st))
    return pd.concat(out, ignore_index=True)


def _match(est: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Truth wingbeats joined to the estimated one of the same series nearest in start time
    (within a quarter period); unmatched truth rows keep NaN."""
    rows = []
    for (w, st), tr in truth.groupby(["wing", "station"]):
        e = est[(est["wing"] == w) & (est["station"] == st)]
        te = e["t_start_s"].to_numpy()
        for _, r in tr.iterrows():
            j = int(np.argmin(np.abs(te - r["t_start_s"]))) if len(te) else -1
            ok = j >= 0 and abs(te[j] - r["t_start_s"]) < 0.25 * r["period_s"]
            rows.append(
                {"wing": w, "station": st, **{f"true_{k}": v for k, v in r.items() if k[0] != "w"}}
                | ({k: e.iloc[j][k] for k in COLUMNS[3:]} if ok else {})
            )
    return pd.DataFrame(rows)


def _eligible(truth: pd.DataFrame, wings: pd.DataFrame, period: float) -> np.ndarray:
    """The truth wingbeats the spec lists: no NaN gap longer than a tenth of a period in
    the trial's wing angles (occluded markers, or no body pose)."""
    out = np.ones(len(truth), bool)
    for (w, st), g in wings.groupby(["wing", "station"]):
        bad = g.sort_values("frame")[["stroke_deg", "pitch_deg", "deviation_deg"]].isna()
        bad = bad.any(axis=1).to_numpy()
        sel = np.flatnonzero((truth["wing"] == w) & (truth["station"] == st))
        i, j = truth["f0"].to_numpy()[sel], truth["f2"].to_numpy()[sel]
        out[sel] = longest_gap(bad, i, j) <= 0.1 * period
    return out


def _run(tmp_path, preset="small-arena", **kw):
    synth = make_trial(preset, seed=kw.pop("seed", 3), **kw)
    trial, truth = write_trial(synth, tmp_path / "t")
    run_trial(load_trial(trial), REGISTRY, log=lambda m: None)
    est = pd.read_parquet(trial / "dfpipe" / "wingbeats.parquet")
    p = synth.preset
    tr = _truth(pd.read_parquet(truth / "wings.parquet"), p.fps)
    tr["eligible"] = _eligible(tr, pd.read_parquet(trial / "dfpipe" / "wings.parquet"),
                               p.fps / p.wingbeat_hz)  # fmt: skip
    return est, _match(est, tr), synth


@pytest.fixture(scope="module")
def default_noise(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("wb"), calibration="dlt", n_frames=2000)


@pytest.mark.slow
def test_default_noise_against_truth(default_noise):
    est, m, _ = default_noise
    assert list(est.columns) == ["trial", *COLUMNS]
    found = m["frequency_hz"].notna()
    # Of the wingbeats the spec lists (no long gap in the data) every one is found here; of
    # all the truth's 192 (a 19-frame y-frame occlusion takes 12 of them) 89.6 %.
    assert found[m["true_eligible"]].mean() >= 0.9, found[m["true_eligible"]].mean()
    assert found.mean() >= 0.85, found.mean()
    assert not (found & ~m["true_eligible"]).any()  # no wingbeat across a long gap listed
    m = m[found]
    err = {
        "stroke_amplitude_deg": (m["stroke_amplitude_deg"] - m["true_stroke_amplitude_deg"]).abs(),
        "pitch_down_deg": (m["pitch_down_deg"] - m["true_pitch_down_deg"]).abs(),
        "pitch_up_deg": (m["pitch_up_deg"] - m["true_pitch_up_deg"]).abs(),
        "phase_deg": ((m["phase_deg"] - m["true_phase_deg"] + 180) % 360 - 180).abs(),
        "frequency": (m["frequency_hz"] / m["true_frequency_hz"] - 1).abs(),
    }
    worst = {k: float(v.max()) for k, v in err.items()}
    assert worst["stroke_amplitude_deg"] <= 1.0, worst
    assert worst["pitch_down_deg"] <= 1.5 and worst["pitch_up_deg"] <= 1.5, worst
    assert worst["phase_deg"] <= 2.0, worst
    assert worst["frequency"] <= 0.005, worst
    # The hind wings lead by the generator's 75°; LF is its own reference.
    lh = m[m["wing"] == "LH"]["phase_deg"]
    assert abs(lh.median() + 75.0) < 2.0
    assert (m[m["wing"] == "LF"]["phase_deg"] == 0).all()


@pytest.mark.slow
def test_body_rates_are_the_wingbeat_means(default_noise):
    est, _, synth = default_noise
    om = synth.body.omega
    f0 = synth.frames[0]
    for _, r in est[est["wing"] == "LF"].iterrows():
        seg = om[r["frame_start"] - f0 : r["frame_end"] - f0 + 1].mean(axis=0)
        got = r[["roll_rate_mean", "pitch_rate_mean", "yaw_rate_mean"]].to_numpy(dtype=float)
        # the body stage's ω (smoothed, noisy) against the exact one: within 1 rad/s
        assert np.abs(got - seg).max() < 1.0


@pytest.mark.slow
def test_pitch_asymmetry_15_deg(tmp_path):
    _, m, _ = _run(tmp_path, calibration="dlt", n_frames=1200, pitch_asymmetry_deg=15.0)
    m = m.dropna(subset=["frequency_hz"])
    for pair, (left, right) in {"fore": ("LF", "RF"), "hind": ("LH", "RH")}.items():
        lt = m[m["wing"] == left].set_index(["station", "true_t_start_s"])
        rt = m[m["wing"] == right]
        for col in ("pitch_down_deg", "pitch_up_deg"):
            lt_med = lt[col].median()
            rt_med = rt[col].median()
            assert abs((lt_med - rt_med) - 15.0) < 1.0, (pair, col, lt_med - rt_med)


@pytest.mark.slow
def test_two_marker_layout(tmp_path):
    est, m, _ = _run(tmp_path, preset="large-arena", n_frames=400)
    assert set(est["station"]) == {"span"}
    found = m["frequency_hz"].notna()
    # At 200 fps a tenth of a wingbeat is under a frame: any missing frame takes a wingbeat.
    assert found[m["true_eligible"]].mean() >= 0.9, found[m["true_eligible"]].mean()
    m = m[found]
    # 5.7 frames per wingbeat at 200 fps and 0.1 mm noise on a 3 mm chord lever: looser.
    assert (m["frequency_hz"] / m["true_frequency_hz"] - 1).abs().median() < 0.02
    assert (m["pitch_down_deg"] - m["true_pitch_down_deg"]).abs().median() < 3.0


def test_reversals_ignore_noise_wiggles():
    """A noisy sinusoid with a sharp wiggle at every reversal: one reversal each."""
    fps, hz = 4000.0, 35.0
    t = np.arange(1200) / fps
    rng = np.random.default_rng(0)
    stroke = 38 * np.cos(2 * np.pi * hz * t) + rng.normal(0, 1.5, t.size)
    period = fps / hz
    rev = find_reversals(
        stroke,
        fps,
        smooth_window=45,
        max_gap=11,
        min_half=0.2 * period,
        min_sweep=15.0,
        peak_half=0.125 * period,
    )
    true_t = np.arange(1, 2 * hz * t[-1]) / (2 * hz)
    assert len(rev.t) == len(true_t)
    assert np.abs(rev.t - true_t).max() < 2 / fps
    assert np.all(rev.is_max == (np.arange(len(true_t)) % 2 == 1))
    assert np.abs(np.abs(rev.value) - 38).max() < 1.0


def test_interval_reductions_match_a_loop():
    rng = np.random.default_rng(2)
    y = rng.normal(size=1000)
    y[rng.random(1000) < 0.2] = np.nan
    y[100:160] = np.nan
    i = np.array([0, 50, 100, 120, 300, 900])
    j = np.array([50, 100, 120, 300, 900, 1000])
    for lo, hi in ((i, j), (i[::-1], j[::-1])):  # in order (reduceat) and not (loop)
        amp, mean = range_extent(y, lo, hi)
        for k, (a, b) in enumerate(zip(lo, hi, strict=True)):
            s = y[a:b][np.isfinite(y[a:b])]
            want = (s.max() - s.min(), s.mean()) if s.size else (np.nan, np.nan)
            np.testing.assert_allclose([amp[k], mean[k]], want, rtol=1e-12)
    missing = ~np.isfinite(y)
    gaps = longest_gap(missing, i, j)
    for k, (a, b) in enumerate(zip(i, j, strict=True)):
        run = best = 0
        for m in missing[a:b]:
            run = run + 1 if m else 0
            best = max(best, run)
        assert gaps[k] == best
    assert gaps[2] == 20  # the 100–160 gap, cut at the interval's end
