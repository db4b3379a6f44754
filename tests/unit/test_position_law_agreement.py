"""The position controller (5) is written twice: compiled in the simulated autopilot
(``sim.kernel.autopilot.position_control``) and in plain floats in the companion
(``companion.core.control.laws`` + the safety envelope). They must agree where they should:
with the same minimum thrust and tilt limit, the same force, attitude and thrust.

They differ on purpose only in their defaults: the autopilot's floor is
``sim.kernel.autopilot.POS_THRUST_MIN_FRAC`` (0.1 of the weight), the companion's
``EnvelopeParams.thrust_min_frac`` (0.15); the envelope's rate limits have no counterpart
in the autopilot (switched off here).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.control.envelope import Envelope, EnvelopeParams
from companion.core.control.laws import Reference, attitude_thrust_from_force, position_control
from companion.core.frames import G_M_S2, euler_to_quat
from sim.kernel import autopilot as autopilot_kernel

VEH = load_vehicle("paper-quad")
KP = (2.25, 2.25, 5.06)
KD = (3.0, 3.0, 4.5)
TILT_DEG = 35.0


def _kernel(ref: Reference, pos: tuple[float, float, float], vel: tuple[float, float, float],
            q: np.ndarray) -> tuple[np.ndarray, float]:
    q_d = np.zeros(4)
    thrust = autopilot_kernel.position_control(VEH.mass_kg, G_M_S2, np.array(KP), np.array(KD),
                                               math.radians(TILT_DEG), ref.yaw_rad, np.array(ref.pos_ned),
                                               np.array(ref.vel_ned), np.array(ref.acc_ned), np.array(pos),
                                               np.array(vel), q, q_d)
    return q_d, float(thrust)


def _same_quat(a: np.ndarray, b: tuple[float, ...]) -> None:
    a = np.asarray(a)
    bb = np.asarray(b)
    if float(a @ bb) < 0.0:
        bb = -bb
    np.testing.assert_allclose(a, bb, atol=1e-9)


def test_inside_the_limits_the_two_laws_are_one() -> None:
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(300):
        ref = Reference(tuple(rng.normal(0, 0.5, 3)), tuple(rng.normal(0, 0.3, 3)), tuple(rng.normal(0, 0.5, 3)),
                        float(rng.uniform(-math.pi, math.pi)))
        pos = tuple(rng.normal(0, 0.5, 3))
        vel = tuple(rng.normal(0, 0.3, 3))
        q = euler_to_quat(*rng.normal(0, 0.2, 2), float(rng.uniform(-math.pi, math.pi)))
        f = position_control(VEH.mass_kg, KP, KD, ref, pos, vel)
        up = -f[2]
        if up < 0.2 * VEH.weight_n or math.hypot(f[0], f[1]) > 0.9 * up * math.tan(math.radians(TILT_DEG)):
            continue  # a limit is active: the next test
        q_core, t_core = attitude_thrust_from_force(f, ref.yaw_rad, tuple(q))
        q_k, t_k = _kernel(ref, pos, vel, q)
        _same_quat(q_k, q_core)
        assert t_k == pytest.approx(t_core, rel=1e-12, abs=1e-12)
        checked += 1
    assert checked > 150


def test_with_the_same_limits_the_autopilot_and_the_envelope_clip_alike() -> None:
    # GIVEN the envelope with the autopilot's floor and tilt limit, and no rate limits
    env_p = EnvelopeParams(tilt_max_deg=TILT_DEG, thrust_min_frac=autopilot_kernel.POS_THRUST_MIN_FRAC,
                           thrust_max_frac=1.0, tilt_rate_max_deg_s=1e9, thrust_rate_max_frac_s=1e9)
    rng = np.random.default_rng(6)
    clipped = 0
    for k in range(300):
        # WHEN large position errors drive both laws into the tilt limit or the thrust floor
        ref = Reference(tuple(rng.normal(0, 3.0, 3)), yaw_rad=float(rng.uniform(-math.pi, math.pi)))
        pos = tuple(rng.normal(0, 3.0, 3))
        vel = tuple(rng.normal(0, 1.0, 3))
        q = euler_to_quat(*rng.normal(0, 0.2, 2), 0.0)
        f = position_control(VEH.mass_kg, KP, KD, ref, pos, vel)
        env = Envelope(VEH, env_p)
        sp = env.apply(float(k), f, ref.yaw_rad, tuple(q))
        q_k, t_k = _kernel(ref, pos, vel, q)
        # THEN the same attitude and, above the floor, the same thrust (the autopilot saturates at the vehicle's
        # maximum after the law, sim.autopilot)
        _same_quat(q_k, sp.q_ned_b)
        if t_k > env.tmin:
            assert sp.thrust_n == pytest.approx(min(t_k, VEH.thrust_max_n), rel=1e-9)
        clipped += bool(sp.clipped)
    assert clipped > 50


def test_the_floors_differ_as_documented() -> None:
    assert autopilot_kernel.POS_THRUST_MIN_FRAC == 0.1
    assert EnvelopeParams().thrust_min_frac == 0.15
