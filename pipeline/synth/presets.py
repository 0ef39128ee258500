"""The synthetic trials' parameters: frozen dataclasses, one ``Preset`` per arena.

Lengths in mm, angles in degrees, times in s, pixels in px. Body coordinates follow
conventions.md (origin at the centre of mass, x to the head, y left, z dorsal); lab
coordinates have +z up, and for the small arena the origin is the centre of the filming volume.
Dimensions are the thesis's (Table 2.2); marker layouts its §4.1.2.
"""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "MOTIONS",
    "PRESETS",
    "BodyGeometry",
    "CameraSpec",
    "Preset",
    "WingPair",
    "apply_overrides",
]

Vec3 = tuple[float, float, float]
MOTIONS = ("cruise-turn", "immelmann")
ORIGINS = ("bottom-left", "top-left")
CALIBRATIONS = ("wand", "dlt")


def _yframe_template() -> tuple[Vec3, Vec3, Vec3]:
    """The y-frame's three markers in body coordinates (mm).

    Carbon rods of 8 and 10 mm forming the long edges of a 6-8-10 right triangle (thesis
    §4.1.2): point 1 is where the rods meet, glued ~2 mm above the back of the thorax; the
    8 mm rod runs back and up to point 2 (the right angle), the 6 mm edge from there to the
    right and up to point 3. Deliberately not aligned with the body axes, so that code
    confusing the y-frame's frame with B fails.
    """
    p1 = np.array([1.0, 0.3, 6.0])
    el = np.radians(20.0)
    u = np.array([-np.cos(el), 0.12, np.sin(el)])
    u /= np.linalg.norm(u)
    w = np.array([0.15, -1.0, 0.25])
    v = w - (w @ u) * u
    v /= np.linalg.norm(v)
    p2 = p1 + 8.0 * u
    p3 = p2 + 6.0 * v
    return tuple(tuple(float(x) for x in p) for p in (p1, p2, p3))  # type: ignore[return-value]


@dataclass(frozen=True)
class BodyGeometry:
    """Rigid body geometry in body coordinates, mm (the centre of mass is the origin).

    front_left / rear: the anatomical landmarks FL and R; FR is FL mirrored (y → −y). FL, FR
    and R share one z and R has y = 0, so that the conventions.md construction gives exactly
    x_B = (1, 0, 0), y_B = (0, 1, 0), z_B = (0, 0, 1).
    hinge_fore / hinge_hind: left wing hinges (the right ones are mirrored); near, but not at,
    the landmarks, as real joints are.
    thorax, abdomen, head: Table 2.2 (thorax length × width × height), for documentation.
    """

    front_left: Vec3 = (2.5, 1.8, 3.6)
    rear: Vec3 = (-3.0, 0.0, 3.6)
    hinge_fore: Vec3 = (2.8, 2.2, 3.3)
    hinge_hind: Vec3 = (-2.6, 2.4, 3.1)
    yframe: tuple[Vec3, Vec3, Vec3] = field(default_factory=_yframe_template)
    thorax: Vec3 = (11.0, 5.0, 8.0)
    abdomen: float = 23.0
    head: float = 5.5

    @property
    def front_right(self) -> Vec3:
        x, y, z = self.front_left
        return (x, -y, z)


@dataclass(frozen=True)
class WingPair:
    """Geometry and kinematics shared by the left and right wing of one pair.

    Geometry (mm): span from the hinge; chord at the inner, mid, outer stations
    (1/4, 1/2, 3/4 span), the tapering of Table 2.2's maximum chord.
    Stroke plane and pitching axis (deg): gamma, beta, eta as conventions.md defines them.
    Kinematics (deg): stroke φw = stroke_mean + stroke_amp·cos(2πft + phase); deviation
    θw = deviation_amp·sin(2(2πft + phase)) with the amplitude from the preset's
    ``deviation_deg``; pitch ψw from ``pitch_down`` (downstroke) to ``pitch_up`` (upstroke)
    through a tanh of sharpness ``pitch_sharpness`` (larger = quicker wing rotation).
    phase_deg: phase of this pair; the hind pair leads the fore pair by its difference.
    """

    span: float
    chords: Vec3
    gamma_deg: float
    beta_deg: float
    eta_deg: float
    stroke_amp_deg: float
    stroke_mean_deg: float
    pitch_down_deg: float
    pitch_up_deg: float
    pitch_sharpness: float
    phase_deg: float


