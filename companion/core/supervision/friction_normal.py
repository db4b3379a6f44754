"""The surface normal of one frictional impact, with a bound that covers the truth.

With Coulomb friction the collision impulse ``J = J_n n + J_t`` (``|J_t| <= mu J_n``) leaves the
surface normal ``n`` by up to the friction angle ``atan(mu)``: the measured impulse direction alone
only says that the normal lies within ``atan(mu_max)`` of it (the friction-cone bound). Which way
the tangential impulse points is not known in general: friction opposes the contact point's slip
*as it is during the impact*, and at an arm tip the normal impulse itself turns the body and can
reverse that slip (the collision matrix couples normal and tangential motion), so the friction
impulse may point either way (docs/THEORY.md, "Frictional impacts").

What the pre-impact velocity of the contact point, ``v_c = v + R (omega_b x r_b)``, does decide,
for every candidate normal ``n`` in the cone:

- the point approached the surface: ``-v_c . n > 0``;
- it does not go on into the surface, nor leave it faster than it came (restitution in [0, 1]):
  ``0 <= (v_c + K J) . n <= -v_c . n``, with the collision matrix
  ``K = I/m - [r]x I_ned^-1 [r]x`` (the contact point's velocity change per unit impulse).

The candidates that pass (each inequality with ``VELOCITY_MARGIN``) are the admissible normals.

The estimate, sticking vs sliding: if the contact point *sticks* (its tangential motion is stopped
by friction before the contact ends), the point leaves along the normal, so the normal is the
direction of the contact point's velocity after the impact, ``v_c + K J`` (rigid-body impulse
relation, both measured). That direction is taken when it is itself admissible (within the cone,
approached, restitution in [0, 1]); otherwise (sliding, or frictionless: the point leaves the
surface with a tangential speed friction did not stop) the impulse direction is. A frictionless
impact whose point leaves sideways has ``v_c + K J`` far outside the cone and keeps the impulse
direction, and so does an impact whose point approached along the impulse (a straight frictionless
hit whose point leaves sideways as the body turns: friction would have to tilt the impulse exactly
onto the approach). The stated uncertainty is the largest angle from the estimate to an admissible normal,
plus one grid step and a floor for the impulse's own noise. Without a velocity, the whole cone
about the impulse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from companion.core.frames import FloatArray, Quat, Vec3, quat_to_rot

MU_MAX_DEFAULT = 0.6  # the highest Coulomb coefficient expected against the bumpers (foam 0.6, wood 0.45)
NORMAL_NOISE_FLOOR_DEG = 1.0  # the impulse direction's own error (Fig. 7 realistic IMU: max 0.54 deg)
VELOCITY_MARGIN_M_S = 0.05  # error allowed in the pre-impact contact-point velocity (estimate, rotation)
VELOCITY_MARGIN_FRAC = 0.05  # ... plus this share of its magnitude
RESTITUTION_MAX = 1.0
SIGNIFICANT_SLIP_FRAC = 0.25
# of the velocity margin: an approach across the impulse below this is along it (the velocity's noise, twice)
APPROACH_SLIP_FRAC = 0.5
CONE_RINGS = 24  # candidate normals: rings over [0, atan(mu_max)] ...
CONE_AZIMUTHS = 48  # ... times azimuths


class FrictionRegime(Enum):
    NONE = "none"  # no friction allowed (friction_max = 0): the normal is the impulse direction
    UNKNOWN = "unknown"  # no usable contact-point velocity: the friction cone about the impulse
    BOUNDED = "bounded"  # the cone narrowed by the approach and the rebound; the normal is the impulse direction
    STICKING = "sticking"  # ... and the contact point's departure direction is admissible: the normal is that


@dataclass(frozen=True, slots=True)
class NormalEstimate:
    normal_ned: Vec3  # unit, out of the surface
    uncertainty_deg: float  # the true normal lies within this angle of normal_ned
    impulse_direction_ned: Vec3  # unit direction of the measured impulse (the frictionless estimate)
    friction_angle_deg: float  # angle between the impulse and normal_ned
    friction_angle_max_deg: float  # largest angle between the impulse and an admissible normal
    slip_speed_m_s: float  # pre-impact speed of the contact point across the impulse (nan without a velocity)
    regime: FrictionRegime
    departure_ned: Vec3 | None = None  # the contact point's velocity after the impact, v_c + K J (None: unknown)


def collision_matrix_ned(r_ned: FloatArray, mass_kg: float, inertia_inv_ned: FloatArray) -> FloatArray:
    """``K``: the contact point's velocity change per unit impulse at ``r_ned`` (from the centre of mass)."""
    rx = np.array([[0.0, -r_ned[2], r_ned[1]], [r_ned[2], 0.0, -r_ned[0]], [-r_ned[1], r_ned[0], 0.0]])
    return np.eye(3) / mass_kg - rx @ inertia_inv_ned @ rx


