"""Hybrid estimator (paper (11)-(13)) on synthetic rigid-body data (test_estimation_synth)."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.estimation import (
    CalibrationParams,
    EstimatorParams,
    HybridEstimator,
    InputModel,
    WrenchEstimate,
    make_estimator,
)
from companion.core.estimation.discrete import lag_piece, lowpass_alpha
from companion.core.estimation.inputs import InputChannel, MotorMap, motor_allocation, motor_commands
from companion.core.frames import G_M_S2, euler_to_quat, quat_to_rot
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs
from companion.core.vehicle import VehicleParams
from tests.unit.test_estimation_synth import Scenario, SynthData, at_rest, run, simulate, step_fn

QUAD = load_vehicle("paper-quad")
QUAD_NO_DRAG = dataclasses.replace(QUAD, drag_lin_b=np.zeros(3))  # drag has its own test
F_STEP = (1.0, -0.5, 0.3)  # N, NED
M_STEP = (0.02, -0.01, 0.005)  # N m, body
T0 = 0.1  # s, on a sample boundary for every dt below
NO_CAL = CalibrationParams(enabled=False)


def _arrays(results: list[object]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    assert all(isinstance(r, WrenchEstimate) for r in results), "no step may be rejected here"
    f = np.array([r.force_ned for r in results])  # type: ignore[attr-defined]
    m = np.array([r.torque_b for r in results])  # type: ignore[attr-defined]
    mn = np.array([r.torque_ned for r in results])  # type: ignore[attr-defined]
    return f, m, mn


@functools.cache
def _step_data(dt: float, t_end: float) -> SynthData:
    return simulate(
        Scenario(
            QUAD_NO_DRAG,
            dt_s=dt,
            t_end_s=t_end,
            f_ext_ned=step_fn(T0, F_STEP),
            m_ext_b=step_fn(T0, M_STEP),
            motor_lag=True,
        )
    )


def _fit_time_constant(t: np.ndarray, y: np.ndarray, final: float) -> float:
    """Least-squares time constant of ``final (1 - exp(-(t - T0)/tau))`` on the 5..95 % part."""
    r = y / final
    sel = (t > T0) & (r > 0.05) & (r < 0.95)
    slope = np.polyfit(t[sel] - T0, np.log(1.0 - r[sel]), 1)[0]
    return -1.0 / slope


@pytest.mark.parametrize(
    ("dt", "k"),
    [(1e-3, 10.0), (4e-3, 10.0), (4e-3, 750.0)],  # the last: K dt = 3 > 2, where forward Euler diverges
    ids=["dt1ms", "dt4ms", "Kdt3"],
)
def test_step_response_is_first_order_lag_with_time_constant_1_over_k(dt: float, k: float) -> None:
    # GIVEN a hovering vehicle (attitude loop, motor lag) hit by a force and torque step at T0
    t_end = T0 + max(12.0 / k, 0.7)  # also long enough for the attitude loop to settle
    d = _step_data(dt, round(t_end / dt) * dt)
    est = HybridEstimator(QUAD_NO_DRAG, EstimatorParams(k_i_force_rad_s=k, k_i_torque_rad_s=k, calibration=NO_CAL))
    # WHEN every sample is fed in time order
    f, m, _ = _arrays(run(est, d))
    # THEN each component follows F (1 - exp(-K (t - T0))) to within 1 % of the step
    lag = np.where(d.t > T0, -np.expm1(-k * (d.t - T0)), 0.0)[:, None]
    np.testing.assert_allclose(f, lag * np.array(F_STEP), rtol=0, atol=0.01 * np.abs(F_STEP).max())
    np.testing.assert_allclose(m, lag * np.array(M_STEP), rtol=0, atol=0.01 * np.abs(M_STEP).max())
    # AND once the vehicle has (nearly) stopped turning the estimate is exact: the lag curve to 1e-6
    np.testing.assert_allclose(f[-1], lag[-1] * np.array(F_STEP), rtol=0, atol=1e-6)
    np.testing.assert_allclose(m[-1], lag[-1] * np.array(M_STEP), rtol=0, atol=1e-11)
    assert lag[-1, 0] > 1 - 1e-5  # ... which is the steady state
    if k * dt < 1.0:  # enough samples on the rise to fit a time constant: 1/K within 1 %
        assert _fit_time_constant(d.t, f[:, 0], F_STEP[0]) == pytest.approx(1.0 / k, rel=0.01)
        assert _fit_time_constant(d.t, m[:, 0], M_STEP[0]) == pytest.approx(1.0 / k, rel=0.01)


def test_forward_euler_would_diverge_where_the_exact_form_does_not() -> None:
    # GIVEN K dt = 3: the Euler factor 1 - K dt = -2 grows the error; the exact factor e^-3 shrinks it
    assert abs(1.0 - 750.0 * 4e-3) > 1.0
    assert 0.0 < 1.0 - lowpass_alpha(750.0, 4e-3) < 0.06


def test_torque_ned_is_rotated_body_torque() -> None:
    d = _step_data(1e-3, 0.3)
    results = run(HybridEstimator(QUAD_NO_DRAG, EstimatorParams(calibration=NO_CAL)), d)
    for r in results[::50]:
        assert isinstance(r, WrenchEstimate)
        Rm = quat_to_rot(r.q_ned_b)
        np.testing.assert_allclose(r.torque_ned, Rm @ np.array(r.torque_b), atol=1e-15)
        np.testing.assert_allclose(r.force_b, Rm.T @ np.array(r.force_ned), atol=1e-15)


@pytest.mark.parametrize("roll_deg", [0.0, 6.0])
@pytest.mark.parametrize("how", ["motors_stopped", "setpoint_zero", "motors_idle"])
def test_landed_force_is_minus_weight(roll_deg: float, how: str) -> None:
    # GIVEN the vehicle resting on (possibly sloped) ground
    q = tuple(euler_to_quat(math.radians(roll_deg), 0.0, 0.3))
    outputs = 1e-6 if how == "motors_idle" else 0.0  # a positive output spins at least at idle; 0 is stopped
    d = at_rest(QUAD, t_end_s=1.5, q=q, outputs=outputs)  # type: ignore[arg-type]
    model = InputModel.SETPOINT if how == "setpoint_zero" else InputModel.MOTOR_OUTPUTS
    est = HybridEstimator(QUAD, EstimatorParams(k_i_force_rad_s=30.0, input_model=model, calibration=NO_CAL))
    # WHEN (1.5 s = 45 time constants)
    f, m, _ = _arrays(run(est, d, setpoint=True))
    # THEN the estimate is the ground's reaction: -m g e3 (less the idle thrust when the rotors spin:
    # static balance m g e3 + R f_b + f_e = 0 with f_b = (0, 0, -T_idle))
    idle = QUAD.n_rotors * QUAD.k_f * QUAD.omega_min_rad_s**2 if how == "motors_idle" else 0.0
    R = quat_to_rot(q)
    expected = -QUAD.weight_n * np.array([0.0, 0.0, 1.0]) - R @ np.array([0.0, 0.0, -idle])
    np.testing.assert_allclose(f[-1], expected, atol=1e-6 * QUAD.weight_n)
    np.testing.assert_allclose(m[-1], 0.0, atol=1e-12)
    if how != "motors_idle":
        np.testing.assert_allclose(f[-1], [0.0, 0.0, -QUAD.mass_kg * G_M_S2], atol=1e-9)


def test_motor_output_model_reproduces_the_control_wrench() -> None:
    # GIVEN random outputs WHEN mapped (output -> Omega -> u = Omega^2 -> B u) THEN equal to an independent calc
    rng = np.random.default_rng(3)
    for name in ("paper-quad", "hexa-x", "hummingbird", "x500-3kg"):
        veh = load_vehicle(name)
        ch = InputChannel(motor_allocation(veh), veh.tau_up_s, veh.tau_down_s, lag=False, max_pending=8)
        mm = MotorMap(veh)
        for _ in range(20):
            outs = tuple(float(x) for x in rng.uniform(0.0, 1.0, veh.n_rotors))
            omega = np.array([veh.omega_from_output(s) for s in outs])
            cmd = mm.commands(outs)
            assert cmd == motor_commands(veh, outs)
            ch.push(0.0, cmd)  # type: ignore[arg-type]
            ch.start(0.0)
            w = ch.advance(0.0, 1e-3)
            B = veh.allocation_matrix()
            np.testing.assert_allclose(w, B @ omega**2, rtol=1e-12, atol=1e-15)
            # thrust along -z_b equals k_f sum Omega^2; yaw moment sign: CW rotor (spin +1) gives -k_m T
            assert w[2] == pytest.approx(-veh.k_f * np.sum(omega**2), rel=1e-12)
            assert w[5] == pytest.approx(-veh.k_m * veh.k_f * np.sum(veh.rotor_spin * omega**2), rel=1e-9, abs=1e-15)


def test_motor_order_maps_autopilot_outputs_to_rotors() -> None:
    veh = dataclasses.replace(QUAD, motor_order=(2, 0, 3, 1))
    outs = (0.1, 0.2, 0.3, 0.4)
    cmd = MotorMap(veh).commands(outs)
    assert cmd == tuple(veh.omega_from_output(outs[j]) for j in (2, 0, 3, 1))
    assert MotorMap(veh).commands((0.1, 0.2, 0.3)) is None  # index 3 missing
    assert MotorMap(QUAD).commands((0.5, -0.2, 1.5, 0.0))[1] == 0.0  # type: ignore[index]  # below 0: stopped


def test_torque_is_exact_while_the_control_torque_varies() -> None:
    # GIVEN an attitude loop fighting a torque step plus a fast commanded torque wobble
    d = simulate(
        Scenario(
            QUAD,
            dt_s=1e-3,
            t_end_s=0.6,
            m_ext_b=step_fn(T0, M_STEP),
            motor_lag=True,
            torque_cmd_b=lambda t: np.array([0.01 * math.sin(40 * t), -0.008 * math.cos(25 * t), 0.002]),
        )
    )
    est = HybridEstimator(QUAD, EstimatorParams(k_i_torque_rad_s=12.0, calibration=NO_CAL))
    _, m, _ = _arrays(run(est, d))
    lag = np.where(d.t > T0, -np.expm1(-12.0 * (d.t - T0)), 0.0)[:, None]
    # THEN the control torque (up to 0.01 N m, 50 % of the external one) leaves no trace
    np.testing.assert_allclose(m, lag * np.array(M_STEP), atol=1e-6)


def test_lag_piece_matches_the_motor_ode() -> None:
    from scipy.integrate import solve_ivp

    for om0, oc, tau in ((300.0, 500.0, 0.0125), (500.0, 300.0, 0.025)):
        sol = solve_ivp(
            lambda t, y, oc=oc, tau=tau: [(oc - y[0]) / tau, y[0] ** 2], [0, 0.02], [om0, 0], rtol=1e-12, atol=1e-9
        )
        u_int, om_end = lag_piece(om0, oc, 0.02, 0.0125, 0.025)
        assert u_int == pytest.approx(sol.y[1, -1], rel=1e-9)
        assert om_end == pytest.approx(sol.y[0, -1], rel=1e-9)
    assert lag_piece(400.0, 400.0, 0.01, 0.0125, 0.025) == (400.0**2 * 0.01, 400.0)


def _lag_scenario() -> SynthData:
    # thrust steps (up and down) and a torque wobble: the rotors lag the commands by tau_up / tau_down
    return simulate(
        Scenario(
            QUAD,
            dt_s=1e-3,
            t_end_s=0.5,
            f_ext_ned=step_fn(T0, F_STEP),
            thrust_cmd_n=lambda t: QUAD.weight_n * (1.3 if 0.15 < t < 0.3 else 0.8 if t >= 0.3 else 1.0),
            torque_cmd_b=lambda t: np.array([0.01 * math.sin(30 * t), 0.0, 0.0]),
            motor_lag=True,
        )
    )


def test_motor_lag_compensation() -> None:
    d = _lag_scenario()
    err = {}
    for lag in (True, False):
        est = HybridEstimator(QUAD, EstimatorParams(motor_lag=lag, calibration=NO_CAL))
        f, m, _ = _arrays(run(est, d))
        lag_ref = np.where(d.t > T0, -np.expm1(-10.0 * (d.t - T0)), 0.0)[:, None]
        err[lag] = (np.abs(f - lag_ref * np.array(F_STEP)).max(), np.abs(m).max())
    # THEN with the estimator's own motor model the thrust steps leave no trace ...
    assert err[True][0] < 1e-3 and err[True][1] < 1e-8
    # ... and without it they do (the commanded wrench leads the real one by tau)
    assert err[False][0] > 50 * err[True][0] and err[False][0] > 0.05
    assert err[False][1] > 1e-4


def test_lever_arm_compensation() -> None:
    # GIVEN the Hummingbird's IMU 1 cm forward / 1 cm up and a vehicle yawing at up to 6 rad/s
    veh = load_vehicle("hummingbird")
    assert np.any(veh.imu_pos_b != 0.0)
    d = simulate(
        Scenario(
            veh,
            dt_s=1e-3,
            t_end_s=0.6,
            attitude_hold=False,
            w0_b=(0.0, 0.0, 6.0),
            torque_cmd_b=lambda t: np.array([0.0, 0.0, 0.004 * math.sin(10 * t)]),
            f_ext_ned=lambda t: np.array([0.4, 0.0, 0.0]),
            drag=False,
            motor_lag=True,
        )
    )
    errs = {}
    for lever in (None, False):  # None: on because imu_pos_b != 0
        est = HybridEstimator(veh, EstimatorParams(lever_arm=lever, drag=False, k_i_force_rad_s=30, calibration=NO_CAL))
        assert est.lever_arm is (lever is None)
        f, _, _ = _arrays(run(est, d))
        lag_ref = -np.expm1(-30.0 * d.t)[:, None] * np.array([0.4, 0.0, 0.0])
        errs[lever] = np.abs(f - lag_ref)[300:].max()
    # centripetal 6^2 x 1 cm x 0.68 kg ~ 0.25 N without compensation; what is left with it is the
    # attitude turning 6 mrad within each (interval-averaged) IMU sample: ~0.4 N x 3 mrad
    assert errs[None] < 2e-3
    assert errs[False] > 0.1


def test_drag_is_removed_when_velocity_is_known() -> None:
    # GIVEN a vehicle coasting at 3 m/s north through still air (drag decelerates it), no external force
    d = simulate(Scenario(QUAD, dt_s=2e-3, t_end_s=1.0, v0_ned=(3.0, 0.0, 0.0)))
    with_vel = HybridEstimator(QUAD, EstimatorParams(calibration=NO_CAL))
    f, _, _ = _arrays(run(with_vel, d))
    assert f[-1] == pytest.approx([0.0, 0.0, 0.0], abs=2e-3)
    # WHEN no velocity is available THEN the drag shows up as external force, -d v
    no_vel = HybridEstimator(QUAD, EstimatorParams(calibration=NO_CAL))
    res = [
        no_vel.step(s) if k == "imu" else no_vel.push(s)  # type: ignore[arg-type]
        for k, s in d.samples()
        if k != "position"
    ]
    est = [r for r in res if isinstance(r, WrenchEstimate)]
    assert not est[-1].drag_compensated and est[-1 - 0].force_ned[0] < -0.1
    v_end = d.vel_ned[-1, 0]
    assert est[-1].force_ned[0] == pytest.approx(-QUAD.drag_lin_b[0] * v_end, rel=0.02)


def test_setpoint_model_force_and_unknown_torque() -> None:
    d = _step_data(1e-3, 0.6)
    est = make_estimator(
        "hybrid", QUAD_NO_DRAG, EstimatorParams(input_model=InputModel.SETPOINT, motor_lag=False, calibration=NO_CAL)
    )
    res = run(est, d, setpoint=True)
    f, _, _ = _arrays(res)
    lag = np.where(d.t > T0, -np.expm1(-10.0 * (d.t - T0)), 0.0)[:, None]
    # the setpoint's collective thrust is what the (lagging) rotors produce once the attitude loop is quiet;
    # what is left is sum(Omega^2) of lagging rotors vs the commanded collective: < 0.1 % of the weight
    np.testing.assert_allclose(f[-1], lag[-1] * np.array(F_STEP), atol=1e-3 * QUAD.weight_n)
    assert all(not r.torque_valid for r in res)  # type: ignore[union-attr]


def test_setpoint_with_motor_torque_matches_the_motor_model() -> None:
    d = _step_data(1e-3, 0.4)
    p_mot = EstimatorParams(calibration=NO_CAL)
    p_mix = EstimatorParams(input_model=InputModel.SETPOINT_WITH_MOTOR_TORQUE, calibration=NO_CAL)
    _, m_mot, _ = _arrays(run(HybridEstimator(QUAD_NO_DRAG, p_mot), d))
    res = run(HybridEstimator(QUAD_NO_DRAG, p_mix), d, setpoint=True)
    _, m_mix, _ = _arrays(res)
    np.testing.assert_allclose(m_mix, m_mot, atol=1e-15)
    assert all(r.torque_valid for r in res)  # type: ignore[union-attr]


def test_valid_only_after_warmup() -> None:
    d = at_rest(QUAD, t_end_s=1.0)
    p = EstimatorParams(warmup_s=0.25, calibration=NO_CAL)
    res = run(HybridEstimator(QUAD, p), d)
    t_valid = min(r.t_s for r in res if r.valid)  # type: ignore[union-attr]
    assert t_valid == pytest.approx(0.25, abs=1.5e-3)
    assert EstimatorParams(k_i_force_rad_s=3.0, k_i_torque_rad_s=12.0).warmup_effective_s == pytest.approx(5 / 3)


def _veh_has_no_drag(v: VehicleParams) -> VehicleParams:
    return dataclasses.replace(v, drag_lin_b=np.zeros(3))


def test_gravity_sign_in_free_fall() -> None:
    # GIVEN motors stopped in free fall: the accelerometer reads 0 WHEN estimated THEN no external force
    veh = _veh_has_no_drag(QUAD)
    d = at_rest(veh, t_end_s=0.8)
    d.accel_b[:] = 0.0  # free fall: specific force zero
    est = HybridEstimator(veh, EstimatorParams(calibration=NO_CAL))
    f, _, _ = _arrays(run(est, d))
    np.testing.assert_allclose(f[-1], 0.0, atol=1e-9)
    assert G_M_S2 > 0


def test_the_fused_step_is_the_general_path() -> None:
    # GIVEN two hybrid estimators on the same streams, one forced onto the general path, with gaps, stale and
    # rejected samples, late and duplicate inputs, motor samples at either end of the IMU interval and between
    rng = np.random.default_rng(11)
    fused = HybridEstimator(QUAD, EstimatorParams())
    general = HybridEstimator(QUAD, EstimatorParams())
    general._fused = False
    assert fused._fused
    t = 0.0
    for k in range(3000):
        dt = float(rng.choice([1e-3] * 12 + [4e-3, 0.0, 0.2]))
        t += dt
        q = euler_to_quat(*rng.normal(0.0, 0.1, 3))
        outs = tuple(float(x) for x in np.clip(QUAD.hover_thrust_norm + rng.normal(0, 0.05, 4), 0, 1))
        t_in = t + float(rng.choice([0.0, 0.0, -dt, -0.5 * dt, 1e-3]))
        samples: list[object] = []
        if rng.random() < 0.9:
            samples.append(AttitudeSample(t_in, tuple(q)))  # type: ignore[arg-type]
        if rng.random() < 0.9:
            samples.append(MotorOutputs(t_in, outs))
        if k % 20 == 0:
            samples.append(LocalPosition(t, (0.0, 0.0, -1.0), tuple(rng.normal(0, 0.5, 3))))  # type: ignore[arg-type]
        acc = tuple(rng.normal(0.0, 0.3, 3) + np.array([0.0, 0.0, -G_M_S2]))
        if rng.random() < 0.002:
            acc = (math.nan, 0.0, 0.0)
        imu = ImuSample(t, acc, tuple(rng.normal(0.0, 0.05, 3)))  # type: ignore[arg-type]
        outs_f, outs_g = [], []
        for est, out in ((fused, outs_f), (general, outs_g)):
            for smp in samples:
                est.push(smp)  # type: ignore[arg-type]
            out.append(est.step(imu))
        # WHEN both step THEN the same estimate (bit for bit) or the same rejection
        assert outs_f[0] == outs_g[0]
        assert fused.last_reject is general.last_reject
    assert fused.stats == general.stats
    assert fused.stats.accepted > 2000 and fused.stats.resets > 20
