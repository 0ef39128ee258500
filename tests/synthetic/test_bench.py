"""`dfpipe bench angular-velocity`: the thesis's Tables 4.1/4.2 reproduced, then beaten.

The fast tests check the parts (motions, noise, estimator identities, batching) and the
noise-free table, which is deterministic and cheap; the one slow test runs the whole
benchmark at 500 repeats through the command line, as a user would.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline import angular
from dfpipe.pipeline.bench import (
    DFPIPE_METHODS,
    FLAGGED_CELLS,
    PUBLISHED,
    THESIS_METHODS,
    TUNED,
    BenchConfig,
    dfpipe_estimators,
    make_motion,
    marker_tracks,
    mean_abs_difference,
    run_tables,
    thesis_estimators,
    true_mode_summary,
)
from dfpipe.pipeline.cli import main
from dfpipe.pipeline.io import read_metadata

CFG = BenchConfig()


def _thesis_means(df: pd.DataFrame, table: str) -> pd.DataFrame:
    """Thesis-mode error per method (columns) and motion (rows), mean over axes."""
    d = df[(df.table == table) & (df.reference == "thesis")]
    return d.groupby(["motion", "method"])["error_pct"].mean().unstack()[list(THESIS_METHODS)]


def _assert_thesis_conclusions(df: pd.DataFrame, table: str, *, noise_free: bool) -> None:
    """The thesis's qualitative findings (§4.1.9), from the reproduced table."""
    m = _thesis_means(df, table)
    for motion in (1, 2):  # Euler best on the dragonfly-like motions
        assert m.loc[motion].idxmin() == "euler", m.loc[motion]
    if noise_free:  # quaternion best on the general motions without noise
        for motion in (4, 5):
            assert m.loc[motion].idxmin() == "quaternion", m.loc[motion]
    d = df[(df.table == table) & (df.reference == "thesis") & (df.method == "euler")]
    for motion in (4, 5):  # Euler fails: > 20 % on an axis, well behind the quaternion
        assert d[d.motion == motion]["error_pct"].max() > 20
        factor = 2.0 if noise_free else 1.4  # with noise every method is worse
        assert m.loc[motion, "euler"] > factor * m.loc[motion, "quaternion"], m.loc[motion]


# --- the parts ------------------------------------------------------------------------------


def test_published_tables_and_flagged_cells():
    for table in ("4.1", "4.2"):
        assert sorted(PUBLISHED[table]) == [1, 2, 3, 4, 5]
        assert all(v.shape == (3, 5) for v in PUBLISHED[table].values())
    # The flagged cells of Table 4.1 (motion 5, Z, marker methods) are motion 4's repeated.
    np.testing.assert_array_equal(PUBLISHED["4.1"][5][2, 3:], PUBLISHED["4.1"][4][2, 3:])
    assert {c[3] for c in FLAGGED_CELLS} == {"markers4", "markers3"}
    # Without noise the rotation-matrix and 4-marker columns agree, as ours do exactly.
    for m in (1, 2, 3):
        np.testing.assert_array_equal(PUBLISHED["4.1"][m][:, 1], PUBLISHED["4.1"][m][:, 3])


@pytest.mark.parametrize("motion", [1, 2, 3, 4, 5])
def test_motion_orientation_and_omega_agree(motion):
    # Sampled finely, vee(RᵀṘ) by central differences must equal the exact ω: checks the
    # Euler formulas (1–3) and the integration of ω (4–5) at once.
    cfg = replace(CFG, fps=20_000.0, n_frames=801)
    mo = make_motion(motion, cfg)
    R_dot = np.gradient(mo.R, cfg.dt, axis=0)
    w = angular.omega_rotation_matrix(mo.R, R_dot)[2:-2]
    scale = np.abs(mo.omega).max()
    # central differences at 50 µs: error ~ (ω dt)² / 6 of |ω| ≈ 1e-4 relative
    np.testing.assert_allclose(w, mo.omega[2:-2], atol=2e-4 * scale)
    assert np.allclose(np.linalg.det(mo.R), 1.0)


