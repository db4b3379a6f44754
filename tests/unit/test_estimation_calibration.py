"""Thrust-scale check: hover and landed windows detect, report (never absorb) a thrust-model error."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.estimation import (
    CalibrationKind,
    CalibrationParams,
    CalibrationStatus,
    EstimatorParams,
    HybridEstimator,
    WrenchEstimate,
    make_estimator,
)
from tests.unit.test_estimation_synth import Scenario, SynthData, at_rest, concat, run, simulate, step_fn

QUAD = load_vehicle("paper-quad")
G = 9.80665


@functools.cache
def _flight(scale: float, bias_z: float, landed_first: bool, hover_s: float = 2.3) -> SynthData:
    # steady hover: one RK4 step per 4 ms IMU sample is plenty
    hover = simulate(
        Scenario(
            QUAD,
            dt_s=4e-3,
            t_end_s=hover_s,
            true_thrust_scale=scale,
            accel_bias_b=(0.0, 0.0, bias_z),
            max_substep_s=4e-3,
        )
    )
    if not landed_first:
        return hover
    return concat(at_rest(QUAD, t_end_s=1.2, dt_s=4e-3, accel_bias_b=(0.0, 0.0, bias_z)), hover)


def _run(d: SynthData, **kw: object) -> tuple[HybridEstimator, list[WrenchEstimate]]:
    est = HybridEstimator(QUAD, EstimatorParams(**kw))  # type: ignore[arg-type]
    res = [r for r in run(est, d) if isinstance(r, WrenchEstimate)]
    return est, res


def test_thrust_scale_error_is_detected_and_reported() -> None:
    # GIVEN motors 10 % weaker than the model (the autopilot hovers by commanding 1/0.9 of the weight)
    d = _flight(0.9, 0.0, landed_first=False)
    est, res = _run(d)
    events = est.drain_events()
    scale_events = [e for e in events if e.kind is CalibrationKind.THRUST_SCALE]
    # THEN every completed hover window reports the scale ...
    assert len(scale_events) == 1  # 2.3 s of hover, 2 s windows
    for e in scale_events:
        assert e.thrust_scale == pytest.approx(0.9, rel=1e-3)
        assert e.status is CalibrationStatus.THRUST_SCALE_ERROR
        assert e.applied_scale == 1.0 and not e.landed_reference
        # the offset it explains: f_raw_b_z = -(s - 1) T_model, proportional to the modelled thrust
        assert e.force_offset_b_z_n == pytest.approx(0.1 * e.mean_thrust_n, rel=1e-3)
        assert e.mean_thrust_n == pytest.approx(QUAD.weight_n / 0.9, rel=1e-6)
    # ... the status rides on every estimate once known, and the estimate itself is not corrected
    assert res[-1].calibration is CalibrationStatus.THRUST_SCALE_ERROR
    assert res[0].calibration is CalibrationStatus.UNKNOWN
    assert res[-1].force_ned[2] == pytest.approx(0.1 * QUAD.weight_n / 0.9, rel=1e-3)
    assert est.thrust_scale_estimate == pytest.approx(0.9, rel=1e-3)
    assert est.drain_events() == []  # drained


def test_correct_thrust_model_is_ok() -> None:
    est, res = _run(_flight(1.0, 0.0, landed_first=False))
    ev = [e for e in est.drain_events() if e.kind is CalibrationKind.THRUST_SCALE]
    assert ev and all(e.status is CalibrationStatus.OK for e in ev)
    assert ev[-1].thrust_scale == pytest.approx(1.0, abs=1e-3)
    assert res[-1].calibration is CalibrationStatus.OK


def test_landed_window_separates_an_accelerometer_offset_from_the_thrust_scale() -> None:
    # GIVEN a 0.3 m/s^2 body-z accelerometer offset on top of the 10 % thrust error
    bias = 0.3
    # (motor_lag off: the spliced data jumps from stopped rotors to hover, which a real take-off cannot)
    est_l, _ = _run(_flight(0.9, bias, landed_first=True), motor_lag=False)
    ev = est_l.drain_events()
    landed = [e for e in ev if e.kind is CalibrationKind.ACCEL_OFFSET]
    scale = [e for e in ev if e.kind is CalibrationKind.THRUST_SCALE]
    # THEN the landed window measures m b_z ...
    assert landed and landed[0].accel_offset_n == pytest.approx(QUAD.mass_kg * bias, rel=1e-6)
    # ... and the hover windows, corrected by it, still find the true scale
    assert scale and scale[-1].landed_reference
    assert scale[-1].thrust_scale == pytest.approx(0.9, rel=1e-3)
    # WHEN there was no landed window THEN the offset biases the scale: (g - b) / g x 0.9
    est_n, _ = _run(_flight(0.9, bias, landed_first=False))
    s_n = [e for e in est_n.drain_events() if e.kind is CalibrationKind.THRUST_SCALE][-1]
    assert s_n.thrust_scale == pytest.approx(0.9 * (G - bias) / G, rel=1e-3)


def test_applying_the_reported_scale() -> None:
    # GIVEN the scale the check reported, applied explicitly
    est, res = _run(_flight(0.9, 0.0, landed_first=False), thrust_scale=0.9)
    ev = [e for e in est.drain_events() if e.kind is CalibrationKind.THRUST_SCALE]
    # THEN hover reads no external force and the check is satisfied
    assert res[-1].force_ned == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    assert ev[-1].status is CalibrationStatus.OK
    assert ev[-1].applied_scale == 0.9
    assert ev[-1].relative_scale == pytest.approx(1.0, abs=1e-3)
    assert ev[-1].thrust_scale == pytest.approx(0.9, rel=1e-3)


def test_no_window_while_accelerating_or_disabled() -> None:
    d = simulate(Scenario(QUAD, dt_s=4e-3, t_end_s=2.2, f_ext_ned=step_fn(0.05, (1.0, 0.0, 0.0)), max_substep_s=2e-3))
    est = make_estimator("hybrid", QUAD)
    run(est, d)
    assert est.drain_events() == []  # pushed sideways at 1.8 m/s^2 the whole time: never "hover"
    est = make_estimator("hybrid", QUAD, EstimatorParams(calibration=CalibrationParams(enabled=False)))
    run(est, _flight(0.9, 0.0, landed_first=False))
    assert est.drain_events() == [] and est.thrust_scale_estimate is None


def test_reset_aborts_a_window_but_keeps_the_status() -> None:
    d = _flight(0.9, 0.0, landed_first=False)
    est = make_estimator("hybrid", QUAD)
    run(est, d)
    status = est.calibration_status
    est.reset()
    assert est.calibration_status is status is CalibrationStatus.THRUST_SCALE_ERROR
    assert np.isfinite(est.thrust_scale_estimate or np.nan)
