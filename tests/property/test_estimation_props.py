"""Whatever goes in (NaN, Inf, huge values, any dt, time going backwards), nothing non-finite comes out."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config.vehicle import load_vehicle
from companion.core.estimation import EstimatorKind, EstimatorParams, InputModel, WrenchEstimate, make_estimator
from companion.core.estimation.batch import BatchInputs, estimate_batch
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs, ThrustSetpoint

QUAD = load_vehicle("hummingbird")  # IMU off the centre of mass: the lever-arm path runs too
G = 9.80665

wild = st.floats(allow_nan=True, allow_infinity=True)
nice = st.floats(min_value=-30.0, max_value=30.0)
value = st.one_of(nice, nice, nice, wild)
vec = st.tuples(value, value, value)
accel = st.one_of(st.tuples(nice, nice, st.floats(-12.0, -8.0)), vec)
near_unit = st.tuples(st.floats(0.9, 1.0), st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(-0.3, 0.3))
quat = st.one_of(near_unit, near_unit, st.tuples(value, value, value, value))
outputs = st.one_of(
    st.tuples(*[st.floats(0.0, 1.0)] * 4),
    st.lists(value, min_size=0, max_size=8).map(tuple),
)
dt = st.one_of(st.floats(1e-4, 0.02), st.floats(1e-4, 0.02), st.floats(-1.0, 1.0), wild)
events = st.lists(
    st.tuples(
        st.sampled_from(["imu", "imu", "imu", "attitude", "motors", "position", "setpoint"]),
        dt,
        st.tuples(accel, vec, quat, outputs, value),
    ),
    min_size=1,
    max_size=60,
)


def _finite(x: object) -> bool:
    return bool(np.all(np.isfinite(np.asarray(x, dtype=float))))


def _assert_finite(r: WrenchEstimate) -> None:
    for name in ("t_s", "dt_s", "force_ned", "torque_ned", "torque_b", "force_b", "q_ned_b"):
        assert _finite(getattr(r, name)), name
    if r.covariance is not None:
        assert _finite(r.covariance)


@pytest.mark.parametrize("kind", list(EstimatorKind))
@pytest.mark.parametrize("model", [InputModel.MOTOR_OUTPUTS, InputModel.SETPOINT_WITH_MOTOR_TORQUE])
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(evs=events)
def test_no_non_finite_output_for_any_input(kind: EstimatorKind, model: InputModel, evs: list) -> None:
    est = make_estimator(kind, QUAD, EstimatorParams(input_model=model, warmup_s=0.0))
    t = 0.0
    for what, step, (a, w, q, outs, scalar) in evs:
        t = t + step if math.isfinite(t + step) else step  # mostly forward; sometimes anything at all
        if what == "imu":
            r = est.step(ImuSample(t, a, w))
            if r is not None:
                _assert_finite(r)
        elif what == "attitude":
            est.push(AttitudeSample(t, q))
        elif what == "motors":
            est.push(MotorOutputs(t, outs))
        elif what == "position":
            est.push(LocalPosition(t, a, w))
        else:
            est.push(ThrustSetpoint(t, q, scalar))
    s = est.stats
    assert s.accepted + s.rejected_total == s.steps
    est.reset()
    assert not est.running


@pytest.mark.parametrize("kind", [EstimatorKind.HYBRID, EstimatorKind.MOMENTUM, EstimatorKind.ACCELERATION])
@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(1, 40),
    data=st.data(),
)
def test_batch_no_non_finite_output_for_any_values(kind: EstimatorKind, n: int, data: st.DataObject) -> None:
    # time-ordered streams (the batch contract), any values, any positive periods
    def times(k: int) -> np.ndarray:
        steps = data.draw(st.lists(st.floats(0.0, 0.05), min_size=k, max_size=k))
        return np.cumsum(steps)

    m = data.draw(st.integers(0, 40))
    vals = st.lists(value, min_size=3 * n, max_size=3 * n)
    inp = BatchInputs(
        imu_t_s=times(n),
        accel_b=np.array(data.draw(vals)).reshape(n, 3),
        gyro_b=np.array(data.draw(vals)).reshape(n, 3),
        att_t_s=times(m),
        q_ned_b=np.array(data.draw(st.lists(quat, min_size=m, max_size=m))).reshape(m, 4),
        motor_t_s=times(m),
        motor_outputs=np.array(data.draw(st.lists(st.tuples(*[value] * 4), min_size=m, max_size=m))).reshape(m, 4),
        pos_t_s=times(m),
        vel_ned=np.array(data.draw(st.lists(vec, min_size=m, max_size=m))).reshape(m, 3),
    )
    r = estimate_batch(kind, QUAD, EstimatorParams(warmup_s=0.0), inp)
    for arr in (r.force_ned, r.torque_ned, r.torque_b, r.force_b):
        assert _finite(arr)
    assert r.stats.accepted == int(r.accepted.sum())