def test_marker_noise_is_a_uniform_cube():
    mo = make_motion(1)
    r0 = marker_tracks(mo.R, CFG.body_markers, 1, 0.0, np.random.default_rng(0))
    r = marker_tracks(mo.R, CFG.body_markers, 400, 0.5, np.random.default_rng(1))
    noise = r - r0
    assert r.shape == (200, 400, 4, 3)
    assert np.abs(noise).max() <= 0.5
    # uniform on [−h, h]: mean 0, variance h²/3 (8·10⁵ samples: ±0.5 % on the variance)
    assert abs(noise.mean()) < 2e-3
    assert noise.var() == pytest.approx(0.5**2 / 3, rel=0.01)
    # the four markers are 10 mm from the origin marker, along the body axes
    np.testing.assert_allclose(np.linalg.norm(r0[:, 0, 1:] - r0[:, 0, :1], axis=-1), 10.0)


def test_noise_free_identities():
    # Without noise the Euler (1–3) and quaternion (4–5) estimators *are* the thesis-mode
    # reference (the same smoother on the same parametrisation: 0 %, published 0.1–1 %),
    # and the rotation-matrix and 4-marker estimators coincide (as published).
    for m in range(1, 6):
        mo = make_motion(m)
        r = marker_tracks(mo.R, CFG.body_markers, 1, 0.0, np.random.default_rng(0))
        five = thesis_estimators(r, CFG.body_markers, CFG.dt, CFG.window, **CFG.lowess_kw)
        same = "euler" if m <= 3 else "quaternion"
        np.testing.assert_allclose(five[same][:, 0], mo.thesis_ref, atol=1e-6)
        np.testing.assert_allclose(five["rotation_matrix"], five["markers4"], atol=1e-6)


def test_repeats_are_independent_series():
    # All repeats go through the estimators as one array: each must come out as if alone.
    mo = make_motion(4)
    r = marker_tracks(mo.R, CFG.body_markers, 3, 0.5, np.random.default_rng(2))
    body, tuned = CFG.body_markers, TUNED[5.0]
    batch = {
        **thesis_estimators(r, body, CFG.dt, CFG.window),
        **dfpipe_estimators(r, body, CFG.dt, tuned),
    }
    for n in range(3):
        one = {**thesis_estimators(r[:, n : n + 1], body, CFG.dt, CFG.window),
               **dfpipe_estimators(r[:, n : n + 1], body, CFG.dt, tuned)}  # fmt: skip
        for k in THESIS_METHODS + DFPIPE_METHODS:
            np.testing.assert_allclose(batch[k][:, n], one[k][:, 0], atol=1e-8, err_msg=k)


# --- Table 4.1 (deterministic, cheap) ---------------------------------------------------------


@pytest.fixture(scope="module")
def table_4_1() -> pd.DataFrame:
    return run_tables(replace(CFG, noise_pct={"4.1": 0.0}))


def test_table_4_1_matches_the_thesis(table_4_1):
    # Issue 5: ≤ 3.5 points (an independent implementation reached 2.9). The residue is
    # the Euler column of motions 3–5, which dfpipe's branch-switching angles do better on
    # than the thesis's did (docs/bench-angular-velocity.md).
    assert mean_abs_difference(table_4_1, "4.1") <= 3.5
    _assert_thesis_conclusions(table_4_1, "4.1", noise_free=True)


def test_table_4_1_true_mode(table_4_1):
    s = true_mode_summary(table_4_1, "4.1")
    _, value = s["best_dfpipe"]
    assert value <= 5.0  # issue 5: the best dfpipe estimator ≤ 5 % without noise
    assert value < s["best_thesis"][1]  # quaternion ≈ 10 %
    assert value < s["best_thesis_per_motion"]  # ≈ 7.5 %
    assert s["mean"]["gated_spline"] <= 5.0


