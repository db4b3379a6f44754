"""Batch form (vectorised, for replay) == streaming form, to 1e-9; the vectorised helpers."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

import companion.core.estimation.batch as batch_mod
from companion.config.vehicle import load_vehicle
from companion.core.estimation import EstimatorKind, EstimatorParams, InputModel, RejectReason, make_estimator
from companion.core.estimation.batch import BatchInputs, estimate_batch, split_at_reboots
from companion.core.estimation.discrete import linear_recurrence, lowpass_alpha, lowpass_batch
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs, ThrustSetpoint
from tests.unit.test_estimation_synth import Scenario, SynthData, simulate, step_fn

Samples = tuple[list[ImuSample], list[AttitudeSample], list[MotorOutputs], list[LocalPosition], list[ThrustSetpoint]]


@functools.cache
def _flight(vehicle_name: str) -> SynthData:
    """A manoeuvring flight: an external force and torque step at 0.2 s."""
    return simulate(
        Scenario(
            load_vehicle(vehicle_name),
            dt_s=1e-3,
            t_end_s=0.9,
            f_ext_ned=step_fn(0.2, (1.0, -0.5, 0.3)),
            m_ext_b=step_fn(0.2, (0.02, -0.01, 0.005)),
            motor_lag=True,
            torque_cmd_b=lambda t: np.array([0.01 * math.sin(20 * t), 0.0, 0.002 * np.sign(math.sin(7 * t))]),
        )
    )


@functools.cache
def _samples(vehicle_name: str) -> Samples:
    """The flight's samples with every kind of fault the streaming form rejects."""
    d = _flight(vehicle_name)
    n = len(d.t)
    imu: list[ImuSample | None] = [d.imu(k) for k in range(n)]
    att: list[AttitudeSample] = [d.attitude(k) for k in range(n) if not 600 <= k < 720]  # stale attitude
    att[50] = AttitudeSample(att[50].t_s, (1.3, 0.0, 0.0, 0.0))  # bad quaternion: the previous one holds
    att[51] = AttitudeSample(att[51].t_s, tuple(1.01 * np.array(att[51].q_ned_b)))  # type: ignore[arg-type]
    mot = [d.motors(k) for k in range(n)]
    mot[80] = MotorOutputs(mot[80].t_s, (math.nan,) * 4)
    mot[81] = MotorOutputs(mot[81].t_s, (*mot[81].outputs, 0.3, 0.7))  # extra channels
    # motors at a third of the rate from k = 200 to 300: commands change inside IMU intervals
    mot = [m for i, m in enumerate(mot) if not (200 <= i < 300 and i % 3)]
    mot += [MotorOutputs(d.t[k] + 4e-4, d.motors(k).outputs) for k in range(300, 310)]
    mot.sort(key=lambda m: m.t_s)
    pos = [d.position(k) for k in range(0, n, 3) if k < 560]  # velocity stale for the last ~40 ms
    sp = [d.setpoint(k) for k in range(n)]
    imu[100] = ImuSample(d.t[100], (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0))
    imu[101] = ImuSample(d.t[101], (5000.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    imu[150] = ImuSample(d.t[149], imu[150].accel_b, imu[150].gyro_b)  # type: ignore[union-attr]  # duplicate
    for k in range(400, 560):  # a 160 ms IMU gap
        imu[k] = None
    return [s for s in imu if s is not None], att, mot, pos, sp


def _stream(kind: EstimatorKind, veh_name: str, p: EstimatorParams, s: Samples) -> tuple[np.ndarray, ...]:
    imu, att, mot, pos, sp = s
    est = make_estimator(kind, load_vehicle(veh_name), p)
    ev: list[tuple[float, int, object]] = [(x.t_s, 0, x) for x in (*att, *mot, *pos, *sp)]
    ev += [(x.t_s, 1, x) for x in imu]
    ev.sort(key=lambda e: (e[0], e[1]))  # timestamp order, inputs before the IMU sample of the same time
    out = []
    for _, is_imu, x in ev:
        if is_imu:
            out.append(est.step(x))  # type: ignore[arg-type]
        else:
            est.push(x)  # type: ignore[arg-type]
    acc = np.array([o is not None for o in out])
    z3 = (0.0, 0.0, 0.0)
    f = np.array([o.force_ned if o else z3 for o in out])
    m = np.array([o.torque_b if o else z3 for o in out])
    mn = np.array([o.torque_ned if o else z3 for o in out])
    fb = np.array([o.force_b if o else z3 for o in out])
    valid = np.array([bool(o and o.valid) for o in out])
    drag = np.array([bool(o and o.drag_compensated) for o in out])
    counts = np.array([est.stats.rejected_steps[r] for r in RejectReason])
    cin = np.array([est.stats.rejected_inputs[r] for r in RejectReason])
    return acc, f, m, mn, fb, valid, drag, counts, cin


CASES = [
    (kind, model, lag)
    for kind in EstimatorKind
    for model, lag in [
        (InputModel.MOTOR_OUTPUTS, True),
        (InputModel.MOTOR_OUTPUTS, False),
        (InputModel.SETPOINT, True),
        (InputModel.SETPOINT_WITH_MOTOR_TORQUE, False),
    ]
    if not (kind is EstimatorKind.KALMAN and model is not InputModel.MOTOR_OUTPUTS)
]


@pytest.mark.parametrize(("kind", "model", "lag"), CASES, ids=lambda x: getattr(x, "value", str(x)))
@pytest.mark.parametrize("block", [65536, 37])
def test_streaming_equals_batch(
    kind: EstimatorKind, model: InputModel, lag: bool, block: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    if block != 65536 and kind is EstimatorKind.KALMAN:
        pytest.skip("the Kalman batch form is the streaming form")
    monkeypatch.setattr(batch_mod, "_BLOCK", block)  # small blocks: every state carried across blocks
    for veh_name in ("paper-quad", "hummingbird") if model is InputModel.MOTOR_OUTPUTS else ("paper-quad",):
        s = _samples(veh_name)
        p = EstimatorParams(input_model=model, motor_lag=lag)
        acc, f, m, mn, fb, valid, drag, counts, cin = _stream(kind, veh_name, p, s)
        r = estimate_batch(kind, load_vehicle(veh_name), p, BatchInputs.from_samples(*s))
        # GIVEN the same samples WHEN run both ways THEN the same steps are accepted, for the same reasons ...
        np.testing.assert_array_equal(r.accepted, acc)
        np.testing.assert_array_equal(r.valid, valid)
        np.testing.assert_array_equal(r.drag_compensated, drag)
        np.testing.assert_array_equal([r.stats.rejected_steps[x] for x in RejectReason], counts)
        np.testing.assert_array_equal([r.stats.rejected_inputs[x] for x in RejectReason], cin)
        # ... and the estimates agree to 1e-9
        for a, b in ((r.force_ned, f), (r.torque_b, m), (r.torque_ned, mn), (r.force_b, fb)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
        # the faults really were there
        seen = {x for x, c in zip(RejectReason, counts) if c}
        assert {RejectReason.NON_FINITE, RejectReason.OUT_OF_RANGE, RejectReason.NON_POSITIVE_DT} <= seen
        assert {RejectReason.GAP, RejectReason.STALE_ATTITUDE} <= seen
        assert (RejectReason.STALE_VELOCITY in seen) == (kind is EstimatorKind.MOMENTUM)
        assert acc.sum() > 600


@pytest.mark.parametrize("veh_name", ["paper-quad", "hummingbird"])
def test_kalman_batch_tracks_the_true_wrench(veh_name: str) -> None:
    """The Kalman kind's batch form is its streaming filter, so test_streaming_equals_batch only checks the
    merge order there; this checks the filter itself: against the simulated truth, and against the hybrid
    observer's vectorised batch form (an independent implementation, checked against its own streaming form)."""
    veh = load_vehicle(veh_name)
    d = _flight(veh_name)
    p = EstimatorParams(input_model=InputModel.MOTOR_OUTPUTS, motor_lag=True)
    inp = BatchInputs.from_samples(*_samples(veh_name))
    k = estimate_batch(EstimatorKind.KALMAN, veh, p, inp)
    h = estimate_batch(EstimatorKind.HYBRID, veh, p, inp)
    idx = np.clip(np.searchsorted(d.t, k.t_s), 0, len(d.t) - 1)
    f_true, m_true = d.f_ext_ned[idx], d.m_ext_b[idx]
    both = k.accepted & h.accepted
    before = both & (k.t_s > 0.1) & (k.t_s < 0.19)  # no external wrench yet
    settled = both & (k.t_s > 0.85)  # 0.65 s after the step (and 0.3 s after the IMU gap's restart)
    assert before.sum() > 50 and settled.sum() > 30
    # GIVEN no external wrench THEN none is estimated
    np.testing.assert_allclose(k.force_ned[before], 0.0, atol=1e-4)
    np.testing.assert_allclose(k.torque_b[before], 0.0, atol=1e-4)
    # GIVEN the step THEN the filter settles on it, where the hybrid observer does
    np.testing.assert_allclose(k.force_ned[settled], f_true[settled], atol=0.1)
    np.testing.assert_allclose(k.torque_b[settled], m_true[settled], atol=2e-3)
    np.testing.assert_allclose(k.force_ned[settled], h.force_ned[settled], atol=0.1)
    # ... and its covariance is a covariance that the measurements shrink
    assert k.covariance is not None
    cov = k.covariance[k.accepted]
    np.testing.assert_allclose(cov, np.transpose(cov, (0, 2, 1)), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov[-1]) > 0.0)
    assert np.all(np.diagonal(cov[-1]) < np.diagonal(cov[5]))


def test_batch_reports_reasons_per_sample() -> None:
    s = _samples("paper-quad")
    r = estimate_batch("hybrid", load_vehicle("paper-quad"), None, BatchInputs.from_samples(*s))
    reasons = {r.reason(i) for i in range(len(r.t_s))}
    assert {None, RejectReason.NON_FINITE, RejectReason.OUT_OF_RANGE, RejectReason.NON_POSITIVE_DT} <= reasons
    assert RejectReason.GAP in reasons and RejectReason.STALE_ATTITUDE in reasons
    assert np.all(r.force_ned[~r.accepted] == 0.0)
    assert r.stats.rejected_inputs[RejectReason.BAD_QUATERNION] == 1 and r.stats.renormalised_quaternions == 1


def test_batch_rejects_unordered_streams() -> None:
    s = _samples("paper-quad")
    inp = BatchInputs.from_samples(*s)
    t = inp.imu_t_s.copy()
    t[300:] -= 5.0  # a reboot
    bad = dataclasses.replace(inp, imu_t_s=t)
    with pytest.raises(ValueError, match="split_at_reboots"):
        estimate_batch("hybrid", load_vehicle("paper-quad"), None, bad)
    with pytest.raises(ValueError, match="accel_b"):
        dataclasses.replace(inp, accel_b=inp.accel_b[:, :2])


def test_split_at_reboots() -> None:
    t = np.array([0.0, 0.1, 0.2, 0.16, 0.3, 0.05, 0.06, math.nan, 0.07, 0.01])
    # 0.16 is a small reorder (kept), 0.05 and 0.01 are reboots
    assert split_at_reboots(t, backwards_tol_s=0.05) == [slice(0, 5), slice(5, 9), slice(9, 10)]
    assert split_at_reboots(t, backwards_tol_s=0.1) == [slice(0, 5), slice(5, 10)]
    assert split_at_reboots(np.arange(5.0)) == [slice(0, 5)]


def test_linear_recurrence_matches_the_loop() -> None:
    rng = np.random.default_rng(11)
    for shape in ((5000,), (5000, 3)):
        dec = rng.uniform(0.0, 0.3, shape)
        dec[100] = 800.0  # exp(-800) underflows: must not break the prefix products
        b = rng.normal(size=(5000, 3))
        x = np.array([1.0, -2.0, 0.5])
        y = linear_recurrence(dec, b, x)
        ref = []
        for k in range(5000):
            x = np.exp(-dec[k]) * x + b[k]
            ref.append(x)
        np.testing.assert_allclose(y, ref, rtol=1e-11, atol=1e-11)


@pytest.mark.parametrize("k", [3.0, 50.0, 3000.0])
def test_lowpass_batch_matches_the_streaming_update(k: float) -> None:
    rng = np.random.default_rng(5)
    dt = rng.uniform(5e-4, 5e-3, 20000)  # irregular sample periods
    u = rng.normal(size=(20000, 3))
    y = lowpass_batch(k, dt, u, np.zeros(3))
    x = np.zeros(3)
    for i in range(20000):
        x = x + lowpass_alpha(k, dt[i]) * (u[i] - x)
    np.testing.assert_allclose(y[-1], x, rtol=1e-9, atol=1e-12)
