"""Rigid flapping wings: stroke-plane frames, wing angles and marker positions in the body.

Per conventions.md, for a left wing (right wings are built the same way in the mirrored
body frame and then reflected y → −y):

    R_BS = [x_S y_S z_S],  z_S = Rz(γ)(sin β, 0, cos β),  x_S = Rz(γ)(0, 1, 0),  y_S = z_S × x_S
    R_SW = Rz(φw) · Ry'(θw) · Rx(−ψw)            (pitching-axis frame W in S)
    R_BW1 = R_BS · R_SW · Rz(−η)                   (first wing frame: x = span, y = chord)

since the pitching axis is the span turned by η toward the trailing edge (x_W = cos η x +
sin η y, i.e. W = W1 · Rz(η)). Markers are fixed in W1: the leading edge on the span line
through the hinge, each chord along +y (toward the trailing edge), so the conventions'
reconstruction (SVD lines, z = span × chord) returns W1 exactly.

Shapes: F frames, K markers of one wing. Angles rad, lengths mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..euler import wing_angles_to_matrix, zyx_to_matrix
from ..strokeplane import fit_stroke_plane
from ..wings import unwrap, wing_angles
from .presets import Preset, WingPair

__all__ = [
    "MIRROR",
    "STATIONS",
    "WINGS",
    "WingMotion",
    "spec_stroke_planes",
    "stroke_frame",
    "wing_local_markers",
    "wing_motion",
]

WINGS = ("LF", "RF", "LH", "RH")
PAIRS = {"fore": ("LF", "RF"), "hind": ("LH", "RH")}
STATIONS = ("inner", "mid", "outer")
ROLES = ("LE", "C", "TE")
MIRROR = np.diag([1.0, -1.0, 1.0])  # reflection through the body x–z plane
_STATION_SPAN = (0.25, 0.5, 0.75)  # fractions of the span (thesis §4.1.2)
# Large-arena beads (thesis §4.1.2): ~6 mm out and 3 mm back along the chord; ~1 cm out.
_TWO_MARKERS = ((6.0, 3.0, 0.0), (10.0, 0.0, 0.0))


def stroke_frame(gamma: float, beta: float) -> np.ndarray:
    """R_BS (3, 3), columns x_S, y_S, z_S in body coordinates; gamma, beta in rad."""
    Rz = Rotation.from_euler("z", gamma).as_matrix()
    z = Rz @ np.array([np.sin(beta), 0.0, np.cos(beta)])
    x = Rz @ np.array([0.0, 1.0, 0.0])
    return np.column_stack([x, np.cross(z, x), z])


def wing_local_markers(pair: WingPair, two_marker: bool) -> np.ndarray:
    """Marker coordinates in the first wing frame W1 (K, 3), mm, hinge at the origin.

    Nine-marker layout: stations inner, mid, outer, each LE, C, TE (K = 9, that order).
    Two-marker layout: inner, outer (K = 2).
    """
    if two_marker:
        return np.array(_TWO_MARKERS)
    pts = []
    for frac, chord in zip(_STATION_SPAN, pair.chords, strict=True):
        r = frac * pair.span
        pts += [(r, 0.0, 0.0), (r, chord / 2, 0.0), (r, chord, 0.0)]
    return np.array(pts)


@dataclass(frozen=True)
class WingMotion:
    """One wing's truth. angles, rates: (F, 3) as (stroke, deviation, pitch), rad and rad/s;
    R_BW1: (F, 3, 3) first wing frame in the real body frame (for a right wing, its columns
    are the reflected mirrored-frame axes); markers: (F, K, 3) body coordinates, mm;
    hinge: (3,) real body coordinates."""

    name: str
    angles: np.ndarray
    rates: np.ndarray
    R_BW1: np.ndarray
    markers: np.ndarray
    hinge: np.ndarray


def _angles(
    pair: WingPair, t: np.ndarray, f: float, phase0: float, dev_amp: float, pitch_shift: float
) -> tuple[np.ndarray, np.ndarray]:
    """(stroke, deviation, pitch) and their rates (F, 3) for one wing, rad and rad/s."""
    w = 2 * np.pi * f
    arg = w * t + phase0 + np.radians(pair.phase_deg)
    amp, mean = np.radians(pair.stroke_amp_deg), np.radians(pair.stroke_mean_deg)
    stroke, d_stroke = mean + amp * np.cos(arg), -amp * w * np.sin(arg)
    dev, d_dev = dev_amp * np.sin(2 * arg), 2 * dev_amp * w * np.cos(2 * arg)
    # Downstroke (stroke decreasing, sin(arg) > 0) → pitch_down; upstroke → pitch_up.
    lo, hi = np.radians(pair.pitch_down_deg), np.radians(pair.pitch_up_deg)
    k = pair.pitch_sharpness
    mid, half = (lo + hi) / 2 + pitch_shift, (hi - lo) / 2 / np.tanh(k)
    th = np.tanh(k * np.sin(arg))
    pitch = mid - half * th
    d_pitch = -half * (1 - th**2) * k * np.cos(arg) * w
    return np.stack([stroke, dev, pitch], axis=-1), np.stack([d_stroke, d_dev, d_pitch], axis=-1)


def wing_motion(p: Preset, t: np.ndarray, phase0: float) -> dict[str, WingMotion]:
    """The four wings at times t (F,), s; phase0: the fore wings' stroke phase at t = 0, rad.

    Left and right wings of a pair flap symmetrically except for the mean pitch, which
    differs by ``pitch_asymmetry_deg`` (left minus right).
    """
    out = {}
    asym = np.radians(p.pitch_asymmetry_deg)
    for name in WINGS:
        pair = p.fore if name[1] == "F" else p.hind
        left = name[0] == "L"
        hinge_left = np.array(p.body.hinge_fore if name[1] == "F" else p.body.hinge_hind)
        angles, rates = _angles(
            pair,
            t,
            p.wingbeat_hz,
            phase0,
            np.radians(p.deviation_deg),
            asym / 2 if left else -asym / 2,
        )
        R_SW = wing_angles_to_matrix(angles[:, 0], angles[:, 1], angles[:, 2])
        R_BS = stroke_frame(np.radians(pair.gamma_deg), np.radians(pair.beta_deg))
        eta = Rotation.from_euler("z", -np.radians(pair.eta_deg)).as_matrix()
        R_BW1 = R_BS @ R_SW @ eta  # (F, 3, 3), mirrored frame for a right wing
        local = wing_local_markers(pair, two_marker=not p.is_2d)
        markers = hinge_left + np.einsum("fij,kj->fki", R_BW1, local)
        if not left:  # build mirrored, then reflect into the real body frame
            markers = markers @ MIRROR
            R_BW1 = MIRROR @ R_BW1
        out[name] = WingMotion(
            name, angles, rates, R_BW1, markers, hinge_left if left else MIRROR @ hinge_left
        )
    return out


def _rate_matrix(angles: np.ndarray) -> np.ndarray:
    """M (F, 3, 3) with ṘRᵀ = [M · (φ̇w, θ̇w, ψ̇w)]× for R = Rz(φw) · Ry'(θw) · Rx(−ψw).

    The columns are the axes the three angles turn about, in the outer frame: z, then
    −Rz(φw) y (Ry' turns the other way to scipy's Ry), then −Rz(φw) Ry'(θw) x (the pitch
    enters as Rx(−ψw)).
    """
    zero = np.zeros(len(angles))
    Rz = zyx_to_matrix(angles[:, 0], zero, zero)
    Rzy = zyx_to_matrix(angles[:, 0], angles[:, 1], zero)
    ez = np.broadcast_to([0.0, 0.0, 1.0], (len(angles), 3))
    return np.stack([ez, -Rz[:, :, 1], -Rzy[:, :, 0]], axis=-1)


def spec_stroke_planes(
    wings: dict[str, WingMotion], p: Preset
) -> tuple[dict[str, tuple[float, float, float]], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """The stroke planes as conventions.md defines them, and the wing angles against them.

    The generator flaps each wing about its preset plane (γ, β, η); conventions.md defines
    a pair's plane as the (γ, β, η) minimising Σ θw² over both wings' frames, which with a
    deviation differs from the preset's by up to ~1°. A pipeline given perfect data
    returns that minimum, so the truth tables hold it too: planes (γ, β, η) in rad per
    pair, and per wing (angles, rates), (F, 3) each, rad and rad/s, against its pair's
    plane, the rates exact (from the generator's analytic rates, not differentiated).

    With R_SW' = R_BS'ᵀ · R_BS · R_SW · Rz(η' − η) the spatial angular velocity is turned
    by the constant R_BS'ᵀ R_BS, so the new rates solve M(a') ȧ' = R_BS'ᵀ R_BS M(a) ȧ.
    """
    planes, angles = {}, {}
    for pair, members in PAIRS.items():
        wp = p.fore if pair == "fore" else p.hind
        # left-wing coordinates: a right wing's frames were built mirrored, then reflected
        left = {w: wings[w].R_BW1 if w[0] == "L" else MIRROR @ wings[w].R_BW1 for w in members}
        fit = fit_stroke_plane(np.concatenate(list(left.values())))
        g, b, e = fit.gamma, fit.beta, fit.eta
        planes[pair] = (g, b, e)
        preset_plane = stroke_frame(np.radians(wp.gamma_deg), np.radians(wp.beta_deg))
        turn = stroke_frame(g, b).T @ preset_plane
        for w in members:
            a_new = unwrap(wing_angles(left[w], g, b, e))
            omega = np.einsum("ij,fjk,fk->fi", turn, _rate_matrix(wings[w].angles), wings[w].rates)
            rates = np.linalg.solve(_rate_matrix(a_new), omega[..., None])[..., 0]
            angles[w] = (a_new, rates)
    return planes, angles