def test_cli_writes_the_table(tmp_path):
    out = tmp_path / "bench"
    assert (
        main(["bench", "angular-velocity", "--repeats", "3", "--seed", "1", "--out", str(out)]) == 0
    )
    path = out / "angular_velocity.parquet"
    df = pd.read_parquet(path)
    cols = ["table", "reference", "motion", "method", "axis", "error_pct", "error_pct_std",
            "published_pct", "noise_halfwidth_pct", "repeats", "window", "flagged"]  # fmt: skip
    assert list(df.columns) == cols
    n_five, n_all = 5 * 5 * 3, (5 + len(DFPIPE_METHODS)) * 5 * 3
    assert len(df) == 3 * (n_five + n_all)  # 3 tables, thesis rows (five) + true rows (all)
    assert set(df.table) == {"4.1", "4.2", "4.2-stated"}
    assert df[df.reference == "true"]["published_pct"].isna().all()
    assert df[df.reference == "thesis"]["published_pct"].notna().all()
    assert df[df.flagged].shape[0] == 2
    assert (df[df.table == "4.1"]["repeats"] == 1).all()
    assert (df[df.table != "4.1"]["repeats"] == 3).all()
    assert df[df.method == "gated_spline"]["window"].isna().all()
    assert (df[df.method == "euler"]["window"] == 5).all()
    meta = read_metadata(path)
    assert meta["stage"] == "bench-angular-velocity"
    assert meta["units"]["error_pct"] == "%"
    assert meta["params"]["noise_pct"] == {"4.1": 0.0, "4.2": 5.0, "4.2-stated": 10.0}


def test_cli_rejects_one_repeat(tmp_path, capsys):
    assert main(["bench", "angular-velocity", "--repeats", "1", "--out", str(tmp_path)]) == 2
    assert "--repeats must be at least 2" in capsys.readouterr().err


# --- the full benchmark -----------------------------------------------------------------------


@pytest.mark.slow
def test_full_benchmark_500_repeats(tmp_path, capsys):
    # (Its run time, ≤ 60 s in issue 5, is reported by the benchmark itself, not tested.)
    assert main(["bench", "angular-velocity", "--out", str(tmp_path)]) == 0
    report = capsys.readouterr().out
    assert "mean absolute cell difference" in report
    df = pd.read_parquet(tmp_path / "angular_velocity.parquet")
    assert mean_abs_difference(df, "4.1") <= 3.5
    # Issue 5: ≤ 3.0 (2.89–2.91 over seeds 0–1; the Euler cells of motions 3–5 are most of it)
    assert mean_abs_difference(df, "4.2") <= 3.0
    # the stated ±10 % noise is far from the published table; half of it is not
    assert mean_abs_difference(df, "4.2-stated") > 2 * mean_abs_difference(df, "4.2")
    _assert_thesis_conclusions(df, "4.2", noise_free=False)
    for table, limit in (("4.1", 5.0), ("4.2", 10.0)):
        s = true_mode_summary(df, table)
        value = s["best_dfpipe"][1]
        assert value <= limit, s
        assert value < s["best_thesis"][1] and value < s["best_thesis_per_motion"], s
    # 500 repeats: a cell's mean is known to std/√500 < 0.5 point (the GCV splines have the
    # widest spread, up to 8 points), well inside the margins above
    d = df[(df.table == "4.2") & (df.reference == "true")]
    assert (d.error_pct_std / np.sqrt(500) < 0.5).all()


@pytest.mark.slow
def test_worker_processes_give_the_same_table():
    # Each (table, motion) cell draws its own noise: two workers give the numbers one does
    # (to rounding: the workers' BLAS runs single-threaded, this process's may not).
    cfg = replace(CFG, noise_pct={"4.1": 0.0, "4.2": 5.0}, repeats=4)
    one = run_tables(cfg)
    two = run_tables(cfg, jobs=2)
    pd.testing.assert_frame_equal(one, two, check_exact=False, rtol=1e-9, atol=1e-9)
