"""Interaction control and reflexes: laws, envelope, state machine, and closed loop against the truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.control.controller import (
    AfterReflex,
    Collision,
    ControllerParams,
    ControlState,
    InteractionController,
    InteractionMode,
    ReactionKind,
    Reason,
    VehicleState,
)
from companion.core.control.envelope import Envelope, EnvelopeClip, EnvelopeParams
from companion.core.control.laws import (
    Reference,
    VirtualSystem,
    attitude_thrust_from_force,
    impedance_force,
    position_control,
)
from companion.core.frames import G_M_S2, quat_to_euler
from companion.evaluate.report_control import _fig4_job, _fig5_job, _push_job
from companion.evaluate.run import evaluate
from sim.scenario import load_scenario

V = load_vehicle("paper-quad")
LEVEL = (1.0, 0.0, 0.0, 0.0)


def test_position_control_at_equilibrium_holds_the_weight() -> None:
    f = position_control(0.55, (2.25, 2.25, 5.06), (3, 3, 4.5), Reference((1.0, 2.0, -1.0)), (1.0, 2.0, -1.0),
                         (0.0, 0.0, 0.0))
    np.testing.assert_allclose(f, (0.0, 0.0, -0.55 * G_M_S2), atol=1e-12)
    q, thrust = attitude_thrust_from_force(f, 0.3)
    np.testing.assert_allclose(quat_to_euler(q), (0.0, 0.0, 0.3), atol=1e-12)
    assert thrust == pytest.approx(0.55 * G_M_S2)


def test_impedance_law_with_matched_mass_is_pure_damping() -> None:
    # m_v = m: (m/m_v - 1) f_hat vanishes, the law is damping and stiffness only
    f = impedance_force(0.55, 0.55, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), Reference((0, 0, -1.0)), (0.3, 0.0, -1.0),
                        (0.5, 0.0, 0.0), (1.0, 0.0, 0.0))
    np.testing.assert_allclose(f, (-0.5, 0.0, -0.55 * G_M_S2), atol=1e-12)


def test_virtual_system_steady_velocity_is_force_over_damping() -> None:
    # docs/THEORY.md: with K_v = 0 the steady velocity is D_v^-1 tau (the paper's D_v M_v^-1 is a typo)
    vs = VirtualSystem((0.25, 0.25, 0.25, 0.01), (2.0, 2.0, 2.0, 0.05), (0.0, 0.0, 0.0, 0.0))
    vs.reset([0.0, 0.0, -1.0, 0.0])
    for _ in range(400):
        vs.step((1.0, 0.0, 0.0, 0.02), 0.01)
    assert vs.v[0] == pytest.approx(0.5, rel=1e-9)
    assert vs.v[3] == pytest.approx(0.4, rel=1e-6)
    with pytest.raises(ValueError, match="m_v"):
        VirtualSystem((0.0, 1.0, 1.0, 1.0), (1, 1, 1, 1), (0, 0, 0, 0))


def test_envelope_limits_tilt_and_thrust_and_replaces_nan() -> None:
    env = Envelope(V, EnvelopeParams(tilt_max_deg=35.0))
    sp = env.apply(0.0, (100.0, 0.0, -1.0), 0.0, LEVEL)
    assert EnvelopeClip.TILT in sp.clipped and env.contains(sp)
    tilt = math.degrees(math.acos(1 - 2 * (sp.q_ned_b[1] ** 2 + sp.q_ned_b[2] ** 2)))
    assert tilt == pytest.approx(35.0, abs=1e-6)
    sp2 = env.apply(0.01, (math.nan, 0.0, -5.0), 0.0, LEVEL)
    assert EnvelopeClip.NON_FINITE in sp2.clipped and env.contains(sp2)
    assert sp2.q_ned_b == sp.q_ned_b
    fresh = Envelope(V)
    sp3 = fresh.apply(0.0, (0.0, 0.0, math.inf), math.nan, None)
    assert env.contains(sp3) and sp3.thrust_n == pytest.approx(V.weight_n)
    sp4 = fresh.apply(0.01, (0.0, 0.0, -1000.0), 0.0, LEVEL)
    assert sp4.thrust_n <= 0.85 * V.thrust_max_n + 1e-9


def _state(t: float, x: float = 0.7, vx: float = 0.0) -> VehicleState:
    return VehicleState(t, (x, 0.0, -1.0), (vx, 0.0, 0.0), LEVEL, 0.0)


def test_state_machine_reflex_settles_into_hold_and_counts_second_collisions() -> None:
    c = InteractionController(V, ControllerParams(reaction=ReactionKind.STOP, settle_time_s=0.2))
    assert c.state is ControlState.MONITOR
    c.collide(Collision(1.0, (-1.0, 0.0, 0.0)), _state(1.0, vx=1.0))
    assert c.state is ControlState.REFLEX
    c.collide(Collision(1.1, (-1.0, 0.0, 0.0)), _state(1.1, vx=0.5))
    assert c.second_collisions == 1 and c.reflexes == 2
    reasons = []
    for k in range(200):
        out = c.step(_state(1.2 + 0.01 * k), (0.0, 0.0, 0.0), 0.0, None, 0.01)
        reasons += [tr.reason for tr in out.transitions]
        assert out.engaged
    assert c.state is ControlState.HOLD
    assert Reason.SETTLED in reasons


def test_stop_hold_point_keeps_the_hull_clear_of_the_struck_plane() -> None:
    # GIVEN a wall at x = 1 m hit on the front arm tip (0.27 m), the position estimate 1.5 cm inside the wall
    wall = dict(normal_ned=(-1.0, 0.0, 0.0), plane_point_ned=(1.0, 0.0, -1.0), contact_point_b=(0.27, 0.0, 0.0))
    p = ControllerParams(reaction=ReactionKind.STOP)
    c = InteractionController(V, p)
    c.collide(Collision(1.0, **wall), _state(1.0, x=0.745, vx=1.0))  # type: ignore[arg-type]
    ref = c.reflex_reference
    # THEN the hold point moves out until the tip is stop_clearance_m off the wall
    assert ref is not None and ref.pos_ned[0] == pytest.approx(1.0 - 0.27 - p.stop_clearance_m, abs=1e-12)
    assert ref.pos_ned[1:] == (0.0, -1.0)
    # AND a hold point already clear of the wall is kept as it is; an unlocated collision holds where it is
    for x, kw in ((0.70, wall), (0.745, {"normal_ned": (-1.0, 0.0, 0.0)})):
        c = InteractionController(V, p)
        c.collide(Collision(1.0, **kw), _state(1.0, x=x))  # type: ignore[arg-type]
        assert c.reflex_reference is not None and c.reflex_reference.pos_ned[0] == x
    # AND a tilted vehicle: the lever is taken at its attitude (pitched 90 deg nose up: the tip points up, -z)
    q = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)
    c = InteractionController(V, p)
    ceiling = dict(normal_ned=(0.0, 0.0, 1.0), plane_point_ned=(0.0, 0.0, -2.0), contact_point_b=(0.27, 0.0, 0.0))
    c.collide(Collision(1.0, **ceiling), VehicleState(1.0, (0.0, 0.0, -1.74), (0.0, 0.0, 0.0), q, 0.0))  # type: ignore[arg-type]
    assert c.reflex_reference is not None
    assert c.reflex_reference.pos_ned[2] == pytest.approx(-2.0 + 0.27 + p.stop_clearance_m, abs=1e-9)
    with pytest.raises(ValueError, match="stop_clearance_m"):
        ControllerParams(stop_clearance_m=-0.1)


def test_resume_after_reflex_returns_to_monitor() -> None:
    c = InteractionController(V, ControllerParams(reaction=ReactionKind.BOUNCE, after_reflex=AfterReflex.RESUME,
                                                  settle_time_s=0.1))
    c.collide(Collision(0.0, (-1.0, 0.0, 0.0)), _state(0.0))
    for k in range(100):
        c.step(_state(0.01 * (k + 1), x=0.2), (0.0, 0.0, 0.0), 0.0, None, 0.01)
    assert c.state is ControlState.MONITOR


def test_reflex_never_drives_the_reference_below_the_minimum_height() -> None:
    c = InteractionController(V, ControllerParams(reaction=ReactionKind.BOUNCE, min_reflex_height_m=0.5))
    # hit from above near the ground: the bounce would push the reference down into the ground
    s = VehicleState(0.0, (0.0, 0.0, -0.6), (0.0, 0.0, 0.5), LEVEL, 0.0)
    c.collide(Collision(0.0, (0.0, 0.0, 1.0)), s)
    out = c.step(s, (0.0, 0.0, 0.0), 0.0, None, 0.01)
    assert out.reference.pos_ned[2] <= -0.5 + 1e-12


def test_none_reaction_stays_in_monitor() -> None:
    c = InteractionController(V, ControllerParams(reaction=ReactionKind.NONE))
    c.collide(Collision(0.0, (-1.0, 0.0, 0.0)), _state(0.0))
    assert c.state is ControlState.MONITOR and c.reflexes == 0


# ------------------------------------------------------------- closed loop


def _wall(reaction: str, scenario: str = "wall") -> dict:
    _, m = evaluate(load_scenario(scenario), control=ControllerParams(reaction=ReactionKind(reaction)))
    return m["control"]["reaction_metrics"]["wall"]


CONTACT_X = 1.0 - 0.27


def test_fig8_none_keeps_pushing() -> None:
    r = _wall("none")
    assert r["impacts"] >= 2 or r["contact_time_s"] > 0.1


@pytest.mark.parametrize("scenario", ["wall", "wall-noisy"])
def test_fig8_stop_rests_at_the_contact_without_a_second_impact(scenario: str) -> None:
    r = _wall("stop", scenario)
    assert r["second_impacts_ge_0p1_m_s"] == 0
    assert abs(r["final_pos_ned"][0] - r["com_at_first_contact_ned"][0]) < 0.15
    assert r["time_to_rest_s"] is not None


@pytest.mark.parametrize("scenario", ["wall", "wall-noisy"])
def test_fig8_bounce_settles_half_a_metre_back(scenario: str) -> None:
    r = _wall("bounce", scenario)
    assert r["second_impacts_ge_0p1_m_s"] == 0
    target = r["com_at_first_contact_ned"][0] - 0.5
    assert abs(r["final_pos_ned"][0] - target) < 0.05


@pytest.mark.parametrize("reaction", ["admittance", "impedance"])
@pytest.mark.parametrize("scenario", ["wall", "wall-noisy", "wall-foam"])
def test_fig8_interaction_reflexes_move_away_and_rest(reaction: str, scenario: str) -> None:
    r = _wall(reaction, scenario)
    assert r["second_impacts_ge_0p1_m_s"] == 0
    assert r["final_pos_ned"][0] < CONTACT_X - 0.1  # away from the wall
    assert not r["crashed"]


def test_fig4_admittance_steady_velocity_and_virtual_mass() -> None:
    rs = [_fig4_job(m) for m in (0.25, 1.0)]
    for r in rs:
        assert r["v_ss_error_frac"] < 0.05
        assert r["rise_ref_s"] == pytest.approx(r["rise_pred_s"], rel=0.15)
    assert rs[1]["rise_ref_s"] > rs[0]["rise_ref_s"]


@pytest.mark.parametrize("m_v", [0.25, 0.55, 1.0])
def test_fig5_impedance_matches_the_target_dynamics(m_v: float) -> None:
    r = _fig5_job(m_v)
    assert r["rmse_frac"] < 0.10
    assert r["v_end"] == pytest.approx(1.0, rel=0.05)


def test_push_in_admittance_mode_follows_and_rests_within_a_second() -> None:
    r = _push_job("push")
    assert r["moved_m"] > 0.3
    assert r["rest_after_release_s"] < 1.0


def test_yaw_torque_turns_the_vehicle_in_yaw_admittance() -> None:
    r = _push_job("yaw")
    assert r["yaw_rate_rad_s"] == pytest.approx(r["expected_rad_s"], rel=0.10)


def test_interaction_mode_switches_on_and_off() -> None:
    c = InteractionController(V, ControllerParams())
    s = _state(0.0)
    c.set_interaction(InteractionMode.ADMITTANCE, s)
    assert c.state is ControlState.INTERACTION
    c.set_interaction(InteractionMode.OFF, _state(1.0))
    assert c.state is ControlState.HOLD


def test_full_law_rotational_impedance_in_yaw() -> None:
    # GIVEN (17)'s realisable part: a yaw torque step against the rotational impedance sent as body rates
    from companion.evaluate.report_control import _rot_job

    r = _rot_job(2)
    # THEN the yaw error follows I_v e'' + D e' + K e = m: steady m/K within 3 %, response RMSE < 10 %
    assert r["steady_rad"] == pytest.approx(r["expected_rad"], rel=0.03)
    assert r["rmse_frac"] < 0.10
    assert abs(r["final_pos_ned"][0]) < 0.05 and abs(r["final_pos_ned"][1]) < 0.05


def test_impedance_law_gives_the_target_dynamics_for_any_amplification() -> None:
    # GIVEN f_hat = f_e, the law's closed loop must be m_v e'' + D e' + K e = K_r f_e
    rng = np.random.default_rng(4)
    for _ in range(20):
        m, m_v, k_r = 0.55, float(rng.uniform(0.1, 2.0)), float(rng.uniform(0.5, 4.0))
        d, k = tuple(rng.uniform(0, 3, 3)), tuple(rng.uniform(0, 3, 3))
        e, de, fe = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        ref = Reference((0.0, 0.0, -1.0))
        pos = tuple(np.array(ref.pos_ned) + e)
        f_i = np.array(impedance_force(m, m_v, d, k, ref, pos, tuple(de), tuple(fe), k_r))
        acc = (f_i + m * G_M_S2 * np.array([0, 0, 1.0]) + fe) / m  # e'' (r_d fixed)
        np.testing.assert_allclose(m_v * acc + np.array(d) * de + np.array(k) * e, k_r * fe, atol=1e-12)


def test_interaction_after_a_resumed_reflex_starts_where_the_vehicle_is() -> None:
    c = InteractionController(V, ControllerParams(reaction=ReactionKind.STOP, after_reflex=AfterReflex.RESUME,
                                                  settle_time_s=0.1))
    c.collide(Collision(0.0, (-1.0, 0.0, 0.0)), _state(0.0))
    for k in range(60):
        c.step(_state(0.01 * (k + 1)), (0.0, 0.0, 0.0), 0.0, None, 0.01)
    assert c.state is ControlState.MONITOR
    far = VehicleState(5.0, (5.0, 3.0, -3.0), (0.0, 0.0, 0.0), LEVEL, 0.0)
    c.set_interaction(InteractionMode.IMPEDANCE, far)
    out = c.step(far, (0.0, 0.0, 0.0), 0.0, None, 0.01)
    np.testing.assert_allclose(out.reference.pos_ned, (5.0, 3.0, -3.0))


@pytest.mark.parametrize(("field", "value"), [
    ("rot_inertia_kg_m2", (0.0, 0.003, 0.008)),  # divides: (17)'s target dynamics
    ("autopilot_rate_gain_1_s", (32.0, 0.0, 32.0)),  # divides: the rate setpoint
    ("rot_damping_n_m_s_rad", (0.1, -0.1, 0.1)),
    ("rot_stiffness_n_m_rad", (0.1, 0.1, math.nan)),
    ("kp_1_s2", (1.0, 1.0)),
    ("max_rate_rad_s", 0.0),
    ("yaw_inertia_kg_m2", -1.0),
    ("ground_z_ned_m", math.inf),
    ("reaction", "stop"),
    ("envelope", None),
    ("admittance_force_compensation", 1),
    ("k_r", True),
])
def test_controller_params_validate_every_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"ControllerParams.{field}"):
        ControllerParams(**{field: value})  # type: ignore[arg-type]