def _cone_grid(rings: int, azimuths: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Unit-cone sample: polar fraction (0..1 of the cone), cos and sin of the azimuth, per candidate."""
    frac = [0.0]
    az = [0.0]
    for k in range(1, rings + 1):
        for a in range(azimuths):
            frac.append(k / rings)
            az.append(2.0 * math.pi * a / azimuths)
    f = np.asarray(frac)
    return f, np.cos(np.asarray(az)), np.sin(np.asarray(az))


_GRID = _cone_grid(CONE_RINGS, CONE_AZIMUTHS)


def estimate_normal(impulse_ned: Vec3, contact_point_b: Vec3, q_ned_b: Quat, vel_ned: Vec3 | None,
                    omega_b: Vec3 | None, mass_kg: float, inertia_inv_b: FloatArray,
                    mu_max: float = MU_MAX_DEFAULT, noise_floor_deg: float = NORMAL_NOISE_FLOOR_DEG
                    ) -> NormalEstimate:
    """The normal of an impact with impulse ``impulse_ned`` (N s, into the body) at ``contact_point_b``.

    ``vel_ned``: the vehicle's pre-impact velocity; ``omega_b``: its pre-impact body rate (rad/s)."""
    if not (math.isfinite(mu_max) and mu_max >= 0.0):
        raise ValueError(f"estimate_normal: mu_max must be finite and >= 0, got {mu_max!r}")
    if not (math.isfinite(mass_kg) and mass_kg > 0.0):
        raise ValueError(f"estimate_normal: mass_kg must be finite and > 0, got {mass_kg!r}")
    J = np.asarray(impulse_ned, dtype=float)
    jn = float(np.linalg.norm(J))
    if not (jn > 0.0 and math.isfinite(jn)):
        raise ValueError("estimate_normal: the impulse must be finite and non-zero")
    jh = J / jn
    jh_t: Vec3 = (float(jh[0]), float(jh[1]), float(jh[2]))
    cone = math.atan(mu_max)
    if mu_max <= 0.0:
        return NormalEstimate(jh_t, noise_floor_deg, jh_t, 0.0, 0.0, math.nan, FrictionRegime.NONE)
    cone_deg = math.degrees(cone)
    if vel_ned is None or not all(math.isfinite(x) for x in vel_ned):
        return NormalEstimate(jh_t, cone_deg + noise_floor_deg, jh_t, 0.0, cone_deg, math.nan,
                              FrictionRegime.UNKNOWN)
    R = quat_to_rot(np.asarray(q_ned_b, dtype=float))
    rb = np.asarray(contact_point_b, dtype=float)
    w_b = np.zeros(3) if omega_b is None or not all(math.isfinite(x) for x in omega_b) \
        else np.asarray(omega_b, dtype=float)
    v_c = np.asarray(vel_ned, dtype=float) + R @ np.cross(w_b, rb)
    K = collision_matrix_ned(R @ rb, mass_kg, R @ np.asarray(inertia_inv_b, dtype=float) @ R.T)
    v_after = v_c + K @ J
    slip = float(np.linalg.norm(v_c - float(v_c @ jh) * jh))
    margin = VELOCITY_MARGIN_M_S + VELOCITY_MARGIN_FRAC * float(np.linalg.norm(v_c))
    # candidate normals: the cone about the impulse, in an orthonormal frame (jh, e1, e2)
    e1 = np.cross(jh, (1.0, 0.0, 0.0) if abs(jh[0]) < 0.9 else (0.0, 1.0, 0.0))
    e1 /= float(np.linalg.norm(e1))
    e2 = np.cross(jh, e1)
    frac, ca, sa = _GRID
    phi = frac * cone
    sp = np.sin(phi)
    n = np.outer(np.cos(phi), jh) + np.outer(sp * ca, e1) + np.outer(sp * sa, e2)
    approach = -(n @ v_c)
    rebound = n @ v_after
    ok = (approach > -margin) & (rebound >= -margin) & (rebound <= RESTITUTION_MAX * approach + margin)
    if not np.any(ok):
        # nothing is consistent (a bad velocity, or not one impact): the cone alone
        return NormalEstimate(jh_t, cone_deg + noise_floor_deg, jh_t, 0.0, cone_deg, slip, FrictionRegime.UNKNOWN)
    tilt_max = float(np.degrees(phi[ok]).max())
    step_deg = cone_deg / CONE_RINGS
    dep_t: Vec3 = (float(v_after[0]), float(v_after[1]), float(v_after[2]))
    stick = _sticking_normal(v_c, v_after, jh, cone, margin)
    if stick is None:
        return NormalEstimate(jh_t, min(cone_deg, tilt_max + step_deg) + noise_floor_deg, jh_t, 0.0, tilt_max, slip,
                              FrictionRegime.BOUNDED, dep_t)
    # sticking: the departure direction; the bound is the farthest admissible normal from it
    cos_far = float(np.min(n[ok] @ stick))
    far_deg = math.degrees(math.acos(max(-1.0, min(1.0, cos_far))))
    st_t: Vec3 = (float(stick[0]), float(stick[1]), float(stick[2]))
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(stick @ jh)))))
    return NormalEstimate(st_t, far_deg + step_deg + noise_floor_deg, jh_t, tilt, tilt_max, slip,
                          FrictionRegime.STICKING, dep_t)


