"""The report's array functions: decimation, rigid pairs, warning groups."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline.report.data import (
    decimate_index,
    group_warnings,
    rigid_distances,
    rigid_pairs,
)


def test_short_series_are_not_decimated():
    np.testing.assert_array_equal(decimate_index(np.arange(2000.0)), np.arange(2000))


def test_decimation_keeps_spikes_gaps_and_ends():
    rng = np.random.default_rng(0)
    y = rng.normal(0, 1, 100_000)
    y[31_337] = 50.0  # one spike
    y[70_000:70_003] = np.nan  # a short gap
    idx = decimate_index(y, 2000)
    assert len(idx) <= 2000 * 1.05
    assert np.all(np.diff(idx) > 0)
    assert {0, 99_999, 31_337, int(np.nanargmin(y))} <= set(idx.tolist())
    assert np.isnan(y[idx]).any()  # the gap still breaks the drawn line


def test_decimation_of_several_columns_keeps_each_extreme():
    y = np.zeros((50_000, 3))
    y[10, 0], y[20_000, 1], y[49_000, 2] = 5, -5, 7
    idx = set(decimate_index(y, 1000).tolist())
    assert {10, 20_000, 49_000} <= idx


def test_rigid_pairs_by_names():
    names = [
        "yframe1",
        "yframe2",
        "yframe3",
        "LF_mid_LE",
        "LF_mid_TE",
        "LF_span1",
        "RF_mid_C",
        "pt7",
    ]
    pairs = rigid_pairs(names)
    groups = [p.group for p in pairs]
    assert groups.count("y-frame") == 3
    assert groups.count("LF") == 3  # three LF markers, three pairs
    assert groups.count("RF") == 0  # one marker: no pair
    assert all("pt7" not in (p.a, p.b) for p in pairs)


def test_rigid_distances_of_a_known_pair():
    # Two points 10 apart, with a known distance error per frame.
    err = np.array([0.1, -0.1, 0.3, np.nan, -0.3])
    rows = []
    for f, e in enumerate(err):
        rows.append({"frame": f, "point": 1, "name": "yframe1", "x": 0.0, "y": 0.0, "z": 0.0})
        rows.append({"frame": f, "point": 2, "name": "yframe2", "x": 10.0 + e, "y": 0.0, "z": 0.0})
    frames, dev, mean, pairs = rigid_distances(pd.DataFrame(rows))
    assert [(p.a, p.b) for p in pairs] == [("yframe1", "yframe2")]
    np.testing.assert_array_equal(frames, np.arange(5))
    assert mean[0] == pytest.approx(np.nanmean(10 + err), abs=1e-12)
    np.testing.assert_allclose(dev[:, 0], err - np.nanmean(err))
    assert np.nanmean(np.abs(dev[:, 0])) == pytest.approx(0.2, abs=1e-12)  # |±0.1|, |±0.3|


def test_warnings_grouped_by_wording():
    names = ["yframe1", "LF_mid_TE", "RF_outer_C"]
    warns = [
        "triangulation: yframe1 seen by < 2 cameras in 75 frames (2 gaps, longest frames "
        "52–115) → NaN",
        "triangulation: LF_mid_TE seen by < 2 cameras in 1 frames (1 gap, longest frames "
        "337–337) → NaN",
        "triangulation: RF_outer_C seen by < 2 cameras in 9 frames (1 gap, longest frames "
        "142–150) → NaN",
        "wings: LF inner: NaN in 75 of 480 frames (markers or body pose missing)",
        "wings: RH outer: NaN in 81 of 480 frames (markers or body pose missing)",
        "body: no pose in 75 frames: a y-frame point is missing → NaN",
    ]
    groups = group_warnings(warns, names)
    assert [len(m) for _, m in groups] == [3, 2, 1]
    assert groups[0][0].startswith("triangulation: <marker> seen by < # camera(s)")
    assert groups[1][0] == (
        "wings: <wing> <station>: NaN in # of # frame(s) (marker(s) or body pose missing)"
    )
    assert sum(len(m) for _, m in groups) == len(warns)


def test_bands_break_at_nan_and_follow_their_bounds():
    pytest.importorskip("matplotlib")
    from dfpipe.pipeline.report import figures as F

    _fig, ax = F.figure(1, 1, 4, 3)
    x = np.linspace(0, 2, 9)
    lo, hi = np.sin(x) - 0.5, np.sin(x) + 0.5
    hi[4] = np.nan  # breaks the first band in two; a 1-sample piece draws nothing
    lo2 = lo.copy()
    lo2[1] = np.nan
    F.bands(ax[0, 0], [(x, lo, hi, "#1f77b4"), (x, lo2, hi + 1, "#d62728")])
    (pc,) = ax[0, 0].collections
    paths = [p.vertices for p in pc.get_paths()]
    assert len(paths) == 4  # [0:4], [5:9]; then [2:4], [5:9] ([0:1] is too short to fill)
    first = paths[0][:8]  # PolyCollection closes each polygon with its first vertex
    np.testing.assert_allclose(first[:4], np.column_stack([x[:4], hi[:4]]))
    np.testing.assert_allclose(first[4:], np.column_stack([x[:4][::-1], lo[:4][::-1]]))
    assert len(pc.get_facecolors()) == 4
    # The band is in the axes' data limits (nothing clipped off).
    assert ax[0, 0].dataLim.y1 >= np.nanmax(hi + 1) and ax[0, 0].dataLim.y0 <= np.nanmin(lo)


def test_figure_ticks_stay_in_view():
    pytest.importorskip("matplotlib")
    from matplotlib.ticker import MaxNLocator

    from dfpipe.pipeline.report import figures as F

    _fig, ax = F.figure(2, 1, 6, 4, sharex=True)
    for a, (lo, hi) in zip(ax[:, 0], [(0.013, 0.117), (-31.5, 42.2)], strict=True):
        a.set_xlim(0.013, 0.117)
        a.set_ylim(lo, hi)
    for axis, (lo, hi), n in (
        (ax[0, 0].xaxis, (0.013, 0.117), 5),
        (ax[1, 0].yaxis, (-31.5, 42.2), 3),
    ):
        locs = axis.get_majorticklocs()
        assert len(locs) >= 2 and np.all((locs >= lo) & (locs <= hi)), locs
        # The ticks MaxNLocator gives inside the view, none of the ones beyond it.
        plain = np.asarray(MaxNLocator(n).tick_values(lo, hi))
        np.testing.assert_allclose(locs, plain[(plain >= lo) & (plain <= hi)])
        assert len(plain) > len(locs)


def test_two_report_processes_only_with_an_idle_core(monkeypatch):
    import os

    from dfpipe.pipeline.report import helper

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    for load, jobs in ((0.2, 2), (1.0, 2), (1.6, 1), (3.0, 1)):
        monkeypatch.setattr(os, "getloadavg", lambda load=load: (load, load, load))
        assert helper.default_jobs() == jobs, load
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    monkeypatch.setattr(os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    assert helper.default_jobs() == 1
    assert helper.start("unused", None, jobs=1) is None
