"""Momentum observer (7)-(9), acceleration-based (10), Kalman filter; the factory and protocol."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.estimation import (
    AccelerationEstimator,
    CalibrationParams,
    EstimatorKind,
    EstimatorParams,
    HybridEstimator,
    KalmanEstimator,
    KalmanParams,
    MomentumEstimator,
    RejectReason,
    WrenchEstimate,
    WrenchEstimator,
    make_estimator,
    parse_kind,
)
from tests.unit.test_estimation_synth import Scenario, SynthData, run, simulate, step_fn

QUAD = load_vehicle("paper-quad")
F_STEP = (1.0, -0.5, 0.3)
M_STEP = (0.02, -0.01, 0.005)
T0 = 0.1
NO_CAL = CalibrationParams(enabled=False)


@functools.cache
def _data(t_end: float = 1.2) -> SynthData:
    return simulate(
        Scenario(
            QUAD, dt_s=1e-3, t_end_s=t_end, f_ext_ned=step_fn(T0, F_STEP), m_ext_b=step_fn(T0, M_STEP), motor_lag=True
        )
    )


def _est(results: list[object]) -> list[WrenchEstimate]:
    return [r for r in results if isinstance(r, WrenchEstimate)]


@pytest.mark.parametrize("position_every", [1, 3, 7])
def test_momentum_observer_step_response(position_every: int) -> None:
    # GIVEN velocity at the IMU rate, or every 3rd / 7th IMU sample (as LOCAL_POSITION_NED often is)
    d = _data()
    est = MomentumEstimator(QUAD, EstimatorParams(calibration=NO_CAL))
    res = run(est, d, position_every=position_every)
    # THEN no step is rejected (velocity stays fresh) ...
    assert est.stats.rejected_total == 0
    r = _est(res)
    t = np.array([x.t_s for x in r])
    f = np.array([x.force_ned for x in r])
    m = np.array([x.torque_b for x in r])
    # ... the force is a first-order lag of the true force (updated at the velocity samples) ...
    t_upd = d.t[::position_every]
    t_last = t_upd[np.searchsorted(t_upd, t, side="right") - 1]  # time of the velocity sample in use
    lag = np.where(t_last > T0, -np.expm1(-10.0 * (t_last - T0)), 0.0)[:, None]
    np.testing.assert_allclose(f, lag * np.array(F_STEP), atol=0.01 * max(abs(x) for x in F_STEP))
    # (the drag term uses the held velocity, up to position_every - 1 ms old while the vehicle accelerates)
    np.testing.assert_allclose(f[-1], lag[-1] * np.array(F_STEP), atol=1e-4 * position_every)
    # ... and the torque is the hybrid's (the same body-axes momentum observer)
    hyb = _est(run(HybridEstimator(QUAD, EstimatorParams(calibration=NO_CAL)), d))
    np.testing.assert_allclose(m, np.array([x.torque_b for x in hyb]), atol=1e-15)


def test_momentum_observer_rejects_without_velocity() -> None:
    d = _data(0.2)
    est = MomentumEstimator(QUAD)
    res = [est.step(s) if k == "imu" else est.push(s) for k, s in d.samples() if k != "position"]  # type: ignore[arg-type]
    assert not _est(res)
    assert est.stats.rejected_steps[RejectReason.STALE_VELOCITY] == len(d.t)


def test_acceleration_estimator_steady_state() -> None:
    # GIVEN a constant external wrench WHEN the vehicle has settled THEN (10) recovers it exactly
    d = simulate(
        Scenario(
            dataclasses.replace(QUAD, drag_lin_b=np.zeros(3)),
            dt_s=1e-3,
            t_end_s=1.0,
            f_ext_ned=step_fn(T0, (0.0, 0.0, 0.4)),  # vertical: the vehicle accelerates without turning
            m_ext_b=step_fn(T0, M_STEP),
            motor_lag=True,
        )
    )
    est = AccelerationEstimator(d.vehicle, EstimatorParams(k_i_force_rad_s=25, k_i_torque_rad_s=25, calibration=NO_CAL))
    r = _est(run(est, d))[-1]  # 22 time constants after the step
    np.testing.assert_allclose(r.force_ned, (0.0, 0.0, 0.4), atol=2e-5)  # 5e-5 of the force
    np.testing.assert_allclose(r.torque_b, M_STEP, atol=1e-6)  # 5e-5 of the torque


def test_acceleration_estimator_lags_differently_from_the_hybrid() -> None:
    # The paper's point: filtering only nu' lets the control wrench through unfiltered.
    d = _data(0.6)
    acc = np.array([x.torque_b for x in _est(run(AccelerationEstimator(QUAD, EstimatorParams(calibration=NO_CAL)), d))])
    hyb = np.array([x.torque_b for x in _est(run(HybridEstimator(QUAD, EstimatorParams(calibration=NO_CAL)), d))])
    lag = np.where(d.t > T0, -np.expm1(-12.0 * (d.t - T0)), 0.0)[:, None] * np.array(M_STEP)
    assert np.abs(hyb - lag).max() < 1e-8
    assert np.abs(acc - lag).max() > 1e-3


def test_kalman_converges_and_reports_a_covariance() -> None:
    d = _data()
    est = KalmanEstimator(QUAD, EstimatorParams(calibration=NO_CAL))
    r = _est(run(est, d))
    assert est.stats.rejected_total == 0
    last = r[-1]
    # steady state: the true wrench
    np.testing.assert_allclose(last.force_ned, F_STEP, atol=2e-3)
    np.testing.assert_allclose(last.torque_b, M_STEP, atol=1e-4)
    # the covariance: (6, 6), symmetric, positive definite, read-only, and tighter than at the start
    cov = last.covariance
    assert cov is not None and cov.shape == (6, 6) and not cov.flags.writeable
    np.testing.assert_allclose(cov, cov.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert r[0].covariance is not None
    assert np.all(np.diag(cov) < 0.01 * np.diag(r[0].covariance))
    # the 1-sigma force band ~ the design: P = sqrt(q R_c) = w (m s_a)^2 (random walk seen directly);
    # velocity fusion tightens it a little
    kp = KalmanParams()
    sigma_design = QUAD.mass_kg * kp.accel_noise_m_s2_rthz * np.sqrt(10.0)
    assert np.sqrt(cov[0, 0]) == pytest.approx(sigma_design, rel=0.2)


def test_kalman_torque_bandwidth_follows_its_parameter() -> None:
    d = _data(0.6)
    t90 = {}
    for bw in (6.0, 24.0):
        p = EstimatorParams(kalman=KalmanParams(torque_bandwidth_rad_s=bw), calibration=NO_CAL)
        r = _est(run(KalmanEstimator(QUAD, p), d))
        m = np.array([x.torque_b[0] for x in r])
        t = np.array([x.t_s for x in r])
        t90[bw] = t[np.argmax(m > 0.9 * M_STEP[0])] - T0
    # a second-order response: the rise time scales with 1 / bandwidth
    assert t90[6.0] / t90[24.0] == pytest.approx(4.0, rel=0.25)


def test_kalman_fuses_velocity() -> None:
    d = _data(0.6)
    p = EstimatorParams(calibration=NO_CAL)
    with_v = _est(run(KalmanEstimator(QUAD, p), d))
    no_v_est = KalmanEstimator(QUAD, p)
    no_v = _est([no_v_est.step(s) if k == "imu" else no_v_est.push(s) for k, s in d.samples() if k != "position"])  # type: ignore[arg-type]
    assert with_v[-1].covariance is not None and no_v[-1].covariance is not None
    assert with_v[-1].covariance[0, 0] < no_v[-1].covariance[0, 0]  # velocity adds information on the force


@pytest.mark.parametrize("kind", list(EstimatorKind))
def test_all_kinds_agree_in_steady_state(kind: EstimatorKind) -> None:
    d = _data()
    est = make_estimator(kind, QUAD, EstimatorParams(calibration=NO_CAL))
    assert isinstance(est, WrenchEstimator)
    assert est.kind is kind
    r = _est(run(est, d))[-1]
    assert r.kind is kind and r.valid
    np.testing.assert_allclose(r.force_ned, F_STEP, atol=0.015)  # the acceleration form still lags drag
    np.testing.assert_allclose(r.torque_b, M_STEP, atol=2e-4)


def test_factory_parses_kinds() -> None:
    assert parse_kind("Hybrid") is EstimatorKind.HYBRID
    assert parse_kind(EstimatorKind.KALMAN) is EstimatorKind.KALMAN
    assert isinstance(make_estimator("momentum", QUAD), MomentumEstimator)
    with pytest.raises(ValueError, match="hybrid, momentum, acceleration, kalman"):
        make_estimator("ekf", QUAD)
    with pytest.raises(TypeError):
        make_estimator("hybrid", "paper-quad")  # type: ignore[arg-type]