FORE = WingPair(
    span=32.0,
    chords=(6.8, 8.0, 7.2),
    gamma_deg=-8.0,
    beta_deg=52.0,
    eta_deg=4.0,
    stroke_amp_deg=38.0,
    stroke_mean_deg=4.0,
    pitch_down_deg=30.0,
    pitch_up_deg=140.0,
    pitch_sharpness=2.5,
    phase_deg=0.0,
)
HIND = WingPair(
    span=33.0,
    chords=(11.25, 9.6, 8.1),
    gamma_deg=12.0,
    beta_deg=46.0,
    eta_deg=-3.0,
    stroke_amp_deg=36.0,
    stroke_mean_deg=2.0,
    pitch_down_deg=32.0,
    pitch_up_deg=135.0,
    pitch_sharpness=2.5,
    phase_deg=75.0,  # the hind wings lead the fore wings by 75°
)


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera aimed at the volume: where it stands and what it sees.

    azimuth_deg / elevation_deg / distance: position relative to the volume centre (lab
    frame, mm); aim: the point it looks at, relative to the centre; roll_deg: turn of the
    image about the optical axis. focal_px, principal_px (cx, cy): the intrinsics in the
    top-left pixel convention; image_size: (width, height).
    """

    name: str
    azimuth_deg: float
    elevation_deg: float
    distance: float
    focal_px: float
    principal_px: tuple[float, float]
    aim: Vec3 = (0.0, 0.0, 0.0)
    roll_deg: float = 0.0
    image_size: tuple[int, int] = (1024, 1024)


SMALL_CAMERAS = (
    # Two views roughly along lab +x and +y, the third between them and raised to look down
    # (thesis §4.1.1); outside a 1 m acrylic cylinder, so 0.6-0.7 m from the volume centre.
    CameraSpec("cam1", 183.0, 5.0, 620.0, 3150.0, (517.6, 508.2), (2.0, -1.5, 1.0), 0.8),
    CameraSpec("cam2", 266.0, 7.0, 600.0, 3050.0, (506.9, 516.3), (-1.0, 2.0, -2.0), -1.1),
    CameraSpec("cam3", 227.0, 55.0, 680.0, 3300.0, (514.8, 503.4), (1.0, 1.0, 0.0), 1.5),
)


@dataclass(frozen=True)
class Preset:
    """Everything a synthetic trial is made from. Overridable fields: see ``apply_overrides``.

    arena: "small" (2D tracks from ``cameras``, 9 markers per wing) or "large" (3D
    motion-capture tracks, 2 markers per wing, no cameras).
    n_frames: flight frames; time of row k is k / fps.
    noise_px / noise_mm: Gaussian σ per coordinate of the 2D (px) or 3D (mm) points.
    occlusion: fraction of frames a wing marker misses per camera (body markers a third).
    deviation_deg: wing deviation amplitude (0: the pitching axis stays in the stroke plane).
    motion: "cruise-turn" or "immelmann" (see body.py).
    pitch_asymmetry_deg: left − right mean wing pitch (both half-strokes), deg; with
    pitch_asymmetry_spread_deg > 0 it is instead drawn per trial (per seed), uniform in
    ± that. roll_rate_per_asymmetry: the body rolls at this × the asymmetry (rad/s per deg),
    a constant rate added to the roll angle (so ω_x gains it exactly when the yaw is
    steady: ω_x = roll rate − yaw rate · sin pitch), as a lab would model Fig. 5.6.
    origin: the trial's pixel origin. distortion_k1: radial k1 of every camera (OpenCV model).
    calibration: "wand" (wand + axes + plumb line files) or "dlt" (the true coefficients).
    speed: flight speed (mm/s); max_path: the path is shortened to at most this (mm) by
    slowing down, so long trials stay in a small volume (None: no limit).
    volume_centre: the lab point the flight is centred on; wand_half: half-size of the cube
    the wand is waved through (mm).
    yaw_turn_deg, pitch_deg, bank_deg: the manoeuvre; body_pitch_osc_deg, body_heave:
    wingbeat-frequency oscillation of pitch (deg) and height (mm).
    n_anatomy_frames, n_axis_frames, n_hang_frames: frames of the still anatomy scene, of
    the axis points and of each hang. A lab digitises a still scene over many frames
    (DLTdv tracks a still point at no cost); the landmarks FL–FR are only ~3.6 mm apart, so
    the body axes need that averaging. Noise here is independent per frame, which is
    optimistic for real still points, whose centroid error partly repeats.
    """

    name: str
    arena: str
    fps: float
    n_frames: int
    first_frame: int = 1
    wingbeat_hz: float = 35.0
    noise_px: float = 0.4
    noise_mm: float = 0.0
    occlusion: float = 0.15
    deviation_deg: float = 3.0
    motion: str = "cruise-turn"
    origin: str = "bottom-left"
    pitch_asymmetry_deg: float = 0.0
    pitch_asymmetry_spread_deg: float = 0.0
    roll_rate_per_asymmetry: float = 0.0
    distortion_k1: float = 0.0
    n_wand_frames: int = 300
    wand_outlier_frames: int = 0
    wand_length: float = 20.0
    calibration: str = "wand"
    speed: float = 500.0
    max_path: float | None = 80.0
    volume_centre: Vec3 = (0.0, 0.0, 0.0)
    wand_half: float = 55.0
    yaw_turn_deg: float = 60.0
    pitch_deg: float = 30.0
    bank_deg: float = 12.0
    body_pitch_osc_deg: float = 2.0
    body_heave: float = 0.3
    n_anatomy_frames: int = 100
    n_axis_frames: int = 10
    n_hang_frames: int = 20
    cameras: tuple[CameraSpec, ...] = SMALL_CAMERAS
    body: BodyGeometry = field(default_factory=BodyGeometry)
    fore: WingPair = FORE
    hind: WingPair = HIND

    @property
    def is_2d(self) -> bool:
        return self.arena == "small"

    @property
    def duration(self) -> float:
        """Time from the first to the last flight frame, s."""
        return max(self.n_frames - 1, 1) / self.fps


PRESETS: dict[str, Preset] = {
    "small-arena": Preset(name="small-arena", arena="small", fps=4000.0, n_frames=400),
    "large-arena": Preset(
        name="large-arena",
        arena="large",
        fps=200.0,
        n_frames=400,
        noise_px=0.0,
        # Typical of a motion-capture system over a ~1 m volume. The two-marker pitch rests
        # on the inner bead's 3 mm lever, so its per-frame error is ≈ 0.45 rad per mm of
        # noise: 2.6° here, 5° at 0.2 mm (see the README).
        noise_mm=0.1,
        occlusion=0.05,  # 18 motion-capture cameras rarely lose a bead
        n_wand_frames=0,
        speed=800.0,
        max_path=None,
        volume_centre=(0.0, 0.0, 1500.0),
        cameras=(),
    ),
}

#: Overrides that only make sense with cameras (2D tracks).
_ONLY_2D = (
    "noise_px",
    "origin",
    "distortion_k1",
    "n_wand_frames",
    "wand_outlier_frames",
    "wand_length",
    "calibration",
    "cameras",
)
_FIXED = ("name", "arena")


def apply_overrides(preset: Preset, overrides: dict[str, Any]) -> Preset:
    """The preset with ``overrides`` applied and every field checked.

    Any field of ``Preset`` but name and arena may be overridden; a value of None keeps the
    preset's. ``occlusion`` also takes a bool (True: the preset's rate, False: none). Fields
    that do not apply to the arena (``noise_px`` for the large arena, ``noise_mm`` for the
    small one) raise rather than being silently ignored.
    """
    names = [f.name for f in dataclasses.fields(Preset) if f.name not in _FIXED]
    kw: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in names:
            hint = difflib.get_close_matches(key, names, n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise TypeError(f"unknown synth override {key!r}{extra}; allowed: {', '.join(names)}")
        if value is None:
            continue
        if not preset.is_2d and key in _ONLY_2D:
            raise ValueError(f"override {key!r} does not apply to the {preset.name} preset (3D)")
        if preset.is_2d and key == "noise_mm":
            raise ValueError(f"override 'noise_mm' does not apply to {preset.name}; use noise_px")
        if key == "occlusion" and isinstance(value, bool):
            value = preset.occlusion if value else 0.0
        kw[key] = value
    out = dataclasses.replace(preset, **kw)
    _validate(out)
    return out


def _validate(p: Preset) -> None:
    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise ValueError(f"synth {key}: must be {what}, got {getattr(p, key)!r}")

    need(p.n_frames >= 2, "n_frames", "at least 2")
    need(p.fps > 0, "fps", "positive")
    need(p.wingbeat_hz > 0, "wingbeat_hz", "positive")
    need(p.noise_px >= 0, "noise_px", "≥ 0")
    need(p.noise_mm >= 0, "noise_mm", "≥ 0")
    need(0 <= p.occlusion <= 0.8, "occlusion", "a rate in [0, 0.8] or a bool")
    need(p.deviation_deg >= 0, "deviation_deg", "≥ 0")
    need(p.pitch_asymmetry_spread_deg >= 0, "pitch_asymmetry_spread_deg", "≥ 0")
    need(p.motion in MOTIONS, "motion", f"one of {MOTIONS}")
    need(p.origin in ORIGINS, "origin", f"one of {ORIGINS}")
    need(p.calibration in CALIBRATIONS, "calibration", f"one of {CALIBRATIONS}")
    need(p.n_wand_frames >= 0, "n_wand_frames", "≥ 0")
    need(
        0 <= p.wand_outlier_frames <= p.n_wand_frames // 10,
        "wand_outlier_frames",
        f"between 0 and a tenth of n_wand_frames ({p.n_wand_frames // 10})",
    )
    need(p.wand_length > 0, "wand_length", "positive")
    need(p.n_anatomy_frames >= 1, "n_anatomy_frames", "≥ 1")
    need(p.n_hang_frames >= 1, "n_hang_frames", "≥ 1")
    need(p.n_axis_frames >= 1, "n_axis_frames", "≥ 1")
    if p.is_2d:
        need(len(p.cameras) >= 2, "cameras", "at least two cameras")
        need(
            p.calibration == "dlt" or p.n_wand_frames >= 30,
            "n_wand_frames",
            "≥ 30 for a wand calibration",
        )
        if p.calibration == "dlt" and p.distortion_k1 != 0:
            raise ValueError(
                "synth calibration='dlt' cannot carry distortion (a DLT file has no distortion "
                f"model), got distortion_k1={p.distortion_k1}"
            )
