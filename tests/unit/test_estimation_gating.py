"""Time alignment, freshness, bad input, rejection reasons, resets and parameter validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.estimation import (
    CalibrationParams,
    EstimatorKind,
    EstimatorParams,
    GatingParams,
    HybridEstimator,
    InputModel,
    KalmanParams,
    RejectReason,
    WrenchEstimate,
    make_estimator,
)
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs, ThrustSetpoint

QUAD = load_vehicle("paper-quad")
G = 9.80665
LEVEL = (1.0, 0.0, 0.0, 0.0)
REST_ACC = (0.0, 0.0, -G)
HOVER = QUAD.hover_thrust_norm
P = EstimatorParams(calibration=CalibrationParams(enabled=False), warmup_s=0.0)


def imu(
    t: float, acc: tuple[float, float, float] = REST_ACC, gyro: tuple[float, float, float] = (0, 0, 0)
) -> ImuSample:
    return ImuSample(t, acc, gyro)


def feed(est: HybridEstimator, t: float, motors: bool = True, att: bool = True) -> WrenchEstimate | None:
    """Attitude + motors stamped t, then the IMU sample at t (the usual arrival order)."""
    if att:
        assert est.push(AttitudeSample(t, LEVEL)) is None
    if motors:
        assert est.push(MotorOutputs(t, (HOVER,) * 4)) is None
    return est.step(imu(t))


def started(kind: EstimatorKind | str = "hybrid", n: int = 5, dt: float = 0.01, **kw: object) -> HybridEstimator:
    est = make_estimator(kind, QUAD, EstimatorParams(calibration=CalibrationParams(enabled=False), **kw))  # type: ignore[arg-type]
    for k in range(n):
        if est.needs_velocity:
            est.push(LocalPosition(k * dt, (0, 0, 0), (0, 0, 0)))
        assert feed(est, k * dt) is not None  # type: ignore[arg-type]
    return est  # type: ignore[return-value]


def reasons(est: HybridEstimator) -> dict[RejectReason, int]:
    return {r: n for r, n in est.stats.rejected_steps.items() if n}


# ---------------------------------------------------------------- IMU values


@pytest.mark.parametrize(
    ("acc", "gyro", "reason"),
    [
        ((math.nan, 0.0, -G), (0.0, 0.0, 0.0), RejectReason.NON_FINITE),
        ((0.0, 0.0, -G), (0.0, math.inf, 0.0), RejectReason.NON_FINITE),
        ((0.0, -math.inf, -G), (0.0, 0.0, 0.0), RejectReason.NON_FINITE),
        ((3000.0, 0.0, -G), (0.0, 0.0, 0.0), RejectReason.OUT_OF_RANGE),
        ((0.0, 0.0, -G), (0.0, 0.0, 150.0), RejectReason.OUT_OF_RANGE),
        ((1e300, 1e300, 0.0), (0.0, 0.0, 0.0), RejectReason.OUT_OF_RANGE),
    ],
)
def test_bad_imu_values_are_rejected_and_skipped(
    acc: tuple[float, float, float], gyro: tuple, reason: RejectReason
) -> None:
    est = started()
    before = est.step(imu(0.05))
    assert before is not None
    # WHEN a bad sample arrives THEN it is rejected with its reason, state untouched ...
    assert est.step(ImuSample(0.06, acc, gyro)) is None
    assert est.last_reject is reason
    assert reasons(est) == {reason: 1}
    # ... and the next good sample integrates over the whole 20 ms
    after = est.step(imu(0.07))
    assert after is not None and after.dt_s == pytest.approx(0.02)
    assert est.stats.resets == 0


def test_non_finite_timestamp() -> None:
    est = started()
    assert est.step(imu(math.nan)) is None
    assert est.last_reject is RejectReason.NON_FINITE


# ---------------------------------------------------------------- time


def test_duplicate_and_slightly_reordered_timestamps_are_skipped() -> None:
    est = started(n=5)  # last t = 0.04
    assert est.step(imu(0.04)) is None
    assert est.last_reject is RejectReason.NON_POSITIVE_DT
    assert est.step(imu(0.035)) is None  # 5 ms back: a reordered packet, not a reboot
    assert est.last_reject is RejectReason.NON_POSITIVE_DT
    assert est.stats.resets == 0 and est.running


def test_time_going_backwards_resets_cleanly() -> None:
    # GIVEN a run with an external force (the vehicle is pushed down: accel z reads more than g)
    est = started(n=1)
    for k in range(1, 200):
        est.push(AttitudeSample(k * 0.01, LEVEL))
        est.push(MotorOutputs(k * 0.01, (HOVER,) * 4))
        assert est.step(imu(k * 0.01, acc=(0.5, 0.0, -G))) is not None
    assert est.step(imu(2.0)) is not None
    # WHEN the autopilot reboots: its clock starts again near zero
    assert est.step(imu(0.3)) is None
    assert est.last_reject is RejectReason.TIME_BACKWARDS
    assert est.stats.resets == 1 and not est.running
    # THEN the held samples from the old clock are gone: the next IMU sample needs a new attitude
    assert est.step(imu(0.31)) is None
    assert est.last_reject is RejectReason.STALE_ATTITUDE
    # AND after new samples it restarts exactly like a fresh estimator
    fresh = make_estimator("hybrid", QUAD, est.params)
    for k in range(50):
        t = 0.32 + k * 0.01
        a, b = feed(est, t), feed(fresh, t)  # type: ignore[arg-type]
        assert a is not None and b is not None
        assert a.force_ned == b.force_ned and a.torque_b == b.torque_b
    assert a.valid == b.valid


def test_gap_restarts_the_run() -> None:
    est = started(n=5)
    # 0.5 s without IMU (attitude and motors keep coming)
    r = feed(est, 0.54)  # type: ignore[arg-type]
    assert r is None and est.last_reject is RejectReason.GAP
    assert est.stats.resets == 1 and est.running  # the gap sample starts the new run
    r2 = feed(est, 0.55)  # type: ignore[arg-type]
    assert r2 is not None and r2.dt_s == pytest.approx(0.01)


def test_many_skipped_samples_become_a_gap() -> None:
    est = started(n=5)
    for k in range(5, 30):  # IMU bad for 250 ms
        est.step(imu(k * 0.01, acc=(math.nan, 0, 0)))
    assert feed(est, 0.30) is None  # type: ignore[arg-type]
    assert est.last_reject is RejectReason.GAP


# ------------------------------------------------------------- freshness


def test_no_attitude_and_stale_attitude() -> None:
    est = make_estimator("hybrid", QUAD, P)
    est.push(MotorOutputs(0.0, (HOVER,) * 4))
    assert est.step(imu(0.0)) is None and est.last_reject is RejectReason.STALE_ATTITUDE
    est = started(n=3)  # attitude until t = 0.02
    for k in range(3, 20):
        est.push(MotorOutputs(k * 0.01, (HOVER,) * 4))
        r = est.step(imu(k * 0.01))
        age = k * 0.01 - 0.02
        assert (r is not None) == (age <= GatingParams().max_age_attitude_s + 1e-12)
    assert est.last_reject is RejectReason.STALE_ATTITUDE


def test_stale_input_wrench() -> None:
    est = started(n=3)
    for k in range(3, 20):
        est.push(AttitudeSample(k * 0.01, LEVEL))
        est.step(imu(k * 0.01))
    assert est.last_reject is RejectReason.STALE_INPUT
    est = make_estimator("hybrid", QUAD, EstimatorParams(input_model=InputModel.SETPOINT))
    est.push(AttitudeSample(0.0, LEVEL))
    est.push(MotorOutputs(0.0, (HOVER,) * 4))  # not the input of this model
    assert est.step(imu(0.0)) is None and est.last_reject is RejectReason.STALE_INPUT
    est.push(ThrustSetpoint(0.0, LEVEL, QUAD.weight_n))
    assert est.step(imu(0.001)) is not None


def test_stale_velocity_only_matters_to_the_momentum_observer() -> None:
    for kind, needs in ((EstimatorKind.MOMENTUM, True), (EstimatorKind.HYBRID, False), (EstimatorKind.KALMAN, False)):
        est = make_estimator(kind, QUAD, P)
        r = feed(est, 0.0)  # type: ignore[arg-type]
        assert (r is None) == needs
        if needs:
            assert est.last_reject is RejectReason.STALE_VELOCITY


def test_samples_ahead_of_the_imu_wait_their_turn() -> None:
    # GIVEN an attitude sample stamped after the IMU sample (it arrived first)
    est = make_estimator("hybrid", QUAD, P)
    est.push(MotorOutputs(0.0, (HOVER,) * 4))
    est.push(AttitudeSample(0.0, LEVEL))
    q_tilt = (math.cos(0.1), math.sin(0.1), 0.0, 0.0)
    est.push(AttitudeSample(0.0105, q_tilt))
    r = est.step(imu(0.01))
    # THEN the IMU at 0.01 uses the attitude held at 0.01 (the one from t = 0), not the future one
    assert r is not None and r.q_ned_b == LEVEL
    r = est.step(imu(0.011))
    assert r is not None and r.q_ned_b == pytest.approx(q_tilt)


def test_arrival_order_does_not_matter_only_timestamps() -> None:
    rng = np.random.default_rng(7)
    outs = [tuple(float(x) for x in HOVER + 0.05 * rng.standard_normal(4)) for _ in range(60)]
    results = []
    for motors_first in (True, False):
        est = make_estimator("hybrid", QUAD, P)
        res = []
        for k in range(60):
            t = k * 0.004
            samples = [MotorOutputs(t, outs[k]), AttitudeSample(t, LEVEL)]
            if motors_first:
                for s in samples:
                    est.push(s)
                res.append(est.step(imu(t, acc=(0.1 * k, 0.0, -G))))
            else:  # the IMU sample first; this step's inputs arrive just after it, stamped slightly later
                if k == 0:
                    for s in samples:
                        est.push(s)
                res.append(est.step(imu(t, acc=(0.1 * k, 0.0, -G))))
                if k + 1 < 60:
                    est.push(MotorOutputs((k + 1) * 0.004, outs[k + 1]))
                    est.push(AttitudeSample((k + 1) * 0.004, LEVEL))
        results.append([r.force_ned for r in res if r is not None])
    np.testing.assert_allclose(results[0], results[1], atol=1e-15)


# -------------------------------------------------------------- input samples


def test_quaternion_renormalised_or_rejected() -> None:
    est = make_estimator("hybrid", QUAD, P)
    assert est.push(AttitudeSample(0.0, (1.02, 0.0, 0.0, 0.0))) is None  # 2 %: renormalised
    assert est.stats.renormalised_quaternions == 1
    assert est.push(AttitudeSample(0.0, (1.2, 0.0, 0.0, 0.0))) is RejectReason.BAD_QUATERNION
    assert est.push(AttitudeSample(0.0, (0.0, 0.0, 0.0, 0.0))) is RejectReason.BAD_QUATERNION
    assert est.push(AttitudeSample(0.0, (math.nan, 0.0, 0.0, 1.0))) is RejectReason.NON_FINITE
    assert est.push(AttitudeSample(0.0, (1e200, 1e200, 0.0, 0.0))) is RejectReason.BAD_QUATERNION
    est.push(MotorOutputs(0.0, (HOVER,) * 4))
    r = est.step(imu(0.0))
    assert r is not None and r.q_ned_b == (1.0, 0.0, 0.0, 0.0)
    assert est.stats.rejected_inputs[RejectReason.BAD_QUATERNION] == 3


def test_bad_input_samples() -> None:
    est = make_estimator("hybrid", QUAD, EstimatorParams(input_model=InputModel.SETPOINT_WITH_MOTOR_TORQUE))
    assert est.push(MotorOutputs(0.0, (0.5, 0.5))) is RejectReason.WRONG_SIZE
    assert est.push(MotorOutputs(0.0, (0.5, math.nan, 0.5, 0.5))) is RejectReason.NON_FINITE
    assert est.push(MotorOutputs(math.inf, (0.5,) * 4)) is RejectReason.NON_FINITE
    assert est.push(MotorOutputs(0.0, (0.5,) * 8)) is None  # extra channels (servos) are fine
    assert est.push(ThrustSetpoint(0.0, LEVEL, -1.0)) is RejectReason.OUT_OF_RANGE
    assert est.push(ThrustSetpoint(0.0, LEVEL, 1e6)) is RejectReason.OUT_OF_RANGE
    assert est.push(ThrustSetpoint(0.0, LEVEL, math.nan)) is RejectReason.NON_FINITE
    assert est.push(LocalPosition(0.0, (0, 0, 0), (500.0, 0, 0))) is RejectReason.OUT_OF_RANGE
    assert est.push(LocalPosition(0.0, (math.nan, 0, 0), (0, 0, 0))) is RejectReason.NON_FINITE
    assert est.push(LocalPosition(0.0, (1e308, 1e308, 0), (0, 0, 0))) is None  # finite, huge: position is unused
    with pytest.raises(TypeError):
        est.push(imu(0.0))  # type: ignore[arg-type]
    st = est.stats.rejected_inputs
    assert st[RejectReason.WRONG_SIZE] == 1 and st[RejectReason.NON_FINITE] == 4 and st[RejectReason.OUT_OF_RANGE] == 3


def test_numeric_failure_resets_and_never_emits_non_finite() -> None:
    class Broken(HybridEstimator):
        def _core_update(self, *args: object, **kw: object) -> None:  # type: ignore[override]
            self._f = (math.inf, 0.0, 0.0)

    est = Broken(QUAD, P)
    assert feed(est, 0.0) is not None  # start
    assert feed(est, 0.01) is None
    assert est.last_reject is RejectReason.NUMERIC
    assert est.stats.resets == 1 and not est.running


def test_reset_is_idempotent_and_keeps_counters() -> None:
    est = started(n=5)
    est.step(imu(0.05, acc=(math.nan, 0, 0)))
    est.reset()
    est.reset()
    assert not est.running
    assert est.stats.resets == 1 and est.stats.rejected_steps[RejectReason.NON_FINITE] == 1
    assert est.stats.accepted == 5 and est.stats.steps == 6


# ---------------------------------------------------------------- parameters


@pytest.mark.parametrize(
    ("factory", "field"),
    [
        (lambda: EstimatorParams(k_i_force_rad_s=-1.0), "k_i_force_rad_s"),
        (lambda: EstimatorParams(k_i_torque_rad_s=math.nan), "k_i_torque_rad_s"),
        (lambda: EstimatorParams(k_i_force_rad_s=True), "k_i_force_rad_s"),
        (lambda: EstimatorParams(thrust_scale=20.0), "thrust_scale"),
        (lambda: EstimatorParams(input_model="motors"), "input_model"),
        (lambda: EstimatorParams(motor_lag=1), "motor_lag"),
        (lambda: EstimatorParams(warmup_s=-1.0), "warmup_s"),
        (lambda: EstimatorParams(gating=None), "gating"),
        (lambda: GatingParams(max_gap_s=0.0), "max_gap_s"),
        (lambda: GatingParams(quat_norm_tol=1.5), "quat_norm_tol"),
        (lambda: GatingParams(max_pending=0), "max_pending"),
        (lambda: KalmanParams(gyro_noise_rad_s_rthz=0.0), "gyro_noise_rad_s_rthz"),
        (lambda: KalmanParams(torque_bandwidth_rad_s=-2.0), "torque_bandwidth_rad_s"),
        (lambda: CalibrationParams(min_hover_thrust_ratio=3.0), "min_hover_thrust_ratio"),
        (lambda: CalibrationParams(enabled="yes"), "enabled"),
    ],
)
def test_bad_parameters_name_the_field(factory: object, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        factory()  # type: ignore[operator]


def test_parameters_are_frozen() -> None:
    p = EstimatorParams()
    with pytest.raises(AttributeError):
        p.k_i_force_rad_s = 3.0  # type: ignore[misc]
    r = started().step(imu(0.05))
    assert r is not None
    with pytest.raises(AttributeError):
        r.valid = False  # type: ignore[misc]
