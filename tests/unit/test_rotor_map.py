"""The rotor output map against an absolute reference: PX4's documented THR_MDL_FAC curve.

PX4 (parameter THR_MDL_FAC): "thrust = (1 - factor) * PWM + factor * PWM^2", the output
normalised to 0..1. The expected values below are worked out by hand from that sentence,
not computed by the code under test: the simulator and the estimator share one map, so a
test of one against the other could not find a bug in it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core import rotor_map
from companion.core.estimation.inputs import MotorMap, motor_commands_batch

# (factor, normalised output, relative thrust by hand)
PX4_CURVE = [
    (0.0, 0.3, 0.3),  # 0.7 * 0 ... linear: thrust = output
    (0.25, 0.5, 0.4375),  # 0.75 * 0.5 + 0.25 * 0.25
    (0.5, 0.4, 0.28),  # 0.5 * 0.4 + 0.5 * 0.16
    (0.7, 0.9, 0.837),  # 0.3 * 0.9 + 0.7 * 0.81
    (1.0, 0.6, 0.36),  # 0 + 1.0 * 0.36: rotor speed linear in the output
    (0.3, 1.0, 1.0),  # full output is full thrust for every factor
]


@pytest.mark.parametrize(("fac", "u", "rel"), PX4_CURVE)
def test_relative_thrust_is_px4s_curve(fac: float, u: float, rel: float) -> None:
    # GIVEN a vehicle with PX4's thrust-model factor WHEN it maps an output THEN thrust follows PX4's curve
    v = dataclasses.replace(load_vehicle("hummingbird"), thrust_model_factor=fac)
    assert rotor_map.rel_thrust(u, fac) == pytest.approx(rel, abs=1e-12)
    assert v.thrust_n_from_norm(u) == pytest.approx(rel * v.thrust_max_n, rel=1e-12)
    omega = v.omega_from_output(u)
    assert omega >= v.omega_min_rad_s
    if v.omega_max_rad_s * math.sqrt(rel) > v.omega_min_rad_s:  # above idle: thrust k_f Omega^2 is the curve's
        assert v.k_f * omega**2 == pytest.approx(rel * v.thrust_max_per_rotor_n, rel=1e-12)
    # the estimators' streaming and batch input models and the simulator's reported outputs
    outs = (u,) * v.n_rotors
    cmd = MotorMap(v).commands(outs)
    assert cmd == (omega,) * v.n_rotors
    assert rotor_map.omegas_from_outputs((u, 0.0, -1.0, 2.0), fac, v.omega_min_rad_s, v.omega_max_rad_s) == (
        omega, 0.0, 0.0, v.omega_max_rad_s)
    np.testing.assert_allclose(motor_commands_batch(v, np.array([outs])), [[omega] * v.n_rotors], rtol=1e-15)
    assert v.output_from_omega(v.omega_max_rad_s * math.sqrt(rel)) == pytest.approx(u, abs=1e-12)
    assert v.thrust_norm_from_n(rel * v.thrust_max_n) == pytest.approx(u, abs=1e-12)


def test_stopped_saturated_and_idle() -> None:
    v = load_vehicle("paper-quad")
    f, lo, hi = v.thrust_model_factor, v.omega_min_rad_s, v.omega_max_rad_s
    assert rotor_map.omega_from_output(0.0, f, lo, hi) == 0.0  # a disarmed autopilot's 0: stopped
    assert rotor_map.omega_from_output(-1.0, f, lo, hi) == 0.0
    assert rotor_map.omega_from_output(math.nan, f, lo, hi) == 0.0
    assert rotor_map.omega_from_output(1e-6, f, lo, hi) == lo  # any positive output spins at idle at least
    assert rotor_map.omega_from_output(1.5, f, lo, hi) == hi  # saturates
    assert rotor_map.output_from_rel_thrust(2.0, 0.3) == pytest.approx(1.0, abs=1e-12)  # clipped
    assert rotor_map.output_from_rel_thrust(-1.0, 0.3) == 0.0


def test_hover_output_holds_the_weight() -> None:
    for name in ("paper-quad", "hummingbird", "hexa-x", "x500-3kg"):
        v = load_vehicle(name)
        u = v.hover_thrust_norm
        fac = v.thrust_model_factor
        # the hover output solves PX4's curve for the weight
        assert (1.0 - fac) * u + fac * u * u == pytest.approx(v.weight_n / v.thrust_max_n, rel=1e-12)
