"""Assemble a synthetic trial in memory: truth and every point file, no disk access.

Marker numbering of the tracks (1-based, as in trial.toml): y-frame points 1–3, then the
wings in the order LF, RF, LH, RH, each station inner, mid, outer, each LE, C, TE (39
points); the large arena's two-marker layout has per wing span1 (inner), span2 (outer)
(11 points). Row k of the tracks is frame first_frame + k at time k / fps.

Random streams are spawned from ``default_rng(seed)`` in a fixed order, one per purpose,
so e.g. the wand does not change when only n_frames does.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .body import BodyMotion, body_motion
from .cameras import PinholeCamera, build_cameras, project
from .presets import PRESETS, Preset, apply_overrides
from .scene import (
    add_noise,
    anatomy_pose,
    axis_points,
    gap_mask,
    hang_poses,
    plumb_points,
    wand_ends,
    wand_visibility,
)
from .wings import ROLES, STATIONS, WINGS, WingMotion, wing_motion

__all__ = ["PointFile", "SynthTrial", "make_trial"]

# Append new streams at the end: the earlier ones (and so existing trials) stay the same.
_STREAMS = ("body", "wings", "occlusion", "noise", "wand", "anatomy", "hangs", "asymmetry")


@dataclass(frozen=True)
class PointFile:
    """One point file of the trial.

    xyz : (N, P, 3) true lab points, mm.
    clean : what the file holds without noise, NaN where unseen: (N, P, C, 2) measured
        (distorted) pixels in the trial's origin, or (N, P, 3) mm for 3D files.
    data : clean plus noise (and, for the wand, the outliers): what is written.
    """

    xyz: np.ndarray
    clean: np.ndarray
    data: np.ndarray

    @property
    def seen(self) -> np.ndarray:
        """(N, P, C) for 2D files or (N, P) for 3D: the file holds the point."""
        return np.isfinite(self.clean).all(axis=-1)


@dataclass(frozen=True)
class SynthTrial:
    """A synthetic trial and its truth, as arrays (``write_trial`` puts them on disk).

    time_s, frames : (F,) flight frames; marker_names : M names (point k + 1 = names[k]);
    wing_points : wing → {station: [LE, C, TE] numbers} or {"span": [inner, outer]};
    body : BodyMotion; wings : wing name → WingMotion; cameras : C true cameras (none for
    the large arena); tracks, anatomy, com (, wand, axes, plumb) : PointFile;
    wand_outliers : the displaced wand observations; anatomy_pose, hangs : the still poses
    (R_LB, com); params : the randomly drawn parameters.
    """

    preset: Preset
    seed: int
    name: str
    time_s: np.ndarray
    frames: np.ndarray
    marker_names: tuple[str, ...]
    wing_points: dict[str, dict[str, list[int]]]
    body: BodyMotion
    wings: dict[str, WingMotion]
    cameras: tuple[PinholeCamera, ...]
    tracks: PointFile
    anatomy: PointFile
    com: PointFile
    wand: PointFile | None
    wand_outliers: list[dict]
    axes: PointFile | None
    plumb: PointFile | None
    anatomy_pose: dict
    hangs: list[dict]
    params: dict

    @property
    def n_frames(self) -> int:
        return self.time_s.size

    @property
    def dlt(self) -> np.ndarray:
        """True DLT coefficients (C, 11) in the trial's pixel origin."""
        return np.stack([c.dlt(self.preset.origin) for c in self.cameras])


def _numbering(two_marker: bool) -> tuple[tuple[str, ...], dict[str, dict[str, list[int]]]]:
    names = ["yframe1", "yframe2", "yframe3"]
    points: dict[str, dict[str, list[int]]] = {}
    for w in WINGS:
        if two_marker:
            points[w] = {"span": [len(names) + 1, len(names) + 2]}
            names += [f"{w}_span1", f"{w}_span2"]
            continue
        points[w] = {}
        for st in STATIONS:
            points[w][st] = [len(names) + i for i in (1, 2, 3)]
            names += [f"{w}_{st}_{role}" for role in ROLES]
    return tuple(names), points


def _to_lab(R: np.ndarray, com: np.ndarray, pts_body: np.ndarray) -> np.ndarray:
    """Body points (..., P, 3) → lab, with R (..., 3, 3) and com (..., 3)."""
    return com[..., None, :] + np.einsum("...ij,...pj->...pi", R, pts_body)


def _still(n: int, R: np.ndarray, com: np.ndarray, pts_body: np.ndarray) -> np.ndarray:
    """n identical rows of a still pose: (n, P, 3) lab points."""
    return np.broadcast_to(_to_lab(R, com, pts_body), (n, len(pts_body), 3)).copy()


