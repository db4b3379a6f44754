"""The in-flight thrust-model learner on synthetic data: scale and THR_MDL_FAC identified, reported, applied."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core import rotor_map
from companion.core.estimation import (
    CalibrationKind,
    CalibrationParams,
    HybridEstimator,
    ThrustLearningParams,
    ThrustModelLearner,
    ThrustScaleCalibrator,
)
from companion.core.estimation.thrust_learning import curve_mismatch
from companion.core.frames import G_M_S2

QUAD = load_vehicle("paper-quad")
T_ROT = QUAD.thrust_max_per_rotor_n
M = QUAD.mass_kg


def _thrust(outputs: np.ndarray, scale: float, fac: float) -> float:
    return float(T_ROT * scale * sum(rotor_map.rel_thrust(float(s), fac) for s in outputs))


def _flight(scale: float, fac: float, seconds: float, dt: float = 0.01, noise_frac: float = 0.0,
            seed: int = 0) -> list[tuple[float, np.ndarray]]:
    """(measured thrust N, outputs) at 100 Hz: hover at two weights, climbs and descents, attitude corrections."""
    rng = np.random.default_rng(seed)
    out = []
    n = round(seconds / dt)
    for k in range(n):
        t = k * dt
        base = 0.30 + 0.12 * math.sin(2 * math.pi * t / 7.0) + 0.05 * (1 if (t // 15) % 2 else 0)
        diff = 0.04 * math.sin(2 * math.pi * t / 1.3)
        s = np.array([base + diff, base - diff, base + 0.5 * diff, base - 0.5 * diff])
        T = _thrust(s, scale, fac) + noise_frac * M * G_M_S2 * rng.standard_normal()
        out.append((T, s))
    return out


@pytest.mark.parametrize(("scale", "fac"), [(1.1, 0.0), (0.9, 0.0), (1.0, 0.45), (1.12, 0.3)])
def test_learner_identifies_scale_and_curve(scale: float, fac: float) -> None:
    # GIVEN the vehicle file's curve (fac 0, scale 1) and rotors whose real curve differs
    lrn = ThrustModelLearner(ThrustLearningParams(), M, T_ROT, 1.0, 0.0)
    # WHEN a minute of varied flight is fitted
    for T, s in _flight(scale, fac, 60.0, noise_frac=0.005):
        lrn.update(0.01, T, s)
    fit = lrn.fit()
    assert fit is not None
    # THEN the curve is found: thrust within 1 % over the outputs flown, shape to 0.05
    assert curve_mismatch(fit.scale, fit.fac, scale, fac, 0.2, 0.5) < 0.01
    assert fit.fac == pytest.approx(fac, abs=0.05)
    assert fit.hover_sigma < 0.01 and fit.residual_frac < 0.02


def test_hover_only_finds_the_thrust_and_keeps_the_files_shape() -> None:
    # GIVEN hover at one output only (the shape is not observable)
    lrn = ThrustModelLearner(ThrustLearningParams(), M, T_ROT, 1.0, 0.2)
    s = np.full(4, 0.35)
    for _ in range(500):
        lrn.update(0.01, _thrust(s, 1.1, 0.2), s)
    fit = lrn.fit()
    assert fit is not None
    # THEN the thrust at that output is right and the shape stays near the file's (no wind-up)
    assert fit.scale * rotor_map.rel_thrust(0.35, fit.fac) == pytest.approx(1.1 * rotor_map.rel_thrust(0.35, 0.2),
                                                                            rel=2e-3)
    assert fit.fac == pytest.approx(0.2, abs=0.05)


def test_forgetting_follows_a_change() -> None:
    # GIVEN a fit of scale 1.0, then the rotors lose 10 % (a battery sagging, a damaged prop)
    p = ThrustLearningParams(forget_s=5.0)
    lrn = ThrustModelLearner(p, M, T_ROT, 1.0, 0.0)
    data = _flight(1.0, 0.0, 20.0) + _flight(0.9, 0.0, 30.0)
    for T, s in data:
        lrn.update(0.01, T, s)
    fit = lrn.fit()
    assert fit is not None
    assert curve_mismatch(fit.scale, fit.fac, 0.9, 0.0, 0.2, 0.5) < 0.01


def test_no_data_no_fit_and_bad_samples_ignored() -> None:
    lrn = ThrustModelLearner(ThrustLearningParams(), M, T_ROT, 1.0, 0.0)
    assert lrn.fit() is None
    lrn.update(0.01, math.nan, (0.3, 0.3, 0.3, 0.3))
    lrn.update(0.0, 5.0, (0.3, 0.3, 0.3, 0.3))
    assert lrn.fit() is None
    with pytest.raises(ValueError, match="mass_kg"):
        ThrustModelLearner(ThrustLearningParams(), 0.0, T_ROT, 1.0, 0.0)
    with pytest.raises(ValueError, match="forget_s"):
        ThrustLearningParams(forget_s=0.05)


def _calibrator_run(true_scale: float, gate: bool = True, seconds: float = 5.0) -> ThrustScaleCalibrator:
    """A hover at the true scale through the calibrator's learner, the modelled thrust from the file's curve."""
    cal = ThrustScaleCalibrator(CalibrationParams(), M, 1.0, thrust_max_per_rotor_n=T_ROT,
                                omega_max_rad_s=QUAD.omega_max_rad_s, fac=QUAD.thrust_model_factor)
    cal.learning_gate = gate
    for k, (T, s) in enumerate(_flight(true_scale, 0.0, seconds)):
        om = [QUAD.omega_from_output(float(x)) for x in s]
        t_model = _thrust(s, 1.0, 0.0)
        cal.learn(k * 0.01, 0.01, -T / M, 0.0, t_model, 1.0, om)
    return cal


def test_calibrator_reports_the_learned_model_and_offers_it() -> None:
    # GIVEN rotors 10 % stronger than the file, flown for 5 s
    cal = _calibrator_run(1.1)
    ev = [e for e in cal.events if e.kind is CalibrationKind.THRUST_MODEL]
    # THEN the error is reported within seconds, with its fit, and a confident model is offered
    assert ev and ev[0].t_s < 3.0
    assert ev[0].status.value == "thrust_scale_error"
    assert ev[0].thrust_model_factor is not None and ev[0].residual_n is not None and ev[0].scale_sigma is not None
    assert cal.due is not None
    assert curve_mismatch(cal.due.scale, cal.due.fac, 1.1, 0.0, 0.2, 0.5) < 0.01
    # WHEN the owner applies it THEN it is reported as applied and no longer offered
    fit = cal.due
    cal.model_applied(5.0, fit, 5.0)
    cal.set_model(fit.scale, fit.fac)
    assert cal.due is None and cal.events[-1].kind is CalibrationKind.THRUST_MODEL_APPLIED
    assert cal.status.value == "ok"


def test_calibrator_learns_nothing_with_the_gate_closed_or_a_right_model() -> None:
    assert _calibrator_run(1.1, gate=False).events == type(_calibrator_run(1.1).events)()
    cal = _calibrator_run(1.0)
    assert cal.due is None
    assert all(e.status.value == "ok" for e in cal.events)


def test_estimator_applies_a_thrust_model_to_its_allocation() -> None:
    est = HybridEstimator(QUAD)
    assert est.thrust_model == (1.0, QUAD.thrust_model_factor)
    est.set_thrust_model(1.1, 0.3)
    assert est.thrust_model == pytest.approx((1.1, 0.3))
    with pytest.raises(ValueError, match="within"):
        est.set_thrust_model(0.0, 0.3)
    with pytest.raises(ValueError, match="factor"):
        est.set_thrust_model(1.0, 1.5)


def test_simulated_hover_with_a_thrust_error_is_calibrated_then_a_push_is_a_contact() -> None:
    # GIVEN a hover in the simulator with rotors 10 % stronger than the vehicle file says, and a 1 N push later
    from companion.core.supervision.events import EventType
    from companion.evaluate.harness import Harness
    from sim.scenario import parse_scenario

    sc = parse_scenario({
        "name": "thrust-error-push", "duration_s": 9.0, "seed": 2,
        "initial": {"state": "hover", "pos_ned_m": [0.0, 0.0, -1.5]}, "physics": {"thrust_scale": 1.1},
        "imu": {"profile": "icm42688", "rate_hz": 250.0},
        "applied": [{"t_start_s": 5.5, "t_end_s": 8.5, "force_ned_n": [1.0, 0.0, 0.0], "ramp_s": 0.2}],
    })
    h = Harness(sc)
    cal: list = []
    h.output_listeners.append(lambda o: cal.extend(o.calibration))
    res = h.run()
    # THEN the error is reported within seconds and applied, with the scale right to 2 %
    found = [c for c in cal if c.kind is CalibrationKind.THRUST_MODEL and c.status.value == "thrust_scale_error"]
    assert found and found[0].t_s < 3.0
    applied = [c for c in cal if c.kind is CalibrationKind.THRUST_MODEL_APPLIED]
    assert applied and applied[0].thrust_scale == pytest.approx(1.1, rel=0.02)
    assert h.pipeline.estimator.thrust_model[0] == pytest.approx(1.1, rel=0.02)
    # AND afterwards the push is a contact, the only one, and nothing is a collision
    contacts = [e for e in res.events if e.type is EventType.CONTACT_START]
    assert len(contacts) == 1 and 5.5 <= contacts[0].t_s <= 6.5
    assert not any(e.type is EventType.COLLISION for e in res.events)


def test_report_policy_leaves_the_model_alone() -> None:
    from dataclasses import replace

    from companion.core.estimation import CalibrationApply
    from companion.core.pipeline import PipelineConfig
    from companion.evaluate.harness import Harness
    from sim.scenario import parse_scenario

    sc = parse_scenario({"name": "thrust-error", "duration_s": 4.0, "seed": 2,
                         "initial": {"state": "hover", "pos_ned_m": [0.0, 0.0, -1.5]},
                         "physics": {"thrust_scale": 1.1}})
    pc = PipelineConfig()
    ep = pc.estimator_params
    pc = replace(pc, estimator_params=replace(ep, calibration=replace(ep.calibration, apply=CalibrationApply.REPORT)))
    h = Harness(sc, pc)
    cal: list = []
    h.output_listeners.append(lambda o: cal.extend(o.calibration))
    h.run()
    assert any(c.kind is CalibrationKind.THRUST_MODEL for c in cal)
    assert not any(c.kind is CalibrationKind.THRUST_MODEL_APPLIED for c in cal)
    assert h.pipeline.estimator.thrust_model == (1.0, 0.0)


def test_a_new_curve_remaps_the_motor_lag_state_without_a_transient() -> None:
    # GIVEN a motor channel with lag, settled on outputs mapped through the file's curve
    from companion.core.estimation.inputs import InputChannel, MotorMap, motor_allocation

    veh = load_vehicle("x500-3kg")
    ch = InputChannel(motor_allocation(veh), veh.tau_up_s, veh.tau_down_s, lag=True, max_pending=8)
    ch.fac = veh.thrust_model_factor
    mm = MotorMap(veh)
    outs = (0.42, 0.38, 0.45, 0.40)
    cmd = mm.commands(outs)
    assert cmd is not None
    ch.push(0.0, cmd)
    ch.start(0.0)
    ch.advance(0.0, 1.0)
    # WHEN the curve changes (THR_MDL_FAC 0.65 -> 0.3) with the same outputs held
    ch.remap_curve(0.3, veh.omega_min_rad_s, veh.omega_max_rad_s)
    w = ch.advance(1.0, 1.001)
    # THEN the very next interval's wrench is the new curve's at those outputs: no motor-lag transient
    new = np.array([rotor_map.omega_from_output(s, 0.3, veh.omega_min_rad_s, veh.omega_max_rad_s) for s in outs])
    np.testing.assert_allclose(w, veh.allocation_matrix() @ new**2, rtol=1e-9, atol=1e-12)
    ch.remap_curve(0.3, veh.omega_min_rad_s, veh.omega_max_rad_s)  # idempotent (a shared channel)
    np.testing.assert_allclose(ch.advance(1.001, 1.002), w, rtol=1e-12)
