"""The simulator's physics against closed-form answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.signal import lsim

from companion.core.frames import G_M_S2, euler_to_quat, quat_to_euler, quat_to_rot
from sim.autopilot import FlightMode, OffboardSetpoint, SetpointKind
from sim.kernel.layout import X_W
from sim.materials import material
from sim.simulator import Simulator
from tests.simtools import motors_off, point_mass, scenario, vehicle


def test_free_fall_is_exact() -> None:
    # GIVEN a vehicle high above the ground with its motors stopped and no drag
    sim = Simulator(scenario(initial={"pos_ned_m": [0.0, 0.0, -100.0]}), vehicle=vehicle(drag_lin_b=np.zeros(3)))
    motors_off(sim)
    z0 = sim.pos_ned[2]
    # WHEN it falls for 2 s
    sim.run(2.0)
    # THEN z(t) = z0 + g t^2 / 2 and v = g t (leapfrog is exact for constant acceleration)
    t = sim.t_s
    np.testing.assert_allclose(sim.pos_ned[2], z0 + 0.5 * G_M_S2 * t * t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sim.vel_ned, [0.0, 0.0, G_M_S2 * t], atol=1e-9)


@pytest.mark.parametrize("name", ["paper-quad", "hummingbird", "hexa-x"])
def test_hover_equilibrium_total_thrust_is_weight(name: str) -> None:
    v = vehicle(name)
    sim = Simulator(scenario(vehicle=name), vehicle=v)
    sim.run(3.0)
    omega = sim.rotor_speeds
    thrust = v.k_f * float(np.sum(omega**2))
    assert thrust == pytest.approx(v.weight_n, rel=1e-6)
    np.testing.assert_allclose(sim.pos_ned, [0.0, 0.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(sim.vel_ned, 0.0, atol=1e-6)


def _offboard_attitude(sim: Simulator, roll_deg: float, pitch_deg: float, thrust_n: float) -> None:
    q = euler_to_quat(math.radians(roll_deg), math.radians(pitch_deg), 0.0)

    def feed(s: Simulator) -> None:
        s.autopilot.set_offboard(OffboardSetpoint(kind=SetpointKind.ATTITUDE, t_s=s.t_s, q_ned_b=q,
                                                  thrust_n=thrust_n))

    sim.pre_step_hooks.append(feed)
    for _ in range(1100):  # a 1.1 s stream first, as PX4 requires
        sim.step()
    assert sim.autopilot.set_mode(FlightMode.OFFBOARD, sim.t_s, sim.est).name == "ACCEPTED"


def test_attitude_step_is_critically_damped() -> None:
    # GIVEN the paper's attitude gains c = 256, K_w = 32 (omega_n = 16 rad/s, zeta = 1), ideal motors
    sim = Simulator(scenario(physics={"motor_lag": False}))
    w = sim.vehicle.weight_n
    q_level = euler_to_quat(0.0, 0.0, 0.0)
    sp = {"q": q_level}

    def feed(s: Simulator) -> None:
        s.autopilot.set_offboard(OffboardSetpoint(kind=SetpointKind.ATTITUDE, t_s=s.t_s, q_ned_b=sp["q"],
                                                  thrust_n=w))

    sim.pre_step_hooks.append(feed)
    for _ in range(1100):
        sim.step()
    assert sim.autopilot.set_mode(FlightMode.OFFBOARD, sim.t_s, sim.est).name == "ACCEPTED"
    # WHEN the setpoint steps to 5 degrees of roll
    step = math.radians(5.0)
    sp["q"] = euler_to_quat(step, 0.0, 0.0)
    t0 = sim.t_s
    rolls, ts = [], []
    for _ in range(600):
        sim.step()
        rolls.append(quat_to_euler(sim.q_ned_b)[0])
        ts.append(sim.t_s - t0)
    # THEN roll follows phi_d (1 - (1 + w t) e^{-w t}), w = 16 rad/s, without overshoot
    t = np.array(ts)
    expected = step * (1.0 - (1.0 + 16.0 * t) * np.exp(-16.0 * t))
    np.testing.assert_allclose(np.array(rolls), expected, atol=0.02 * step)
    assert max(rolls) <= step * 1.005


@pytest.mark.parametrize(("axis", "omega_n"), [(0, 1.5), (2, 2.25)])
def test_position_step_is_critically_damped(axis: int, omega_n: float) -> None:
    # GIVEN Table II gains: K_p = w^2, K_d = 2 w (x: w = 1.5, z: w = 2.25)
    sim = Simulator(scenario(physics={"motor_lag": False}), vehicle=vehicle(drag_lin_b=np.zeros(3)))
    target = np.array([0.0, 0.0, -1.0])
    target[axis] += 1.0 if axis == 0 else -0.5
    sp = OffboardSetpoint(kind=SetpointKind.POSITION, pos_ned=target, yaw_rad=0.0)

    def feed(s: Simulator) -> None:
        sp.t_s = s.t_s
        s.autopilot.set_offboard(sp)

    sim.pre_step_hooks.append(feed)
    sim.autopilot.offboard_stream_min_s = 0.0
    sim.step()
    assert sim.autopilot.set_mode(FlightMode.OFFBOARD, sim.t_s, sim.est).name == "ACCEPTED"
    t0 = sim.t_s
    xs, ts = [], []
    for _ in range(5000):
        sim.step()
        xs.append(sim.pos_ned[axis])
        ts.append(sim.t_s - t0)
    t = np.array(ts)
    start = -1.0 if axis == 2 else 0.0
    amp = target[axis] - start
    kp, kd = omega_n**2, 2.0 * omega_n
    if axis == 2:
        # thrust acts directly: X/X_d = K_p / (s^2 + K_d s + K_p), a double pole at -omega_n
        expected = start + amp * (1.0 - (1.0 + omega_n * t) * np.exp(-omega_n * t))
    else:
        # horizontal force needs tilt first: the attitude loop H = 256 / (s^2 + 32 s + 256) sits inside,
        # X/X_d = K_p H / (s^2 + K_d s H + K_p H)
        num = [kp * 256.0]
        den = np.polyadd(np.polymul([1.0, 0.0, 0.0], [1.0, 32.0, 256.0]), [kd * 256.0, kp * 256.0])
        _, y, _ = lsim((num, den), np.ones_like(t), t)
        expected = start + amp * y
    np.testing.assert_allclose(np.array(xs), expected, atol=0.02 * abs(amp))
    # critically damped: no overshoot beyond 1 %
    assert np.max((np.array(xs) - start) / amp) < 1.01


def hc_restitution_exact(alpha: float, v_in: float) -> float:
    """Hunt-Crossley with lambda = 1.5 alpha k: F(-v_out) = F(v_in), F(v) = v/l - ln(1 + l v)/l^2."""
    lam = 1.5 * alpha

    def F(v: float) -> float:
        return v / lam - math.log1p(lam * v) / lam**2

    target = F(v_in)
    v_out = brentq(lambda u: F(-u) - target, 1e-9, min(v_in, 0.999 / lam))
    return v_out / v_in


@pytest.mark.parametrize("mat", ["polycarbonate", "wood", "foam", "human"])
@pytest.mark.parametrize("v_in", [0.3, 1.0])
def test_point_mass_restitution_matches_hunt_crossley(mat: str, v_in: float) -> None:
    # GIVEN a point mass (one contact point at the CoM), no gravity, flying into a wall
    m = material(mat)
    sc = scenario(
        initial={"pos_ned_m": [0.95, 0.0, -1.0], "vel_ned_m_s": [v_in, 0.0, 0.0]},
        physics={"gravity": False, "motor_lag": False, "max_substeps": 2000},
        obstacles=[{"name": "wall", "type": "plane", "point_ned_m": [1.0, 0, 0], "normal_ned": [-1.0, 0, 0],
                    "material": mat}],
    )
    sim = Simulator(sc, vehicle=point_mass())
    motors_off(sim)
    # WHEN it bounces off
    n = 0
    while not sim.episodes and n < 20000:
        sim.step()
        sim.close_episodes(sim.t_s)
        n += 1
    # THEN e matches the exact Hunt-Crossley restitution within 1 %, and 1 - alpha v within 5 %
    e = -sim.vel_ned[0] / v_in
    assert e == pytest.approx(hc_restitution_exact(m.alpha_s_m, v_in), rel=0.01)
    if m.alpha_s_m * v_in <= 0.2:  # where the first-order form itself is within 5 % of the exact one
        assert e == pytest.approx(1.0 - m.alpha_s_m * v_in, rel=0.05)
    ep = sim.episodes[0]
    assert ep.impact_speed_m_s == pytest.approx(v_in, rel=0.01)
    # impulse = m (v_in + v_out)
    assert ep.impulse_n_s == pytest.approx(sim.vehicle.mass_kg * v_in * (1 + e), rel=0.02)


def test_elastic_bounces_gain_no_energy() -> None:
    # GIVEN a point mass dropped onto a lossless, frictionless floor (damping off)
    sc = scenario(initial={"pos_ned_m": [0.0, 0.0, -0.5]}, ground_material="elastic",
                  physics={"motor_lag": False, "max_substeps": 2000})
    sim = Simulator(sc, vehicle=point_mass())
    motors_off(sim)
    m = sim.vehicle.mass_kg

    def energy() -> float:
        return 0.5 * m * float(sim.vel_ned @ sim.vel_ned) - m * G_M_S2 * sim.pos_ned[2]

    e0 = energy()
    # WHEN it bounces for 5 s (about eight bounces)
    peaks = []
    for _ in range(5000):
        sim.step()
        if sim.pos_ned[2] < -0.01:  # in flight: no elastic energy stored
            peaks.append(energy())
    sim.close_episodes(sim.t_s + 1.0)
    assert len(sim.episodes) >= 6
    # THEN the mechanical energy never grows, and what a stiff contact's discretisation loses is < 0.1 %
    assert max(peaks) <= e0 * (1.0 + 1e-7)
    assert min(peaks) >= e0 * (1.0 - 1e-3)


def _tumble(rate_hz: float) -> tuple[float, float]:
    """Relative kinetic-energy and angular-momentum errors after 5 s of free tumbling at ``rate_hz``."""
    from companion.core.frames import quat_to_rot

    v = vehicle(drag_lin_b=np.zeros(3), inertia_kg_m2=np.diag([3e-3, 4e-3, 6e-3]))
    sim = Simulator(scenario(physics={"gravity": False, "rate_hz": rate_hz}), vehicle=v)
    motors_off(sim)
    sim.X[X_W : X_W + 3] = [2.0, 0.05, 0.3]  # near the intermediate axis: it tumbles
    inertia = v.inertia_kg_m2

    def ke() -> float:
        w = sim.omega_b
        return 0.5 * float(w @ inertia @ w)

    def h_ned() -> np.ndarray:
        return quat_to_rot(sim.q_ned_b) @ (inertia @ sim.omega_b)

    e0, h0 = ke(), h_ned()
    sim.run(5.0)
    return abs(ke() / e0 - 1.0), float(np.linalg.norm(h_ned() - h0) / np.linalg.norm(h0))


def test_free_rotation_conserves_energy_and_momentum_to_second_order() -> None:
    # GIVEN an asymmetric body tumbling freely (no gravity, drag or motors)
    e1, h1 = _tumble(1000.0)
    e2, h2 = _tumble(2000.0)
    # THEN energy and angular momentum hold to 2e-4 at 1 kHz, and the error is second order in dt
    assert e1 < 2e-4 and h1 < 2e-4
    assert 3.0 < e1 / e2 < 5.0


def _friction_setup(force_n: float):  # type: ignore[no-untyped-def]
    # a wide, low stance so the push slides rather than tips the vehicle
    feet = np.array([[0.3, 0.3, 0.02], [0.3, -0.3, 0.02], [-0.3, 0.3, 0.02], [-0.3, -0.3, 0.02]])
    v = vehicle(contact_points_b=feet, drag_lin_b=np.zeros(3))
    sc = scenario(initial={"state": "landed", "pos_ned_m": [0.0, 0.0, 0.0]},
                  applied=[{"t_start_s": 0.5, "t_end_s": 10.0, "force_ned_n": [force_n, 0.0, 0.0]}])
    return Simulator(sc, vehicle=v)


def test_static_friction_holds_below_mu_mg() -> None:
    mu = material("ground").mu
    sim = _friction_setup(0.5 * mu * 0.55 * G_M_S2)
    sim.run(2.0)
    assert abs(sim.pos_ned[0]) < 1e-4
    assert abs(sim.vel_ned[0]) < 1e-4


def test_kinetic_friction_decelerates_at_mu_g() -> None:
    mu = material("ground").mu
    m = 0.55
    f = 2.0 * mu * m * G_M_S2
    sim = _friction_setup(f)
    sim.run(1.0)
    v1 = sim.vel_ned[0]
    sim.run(0.5)
    accel = (sim.vel_ned[0] - v1) / 0.5
    assert accel == pytest.approx((f - mu * m * G_M_S2) / m, rel=0.05)


def test_landed_vehicle_rests_without_drift_or_jitter() -> None:
    sim = Simulator(scenario(initial={"state": "landed", "pos_ned_m": [2.0, -1.0, 0.0]}))
    p0 = sim.pos_ned
    sim.run(10.0)
    np.testing.assert_allclose(sim.pos_ned, p0, atol=1e-7)
    assert float(np.linalg.norm(sim.vel_ned)) < 1e-6
    # the ground holds the weight: f_ext = -m g e3
    f = sim.truth.data[-1, 14:17]
    np.testing.assert_allclose(f, [0.0, 0.0, -sim.vehicle.weight_n], atol=1e-6)


def test_touchdown_comes_to_rest_within_one_second() -> None:
    # GIVEN a vehicle dropped from 5 cm onto the ground
    sim = Simulator(scenario(initial={"pos_ned_m": [0.0, 0.0, -0.135]}))
    motors_off(sim)
    sim.run(1.5)
    assert float(np.linalg.norm(sim.vel_ned)) < 1e-3
    f = sim.truth.data[-1, 14:17]
    np.testing.assert_allclose(f, [0.0, 0.0, -sim.vehicle.weight_n], atol=0.01)


def test_box_obstacle_contact_has_the_face_normal() -> None:
    sc = scenario(
        initial={"pos_ned_m": [0.0, 0.0, -1.0], "vel_ned_m_s": [0.0, 0.6, 0.0]},
        physics={"gravity": False},
        obstacles=[{"name": "crate", "type": "box", "center_ned_m": [0.0, 1.0, -1.0], "size_m": [1.0, 1.0, 1.0],
                    "yaw_deg": 0.0, "material": "wood"}],
    )
    sim = Simulator(sc, vehicle=point_mass())
    motors_off(sim)
    sim.run(2.0)
    ep = sim.episodes[0]
    assert ep.obstacle == "crate"
    np.testing.assert_allclose(ep.surface_normal_ned, [0.0, -1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(ep.surface_point_ned[1], 0.5, atol=1e-3)
    assert ep.impact_speed_m_s == pytest.approx(0.6, rel=0.01)


def test_drag_acts_at_the_centre_of_pressure() -> None:
    # GIVEN a hovering vehicle whose drag acts 10 cm above its centre of mass, in a steady 4 m/s wind from north
    cp = np.array([0.0, 0.0, -0.1])
    sim = Simulator(scenario(duration_s=4.0, wind={"mean_ned_m_s": [-4.0, 0.0, 0.0]}), vehicle=vehicle(drag_cp_b=cp))
    # WHEN it has held its position for 3 s
    sim.run(3.0)
    # THEN the truth's external torque is the drag's about the centre of mass, cp x f_aero (body), and it is the
    # roll/pitch the wind's centre of pressure gives, no yaw
    assert sim.truth is not None
    d = sim.truth.data[: sim.truth.n]
    cols = sim.truth.columns
    last = d[-200:]
    f_ned = last[:, [cols.index(f"force_ext_ned_{a}") for a in "xyz"]].mean(axis=0)
    m_b = last[:, [cols.index(f"torque_ext_b_{a}") for a in "xyz"]].mean(axis=0)
    q = last[-1, [cols.index(c) for c in ("q_w", "q_x", "q_y", "q_z")]]
    f_b = quat_to_rot(q).T @ f_ned
    assert np.linalg.norm(f_ned) > 0.1  # the wind's drag (the vehicle is still: no modelled drag to remove)
    np.testing.assert_allclose(m_b, np.cross(cp, f_b), atol=2e-3 * np.linalg.norm(f_ned))
    assert abs(m_b[2]) < 1e-9
