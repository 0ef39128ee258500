"""Shared test fixtures: deterministic hypothesis, a simple known camera rig."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from scipy.spatial.transform import Rotation

from dfpipe.calibration.dlt import from_krt

# Property tests are reproducible: the same examples on every machine and every run.
settings.register_profile(
    "dfpipe",
    derandomize=True,
    deadline=None,
    max_examples=60,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("dfpipe")


def ring_rig(
    n_cams: int = 3, distance: float = 600.0, focal: float = 3000.0, seed: int = 0
) -> np.ndarray:
    """DLTs (C, 11) of cameras on a ring around the origin, all looking at it (top-left px)."""
    rng = np.random.default_rng(seed)
    Ls = []
    for c in range(n_cams):
        az = 2 * np.pi * c / n_cams + rng.normal(0, 0.1)
        centre = distance * np.array([np.cos(az), np.sin(az), 0.3 + 0.2 * c / n_cams])
        fwd = -centre / np.linalg.norm(centre)
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd])  # rows: camera axes in lab coordinates
        R = Rotation.from_rotvec(rng.normal(0, 0.02, 3)).as_matrix() @ R
        K = np.array(
            [[focal, 0, 512 + rng.normal(0, 5)], [0, focal, 512 + rng.normal(0, 5)], [0, 0, 1]]
        )
        Ls.append(from_krt(K, R, -R @ centre))
    return np.stack(Ls)


@pytest.fixture
def rig3() -> np.ndarray:
    return ring_rig(3)


def write_dlt_trial(
    folder,
    *,
    n_frames: int = 30,
    n_points: int = 6,
    noise_px: float = 0.0,
    origin: str = "top-left",
    extra_toml: str = "",
    seed: int = 0,
):
    """A small trial with given DLT coefficients and random 3D points (returns truth X).

    Enough for loader, runner and CLI tests without the synthetic dragonfly.
    """
    from pathlib import Path

    from dfpipe.pipeline.pointfiles import write_dlt, write_xypts

    folder = Path(folder)
    (folder / "calibration").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    L = ring_rig(3, seed=seed)
    X = rng.uniform(-60, 60, (n_frames, n_points, 3))
    uv = project_dlt(L, X) + rng.normal(0, noise_px, (n_frames, n_points, 3, 2))
    if origin == "bottom-left":
        from dfpipe.calibration.dlt import flip_v

        L = flip_v(L, 1024)
        uv[..., 1] = 1024 - uv[..., 1]
    write_dlt(folder / "calibration" / "dlt_coefs.csv", L)
    write_xypts(folder / "tracks_xypts.csv", uv)
    (folder / "trial.toml").write_text(
        f"""[trial]
fps = 1000
units = "mm"

[cameras]
names = ["cam1", "cam2", "cam3"]
origin = "{origin}"
image_size = [[1024, 1024], [1024, 1024], [1024, 1024]]

[calibration]
dlt = "calibration/dlt_coefs.csv"

[tracks]
file = "tracks_xypts.csv"
{extra_toml}"""
    )
    return X, L


def project_dlt(L, X):
    from dfpipe.calibration.dlt import project

    return project(L, X)


def set_toml_key(toml, section: str, key: str, literal: str) -> None:
    """Set ``key = literal`` (a TOML literal) in ``[section]`` of a trial.toml, adding the
    section when absent; an earlier value of the key is replaced."""
    import re

    text = toml.read_text()
    head = f"[{section}]\n"
    if head not in text:
        text += f"\n{head}"
    start = text.index(head) + len(head)
    end = text.find("\n[", start)
    end = len(text) if end < 0 else end + 1
    body = re.sub(rf"(?m)^{re.escape(key)} = .*\n?", "", text[start:end])
    toml.write_text(text[:start] + f"{key} = {literal}\n" + body + text[end:])
