"""Parse once: within a run each input file is parsed once, and nothing outlives the run."""

from __future__ import annotations

import numpy as np
import pandas as pd

from dfpipe.pipeline import pointfiles
from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.formats import cache, read_tracks
from dfpipe.pipeline.runner import run_trial
from dfpipe.pipeline.stages import REGISTRY
from tests.conftest import write_dlt_trial


def _count(monkeypatch, name):
    calls = []
    real = getattr(pointfiles, name)

    def counted(*a, **k):
        calls.append(a[0])
        return real(*a, **k)

    monkeypatch.setattr(pointfiles, name, counted)
    return calls


def test_run_parses_each_file_once(tmp_path, monkeypatch):
    X, _ = write_dlt_trial(tmp_path, n_frames=10, n_points=3)
    xy, dlt = _count(monkeypatch, "read_xypts"), _count(monkeypatch, "read_dlt")
    cfg = load_trial(tmp_path)
    run_trial(cfg, REGISTRY, log=lambda m: None)
    # validation, the DLT's origin check and triangulation read the tracks: one parse
    assert len(xy) == 1 and len(dlt) == 1
    got = pd.read_parquet(tmp_path / "dfpipe" / "points3d.parquet")[["x", "y", "z"]]
    np.testing.assert_allclose(got.to_numpy().reshape(10, 3, 3), X, atol=1e-8)
    assert cache._store() is None  # dropped with the run
    run_trial(cfg, REGISTRY, log=lambda m: None, force=True)
    assert len(xy) == 2  # a new run parses again


def test_a_changed_file_is_read_again_within_a_run(tmp_path):
    write_dlt_trial(tmp_path, n_frames=4, n_points=2)
    cfg = load_trial(tmp_path)
    with cache.parse_once():
        a = read_tracks(cfg)
        pointfiles.write_xypts(tmp_path / "tracks_xypts.csv", np.zeros((6, 2, 3, 2)) + 5.0)
        b = read_tracks(cfg)
    assert a.n_frames == 4 and b.n_frames == 6  # the size changed: a new key


def test_triangulation_releases_the_tracks_from_the_memo(tmp_path, monkeypatch):
    # The tracks' parse is shared by validation and triangulation, then dropped: the later
    # stages of a run do not hold the largest input (hundreds of MB at 100k frames).
    write_dlt_trial(tmp_path, n_frames=10, n_points=3)
    cfg = load_trial(tmp_path)
    held = []
    real = cache.release

    def spy(paths):
        real(paths)
        held.append({k[1] for k in cache._store()})

    monkeypatch.setattr("dfpipe.pipeline.stages.triangulation.release", spy)
    run_trial(cfg, REGISTRY, log=lambda m: None)
    tracks = str((tmp_path / "tracks_xypts.csv").resolve())
    assert len(held) == 1 and tracks not in held[0]


def test_release_outside_a_run_and_of_unknown_files_is_harmless(tmp_path):
    cache.release([tmp_path / "nothing.csv"])
    with cache.parse_once():
        value = cache.memo("x", tmp_path, None, lambda: np.zeros(2))
        cache.release([tmp_path / "other"])
        assert cache.memo("x", tmp_path, None, lambda: np.ones(2))[0] == value[0] == 0
        cache.release([tmp_path])
        assert cache.memo("x", tmp_path, None, lambda: np.ones(2))[0] == 1