def _sticking_normal(v_c: FloatArray, v_after: FloatArray, jh: FloatArray, cone_rad: float, margin: float
                     ) -> FloatArray | None:
    """The departure direction ``v_after`` as the normal, if it is admissible: leaving faster than the
    velocity's margin, within the cone about the impulse ``jh``, approached, restitution at most 1."""
    speed = float(np.linalg.norm(v_after))
    if not speed > margin:
        return None  # no rebound to speak of (a plastic impact): the departure says nothing
    d = v_after / speed
    if float(d @ jh) < math.cos(cone_rad):
        return None
    noise = SIGNIFICANT_SLIP_FRAC * margin
    if float(np.linalg.norm(v_after - float(v_after @ jh) * jh)) <= noise:
        return None  # the departure is along the impulse within the velocity's error: nothing to correct
    if float(np.linalg.norm(v_c - float(v_c @ jh) * jh)) <= APPROACH_SLIP_FRAC * margin:
        # the point approached along the impulse: a straight frictionless hit explains that; friction would
        # have to tilt the impulse exactly onto the approach (the departure across it is the body's turning)
        return None
    approach = -float(d @ v_c)
    # restitution at most 1 within the velocity's noise (a quarter of its margin), not the whole margin: a
    # frictionless impact whose point keeps its tangential speed (a hit near the centre of mass, oblique)
    # would read as a sticking one on a tilted plane that returned more speed than it received
    if not (approach > margin and speed <= RESTITUTION_MAX * approach + SIGNIFICANT_SLIP_FRAC * margin):
        return None
    return d