def make_trial(preset: str | Preset = "small-arena", seed: int = 0, **overrides) -> SynthTrial:
    """Make a synthetic trial in memory (pure: arrays only, no files).

    preset : a name in ``PRESETS`` or a ``Preset``; seed : for ``numpy.random.default_rng``
    (same seed and overrides → identical trial); overrides : any ``Preset`` field (see
    ``apply_overrides``), e.g. n_frames, noise_px, noise_mm, occlusion, deviation_deg,
    motion, origin, wingbeat_hz, fps, pitch_asymmetry_deg, pitch_asymmetry_spread_deg,
    roll_rate_per_asymmetry, distortion_k1, n_wand_frames, wand_outlier_frames, calibration.
    """
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"unknown synth preset {preset!r}; choose from {', '.join(PRESETS)}")
        preset = PRESETS[preset]
    p = apply_overrides(preset, overrides)
    rng = dict(zip(_STREAMS, np.random.default_rng(seed).spawn(len(_STREAMS)), strict=True))
    if p.pitch_asymmetry_spread_deg > 0:  # drawn per trial: a season of asymmetric flights
        spread = p.pitch_asymmetry_spread_deg
        p = dataclasses.replace(
            p, pitch_asymmetry_deg=float(rng["asymmetry"].uniform(-spread, spread))
        )

    k = np.arange(p.n_frames)
    t = k / p.fps
    body = body_motion(p, t, rng["body"])
    phase0 = rng["wings"].uniform(0, 2 * np.pi)
    wings = wing_motion(p, t, phase0)
    names, wing_points = _numbering(two_marker=not p.is_2d)
    Y = np.asarray(p.body.yframe)
    markers_body = np.concatenate(
        [np.broadcast_to(Y, (p.n_frames, 3, 3))] + [wings[w].markers for w in WINGS], axis=1
    )
    xyz = _to_lab(body.R_LB, body.com, markers_body)
    M = xyz.shape[1]

    landmarks = np.array([p.body.front_left, p.body.front_right, p.body.rear])
    anat_R, anat_com = anatomy_pose(p, rng["anatomy"])
    anat_xyz = _still(p.n_anatomy_frames, anat_R, anat_com, np.vstack([Y, landmarks]))
    hangs = hang_poses(p, rng["hangs"])
    com_xyz = np.concatenate([_still(p.n_hang_frames, h["R_LB"], h["com"], Y) for h in hangs])
    for i, h in enumerate(hangs):
        h["frames"] = [i * p.n_hang_frames + 1, (i + 1) * p.n_hang_frames]

    # Occlusion: wings are hidden (behind the body, edge-on) far more often than the y-frame.
    rate = np.where(np.arange(M) < 3, p.occlusion / 3, p.occlusion)
    mean_gap = max(2.0, 0.2 * p.fps / p.wingbeat_hz)  # a fifth of a wingbeat
    noise = rng["noise"]
    cams: tuple[PinholeCamera, ...] = ()
    wand = axes = plumb = None
    outliers: list[dict] = []
    if p.is_2d:
        cams = build_cameras(p.cameras, np.asarray(p.volume_centre), p.distortion_k1)
        C = len(cams)
        clean = project(cams, xyz, p.origin)
        missing = gap_mask(rng["occlusion"], p.n_frames, np.repeat(rate, C), mean_gap)
        clean[missing.reshape(p.n_frames, M, C)] = np.nan
        tracks = PointFile(xyz, clean, add_noise(clean, p.noise_px, noise))

        def observe(pts: np.ndarray) -> PointFile:
            c = project(cams, pts, p.origin)
            return PointFile(pts, c, add_noise(c, p.noise_px, noise))

        anatomy, com = observe(anat_xyz), observe(com_xyz)
        axes = observe(np.repeat(axis_points()[None], p.n_axis_frames, axis=0))
        plumb = observe(plumb_points(np.asarray(p.volume_centre))[None])
        if p.calibration == "wand":
            wand, outliers = _wand(p, cams, rng["wand"], noise)
    else:
        missing = gap_mask(rng["occlusion"], p.n_frames, rate, mean_gap)
        clean = np.where(missing[..., None], np.nan, xyz)
        tracks = PointFile(xyz, clean, add_noise(clean, p.noise_mm, noise))
        anatomy = PointFile(anat_xyz, anat_xyz.copy(), add_noise(anat_xyz, p.noise_mm, noise))
        com = PointFile(com_xyz, com_xyz.copy(), add_noise(com_xyz, p.noise_mm, noise))

    return SynthTrial(
        preset=p,
        seed=seed,
        name=f"synth-{p.name}-seed{seed}",
        time_s=t,
        frames=p.first_frame + k,
        marker_names=names,
        wing_points=wing_points,
        body=body,
        wings=wings,
        cameras=cams,
        tracks=tracks,
        anatomy=anatomy,
        com=com,
        wand=wand,
        wand_outliers=outliers,
        axes=axes,
        plumb=plumb,
        anatomy_pose={"R_LB": anat_R, "com": anat_com},
        hangs=hangs,
        params={**body.params, "wing_phase0_rad": float(phase0)},
    )


def _wand(
    p: Preset, cams: tuple[PinholeCamera, ...], rng: np.random.Generator, noise: np.random.Generator
) -> tuple[PointFile, list[dict]]:
    """The wand file: sparse visibility, noise, and ``wand_outlier_frames`` gross errors."""
    ends = wand_ends(p, rng)
    clean = project(cams, ends, p.origin)
    clean[~wand_visibility(cams, len(ends), rng)] = np.nan
    data = add_noise(clean, p.noise_px, noise)
    seen = np.isfinite(clean).all(axis=-1)  # (N, 2, C)
    both = (seen[:, 0] & seen[:, 1]).sum(axis=1) >= 2
    outliers = []
    if p.wand_outlier_frames:
        # Only frames that calibrate (both ends in 2+ cameras) can hurt: displace there.
        for row in rng.choice(np.flatnonzero(both), p.wand_outlier_frames, replace=False):
            end = int(rng.integers(2))
            cam = int(rng.choice(np.flatnonzero(seen[row, end])))
            ang, mag = rng.uniform(0, 2 * np.pi), rng.uniform(25.0, 60.0)
            offset = mag * np.array([np.cos(ang), np.sin(ang)])
            data[row, end, cam] += offset
            outliers.append(
                {
                    "frame": int(row) + 1,
                    "end": end + 1,
                    "camera": cam + 1,
                    "offset_px": offset.tolist(),
                }
            )
    return PointFile(ends, clean, data), outliers
