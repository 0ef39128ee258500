"""Analytic body motion: Euler angles, centre of mass and their exact derivatives.

Every angle is a sum of closed-form terms of time, so rates and accelerations are exact:

    a(t) = a0 + A·ramp(s) + B·bump(s) + C·sin(2πf t + p),   s = t / T, T the trial's duration,
    ramp(s) = s − sin(2πs)/(2π)   (0 → 1 with zero slope at both ends)
    bump(s) = (1 − cos 2πs)/2     (0 → 1 → 0)

The manoeuvre (ramp, bump) spans the trial, whatever its length; the sine is the wingbeat
oscillation at f. ω and α follow from the Euler angles and their derivatives by thesis
eq. 4.13 (``euler.omega_from_euler``) and its time derivative: exact to rounding.

The centre of mass moves at constant speed along a flight direction given by the smooth
(oscillation-free) yaw and a climb angle, plus a wingbeat heave along lab z. Velocity and
acceleration are analytic; the position is the integral of the velocity by 40-point
Gauss–Legendre quadrature on [0, t] per frame, exact to rounding for these smooth integrands.

Motions
- "cruise-turn": forward flight, a yaw turn of ``yaw_turn_deg`` (sign random), banked into
  the turn by up to ``bank_deg``, pitch ~``pitch_deg`` (+4° mid-turn), level flight.
- "immelmann": a half loop with a half roll: pitch rises by 130° through +90°, the flight
  path climbing with it, while the body rolls 180° about its own x axis; it ends upright,
  heading back (continuous angles: pitch 160°, roll 180°, i.e. pitch 20°, yaw + 180°).

Shapes: F frames. Angles rad, lengths mm, time s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..euler import alpha_from_euler, omega_from_euler, zyx_to_matrix
from .presets import Preset

__all__ = ["BodyMotion", "Profile", "body_motion", "continuous_quaternions"]

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(40)


@dataclass(frozen=True)
class Profile:
    """a(t) = a0 + rate·t + ramp·ramp(t/T) + bump·bump(t/T) + osc·sin(w t + phase); rad (or
    mm), rate per s."""

    a0: float
    ramp: float = 0.0
    bump: float = 0.0
    osc: float = 0.0
    w: float = 0.0
    phase: float = 0.0
    rate: float = 0.0

    def smooth(self, t: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The manoeuvre part without the oscillation: value, d/dt, d²/dt² (each (...))."""
        s = np.asarray(t, dtype=float) / T
        c, si = np.cos(2 * np.pi * s), np.sin(2 * np.pi * s)
        v = self.a0 + self.ramp * (s - si / (2 * np.pi)) + self.bump * (1 - c) / 2
        v = v + self.rate * s * T
        d1 = (self.ramp * (1 - c) + self.bump * np.pi * si) / T + self.rate
        d2 = (self.ramp * 2 * np.pi * si + self.bump * 2 * np.pi**2 * c) / T**2
        return v, d1, d2

    def __call__(self, t: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value, first and second time derivative at times t (...)."""
        v, d1, d2 = self.smooth(t, T)
        arg = self.w * np.asarray(t, dtype=float) + self.phase
        return (
            v + self.osc * np.sin(arg),
            d1 + self.osc * self.w * np.cos(arg),
            d2 - self.osc * self.w**2 * np.sin(arg),
        )


@dataclass(frozen=True)
class BodyMotion:
    """Truth body state per frame.

    t (F,) s; euler (F, 3) (yaw φ, pitch θ, roll ψ) rad, continuous (the conventions'
    branch-tracked, unwrapped angles); euler_rate (F, 3) rad/s; euler_acc (F, 3) rad/s²;
    R_LB (F, 3, 3); quat (F, 4) scalar first, qw ≥ 0 at frame 0 and sign-continuous;
    omega, alpha (F, 3) body frame, rad/s and rad/s²; com, com_vel, com_acc (F, 3) lab, mm,
    mm/s, mm/s². params: the drawn parameters (for truth.json).
    """

    t: np.ndarray
    euler: np.ndarray
    euler_rate: np.ndarray
    euler_acc: np.ndarray
    R_LB: np.ndarray
    quat: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray
    com: np.ndarray
    com_vel: np.ndarray
    com_acc: np.ndarray
    params: dict


def continuous_quaternions(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (F, 4), scalar first, of rotations R (F, 3, 3).

    qw ≥ 0 at the first frame, then each sign chosen to stay on the previous quaternion's
    side (q and −q are the same rotation), as conventions.md reports them.
    """
    q = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
    flips = np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1.0, 1.0)
    q[1:] *= np.cumprod(flips)[:, None]
    return q * (1.0 if q[0, 0] >= 0 else -1.0)


def _profiles(p: Preset, rng: np.random.Generator) -> tuple[list[Profile], Profile, dict]:
    """Yaw, pitch, roll profiles and the climb-angle profile of the flight path."""
    w = 2 * np.pi * p.wingbeat_hz
    rad = np.radians
    yaw0 = rad(rng.uniform(-150.0, 150.0))  # on the natural branch at frame 0
    turn = rng.choice([-1.0, 1.0])
    osc_phase = rng.uniform(0, 2 * np.pi)
    pitch_osc = rad(p.body_pitch_osc_deg)
    roll_rate = p.roll_rate_per_asymmetry * p.pitch_asymmetry_deg  # rad/s (0 by default)
    if p.motion == "cruise-turn":
        yaw = Profile(yaw0, ramp=turn * rad(p.yaw_turn_deg))
        pitch = Profile(rad(p.pitch_deg), bump=rad(4.0), osc=pitch_osc, w=w, phase=osc_phase)
        # Banked into the turn: a left turn (yaw increasing) lowers the left wing, roll < 0.
        roll = Profile(
            0.0,
            bump=-turn * rad(p.bank_deg),
            osc=0.25 * pitch_osc,
            w=w,
            phase=osc_phase + 1.0,
            rate=roll_rate,
        )
        climb = Profile(0.0)
    else:  # immelmann
        loop = rad(130.0)
        yaw = Profile(yaw0, ramp=turn * rad(10.0))
        pitch = Profile(rad(p.pitch_deg), ramp=loop, osc=pitch_osc, w=w, phase=osc_phase)
        # The half roll of an Immelmann: the body rolls 180° about its own x axis while it
        # goes over the top, so it comes out upright, heading back.
        roll = Profile(
            0.0,
            ramp=turn * np.pi,
            bump=turn * rad(4.0),
            osc=0.25 * pitch_osc,
            w=w,
            phase=osc_phase + 1.0,
            rate=roll_rate,
        )
        climb = Profile(0.0, ramp=loop)  # the path turns up and over with the body
    params = {
        "yaw0_deg": float(np.degrees(yaw0)),
        "turn_sign": float(turn),
        "body_osc_phase_rad": float(osc_phase),
    }
    return [yaw, pitch, roll], climb, params


def _path_velocity(
    t: np.ndarray, T: float, speed: float, yaw: Profile, climb: Profile
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration (..., 3) of the smooth flight path at times t (...)."""
    chi, dchi, _ = yaw.smooth(t, T)
    gam, dgam, _ = climb.smooth(t, T)
    cc, sc, cg, sg = np.cos(chi), np.sin(chi), np.cos(gam), np.sin(gam)
    v = speed * np.stack([cg * cc, cg * sc, sg], axis=-1)
    a = speed * np.stack(
        [-sg * dgam * cc - cg * sc * dchi, -sg * dgam * sc + cg * cc * dchi, cg * dgam], axis=-1
    )
    return v, a


def body_motion(p: Preset, t: np.ndarray, rng: np.random.Generator) -> BodyMotion:
    """The body's truth state at times t (F,) s, for preset p (draws a few numbers from rng)."""
    T = p.duration
    (yaw, pitch, roll), climb, params = _profiles(p, rng)
    values = [f(t, T) for f in (yaw, pitch, roll)]  # each (value, d/dt, d²/dt²)
    e, de, dde = (np.stack([v[i] for v in values], axis=-1) for i in range(3))

    speed = p.speed if p.max_path is None else min(p.speed, p.max_path / T)
    vel, acc = _path_velocity(t, T, speed, yaw, climb)

    def path(times: np.ndarray) -> np.ndarray:
        # ∫0^t v: Gauss–Legendre nodes mapped onto [0, t_k] for every time at once, (F, n).
        tau = times[:, None] / 2 * (_GL_NODES + 1)
        v_nodes, _ = _path_velocity(tau, T, speed, yaw, climb)
        return times[:, None] / 2 * np.einsum("n,fnc->fc", _GL_WEIGHTS, v_nodes)

    # Centre the path on the volume (with a little jitter), so any heading stays in view.
    # The offset comes from the preset's frame times, not from t, so that the motion is
    # one function of time whatever times it is sampled at.
    frames_path = path(np.arange(p.n_frames) / p.fps)
    jitter = rng.uniform(-5.0, 5.0, 3)
    offset = np.asarray(p.volume_centre) + jitter
    offset -= (frames_path.min(axis=0) + frames_path.max(axis=0)) / 2

    heave_w, heave_phase = 2 * np.pi * p.wingbeat_hz, params["body_osc_phase_rad"] + 2.0
    arg = heave_w * t + heave_phase
    zhat = np.array([0.0, 0.0, 1.0])
    com = path(t) + offset + p.body_heave * np.sin(arg)[:, None] * zhat
    com_vel = vel + p.body_heave * heave_w * np.cos(arg)[:, None] * zhat
    com_acc = acc - p.body_heave * heave_w**2 * np.sin(arg)[:, None] * zhat

    R = zyx_to_matrix(e[:, 0], e[:, 1], e[:, 2])
    params.update(speed_mm_s=float(speed), path_offset_mm=jitter.tolist())
    return BodyMotion(
        t=t,
        euler=e,
        euler_rate=de,
        euler_acc=dde,
        R_LB=R,
        quat=continuous_quaternions(R),
        omega=omega_from_euler(e, de),
        alpha=alpha_from_euler(e, de, dde),
        com=com,
        com_vel=com_vel,
        com_acc=com_acc,
        params=params,
    )
