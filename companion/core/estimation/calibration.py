"""Thrust-scale check from hover (and landed) phases, and the in-flight thrust-model learner; reports, applies nothing.

A wrong thrust model ``T_true = s T_model`` puts a body-z force offset
``f_raw_b_z = m a_b_z + T_model = -(s - 1) T_model`` into the hybrid force
(11) in steady flight: an offset proportional to thrust (docs/THEORY.md, "Rotor
output map and input wrench"). In a hover window (not accelerating, slow rates, small tilt, thrust
near the weight) with no external force, the thrust the accelerometer sees is
``T_meas = -m a_b_z + c`` and ``s = T_meas / T_model``.

``c`` is the thrust-independent part, i.e. ``m`` times a body-z accelerometer
offset ``b_z``. At rest on the ground the accelerometer reads
``-g R^T e3 + b`` whatever the motors do, so a landed window (at rest, thrust
well below the weight) measures ``c = m (a_b + g R^T e3)_z``. Without a landed
window ``c = 0``. A steady external force in hover (a payload, a push) looks
exactly like a scale error; that is why this only reports.

The calibrator also runs the in-flight learner of the rotor curve
(:mod:`companion.core.estimation.thrust_learning`) on the same sub-sampled stream, while its
gate (:attr:`ThrustScaleCalibrator.learning_gate`, kept by the pipeline: airborne, no contact of
the flight's own) is open. It reports (THRUST_MODEL events) and offers a confident fit as
:attr:`ThrustScaleCalibrator.due`; applying it is the owner's explicit act
(``StreamingEstimator.set_thrust_model``, by the pipeline under ``CalibrationParams.apply``),
which this calibrator then reports as THRUST_MODEL_APPLIED and logs.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Sequence
from enum import Enum

from companion.core import rotor_map
from companion.core.estimation.enums import CalibrationKind, CalibrationStatus
from companion.core.estimation.outputs import CalibrationEvent
from companion.core.estimation.params import CalibrationParams
from companion.core.estimation.thrust_learning import ThrustModelFit, ThrustModelLearner, curve_mismatch
from companion.core.frames import G_M_S2, Mat3, Vec3

log = logging.getLogger(__name__)
OPERATING_RANGE = (0.7, 1.3)  # of the recent mean output: where a learned curve must agree with the applied one
# a difference this many times apply_min_change is applied without waiting apply_confirm_s (gusts make the fit
# wander by about apply_min_change, not by several times it)
LARGE_CHANGE_RATIO = 2.0
# the learner's fit (and whether it differs from the applied model) is judged this often; its data enter at every
# sub-sampled step. A tenth of a second is the learner's own low-pass time constant (ThrustLearningParams.lowpass_s)
FIT_PERIOD_S = 0.1


class _Phase(Enum):
    NONE = 0
    HOVER = 1
    LANDED = 2


class ThrustScaleCalibrator:
    """Phase detector and window accumulator; time is an argument, events queue up until drained."""

    def __init__(self, params: CalibrationParams, mass_kg: float, applied_scale: float,
                 thrust_max_per_rotor_n: float | None = None, omega_max_rad_s: float | None = None,
                 fac: float = 0.0) -> None:
        """``thrust_max_per_rotor_n`` / ``omega_max_rad_s`` (the vehicle file's) enable the thrust-model learner
        (motor outputs known); ``fac`` is the file's THR_MDL_FAC."""
        self.params = params
        lp = params.learning
        self.learner: ThrustModelLearner | None = None
        if lp.enabled and thrust_max_per_rotor_n is not None and omega_max_rad_s is not None:
            self.learner = ThrustModelLearner(lp, mass_kg, thrust_max_per_rotor_n, applied_scale, fac)
        self._om_max = omega_max_rad_s if omega_max_rad_s is not None else 1.0
        self.applied_fac = fac
        self.learning_gate = False  # the owner (the pipeline) opens it while the force cannot be a contact
        self.due: ThrustModelFit | None = None  # a confident fit that differs from the applied model
        self.steady = False  # the phase detector's "still" (not accelerating, slow rates, level): apply then
        self._gate_t = -math.inf  # when the gate (and the sample checks) last opened
        self._gated = False
        self._last_apply_t = -math.inf
        self._differs_since = -1.0  # since when the learned model has differed from the applied one (< 0: not)
        self._last_report_t = -math.inf
        self._fit_t = -math.inf  # the learner's fit was last judged then (every FIT_PERIOD_S)
        self._found = False  # a confident fit has been reported
        self._cos_learn = math.cos(lp.max_tilt_rad)
        self._s_mean = 0.0  # low-passed mean output
        self._m = mass_kg
        self._weight = mass_kg * G_M_S2
        self._applied = applied_scale
        self._cos_tilt = math.cos(params.max_tilt_rad)
        self._acc2 = params.max_accel_m_s2**2
        self._rate2 = params.max_rate_rad_s**2
        self._speed2 = params.max_speed_m_s**2
        self.status = CalibrationStatus.UNKNOWN
        self.thrust_scale: float | None = None  # last absolute estimate
        self.accel_offset_n = 0.0
        self.landed_reference = False
        self.events: deque[CalibrationEvent] = deque(maxlen=256)
        self._smooth: list[float] | None = None  # r''_ned (3), gyro_b (3)
        self._phase = _Phase.NONE
        self._t0 = 0.0
        self._sum_dt = 0.0
        self._sum_thrust = 0.0
        self._sum_meas = 0.0  # hover: -m a_b_z; landed: m (a_b + g R^T e3)_z
        self._n = 0

    def reset_phase(self) -> None:
        """Abort a running window (the estimator reset); keeps status, the landed reference and the learner's
        fit (its uncommitted samples are dropped)."""
        self._smooth = None
        self._phase = _Phase.NONE
        self.steady = False
        self._clear()
        if self.learner is not None:
            self.learner.restart_filter()
            self._gated = False
            self.due = None
            self._differs_since = -1.0

    def _clear(self) -> None:
        self._sum_dt = self._sum_thrust = self._sum_meas = 0.0
        self._n = 0

    @property
    def applied_scale(self) -> float:
        return self._applied

    def learn(self, t_s: float, dt_s: float, a_b_z: float, drag_b_z: float, thrust_n: float, r22: float,
              omegas: Sequence[float]) -> None:
        """One sub-sampled step of the thrust-model learner: body-z specific force at the centre of mass,
        modelled body-z drag (N), modelled thrust (N, the applied model), ``r22 = R[2, 2]``, the modelled
        (lagged) rotor speeds."""
        learner = self.learner
        if learner is None:
            return
        lp = self.params.learning
        ratio = thrust_n / self._weight
        ok = self.learning_gate and lp.min_thrust_ratio <= ratio <= lp.max_thrust_ratio and r22 > self._cos_learn
        if not ok:
            self.due = None
            self._differs_since = -1.0
            if self._gated:
                self._gated = False
                learner.restart_filter()
            return
        if not self._gated:
            self._gated = True
            self._gate_t = t_s
        if t_s - self._gate_t < lp.settle_s:
            return
        # the outputs behind the modelled speeds, through the curve now applied (rotor_map, inverted)
        om_max = self._om_max
        fac = self.applied_fac
        outs = [rotor_map.output_from_omega(om, fac, om_max) for om in omegas]
        # T = -m a_z + f_drag_z + c  (c: m x the landed body-z accelerometer offset)
        learner.update(dt_s, -self._m * a_b_z + drag_b_z + self.accel_offset_n, outs)
        al = -math.expm1(-dt_s / lp.lowpass_s)
        self._s_mean += al * (sum(outs) / len(outs) - self._s_mean) if outs else 0.0
        if t_s - self._fit_t < FIT_PERIOD_S:
            return  # the fit is judged at FIT_PERIOD_S; what it decided (due or not) holds meanwhile
        self._fit_t = t_s
        fit = learner.fit()
        if fit is None or fit.data_s < lp.apply_min_data_s or not fit.hover_sigma <= lp.apply_max_sigma:
            return
        s_hi = min(1.0, OPERATING_RANGE[1] * self._s_mean)
        s_lo = min(s_hi, OPERATING_RANGE[0] * self._s_mean)
        change = curve_mismatch(fit.scale, fit.fac, self._applied, self.applied_fac, s_lo, s_hi)
        first = not self._found
        if first or t_s - self._last_report_t >= lp.report_period_s:
            self._found = True
            self._last_report_t = t_s
            ok_fit = change <= self.params.scale_tolerance
            self.status = CalibrationStatus.OK if ok_fit else CalibrationStatus.THRUST_SCALE_ERROR
            self.thrust_scale = fit.scale
            self.events.append(self._model_event(t_s, CalibrationKind.THRUST_MODEL, fit, thrust_n))
        # offered once the difference has held for apply_confirm_s (a gust's slow vertical force is no model)
        if change > lp.apply_min_change:
            if self._differs_since < 0.0:
                self._differs_since = t_s
        else:
            self._differs_since = -1.0
        confirmed = self._differs_since >= 0.0 and (t_s - self._differs_since >= lp.apply_confirm_s
                                                    or change > LARGE_CHANGE_RATIO * lp.apply_min_change)
        if confirmed and t_s - self._last_apply_t >= lp.apply_period_s:
            self.due = fit
        else:
            self.due = None

    def set_model(self, scale: float, fac: float) -> None:
        """The rotor model the owner now uses (the learner inverts the modelled speeds through it)."""
        self._applied = scale
        self.applied_fac = fac
        self._phase = _Phase.NONE  # a hover window spanning the change would mix two models
        self._clear()

    def model_applied(self, t_s: float, fit: ThrustModelFit, thrust_n: float) -> None:
        """The owner applies ``fit`` now: report (and log) it; it is no longer due."""
        self.due = None
        self._differs_since = -1.0
        self._last_apply_t = t_s
        self.status = CalibrationStatus.OK
        log.info("thrust model applied at t=%.3f s: scale %.4f (+-%.4f), THR_MDL_FAC %.3f (+-%.3f), "
                 "residual %.3f N", t_s, fit.scale, fit.scale_sigma, fit.fac, fit.fac_sigma,
                 fit.residual_frac * self._weight)
        self.events.append(self._model_event(t_s, CalibrationKind.THRUST_MODEL_APPLIED, fit, thrust_n))

    def _model_event(self, t_s: float, kind: CalibrationKind, fit: ThrustModelFit, thrust_n: float) -> CalibrationEvent:
        return CalibrationEvent(
            t_s=t_s, kind=kind, status=self.status, duration_s=fit.data_s, n_samples=fit.n_samples,
            thrust_scale=fit.scale, relative_scale=fit.scale / self._applied, applied_scale=self._applied,
            mean_thrust_n=thrust_n, force_offset_b_z_n=math.nan, accel_offset_n=self.accel_offset_n,
            landed_reference=self.landed_reference, thrust_model_factor=fit.fac, scale_sigma=fit.scale_sigma,
            fac_sigma=fit.fac_sigma, residual_n=fit.residual_frac * self._weight)

    def update(
        self, t_s: float, dt_s: float, a_b: Vec3, gyro_b: Vec3, R: Mat3, thrust_n: float, speed2: float | None
    ) -> None:
        """One accepted sample: centre-of-mass specific force, rates, attitude, modelled thrust (scale applied)."""
        ax, ay, az = a_b
        gx, gy, gz = gyro_b
        acc_x = R[0] * ax + R[1] * ay + R[2] * az
        acc_y = R[3] * ax + R[4] * ay + R[5] * az
        acc_z = R[6] * ax + R[7] * ay + R[8] * az + G_M_S2
        sm = self._smooth
        if sm is None:
            self._smooth = [acc_x, acc_y, acc_z, gx, gy, gz]
            return
        al = -math.expm1(-dt_s / self.params.smoothing_s)
        sm[0] += al * (acc_x - sm[0])
        sm[1] += al * (acc_y - sm[1])
        sm[2] += al * (acc_z - sm[2])
        sm[3] += al * (gx - sm[3])
        sm[4] += al * (gy - sm[4])
        sm[5] += al * (gz - sm[5])
        p = self.params
        still = (
            sm[0] * sm[0] + sm[1] * sm[1] + sm[2] * sm[2] < self._acc2
            and sm[3] * sm[3] + sm[4] * sm[4] + sm[5] * sm[5] < self._rate2
            and R[8] > self._cos_tilt
            and (speed2 is None or speed2 < self._speed2)
        )
        self.steady = still
        ratio = thrust_n / self._weight
        if still and p.min_hover_thrust_ratio <= ratio <= p.max_hover_thrust_ratio:
            phase = _Phase.HOVER
            meas = -self._m * az
        elif still and ratio <= p.max_landed_thrust_ratio:
            phase = _Phase.LANDED
            meas = self._m * (az + G_M_S2 * R[8])
        else:
            phase = _Phase.NONE
            meas = 0.0
        if phase is not self._phase:
            self._phase = phase
            self._clear()
            self._t0 = t_s
        if phase is _Phase.NONE:
            return
        self._sum_dt += dt_s
        self._sum_thrust += thrust_n * dt_s
        self._sum_meas += meas * dt_s
        self._n += 1
        window = p.hover_window_s if phase is _Phase.HOVER else p.landed_window_s
        if self._sum_dt >= window:
            self._finish(t_s, phase)
            self._clear()
            self._t0 = t_s

    def _finish(self, t_s: float, phase: _Phase) -> None:
        T = self._sum_thrust / self._sum_dt
        meas = self._sum_meas / self._sum_dt
        if phase is _Phase.LANDED:
            self.accel_offset_n = meas
            self.landed_reference = True
            self.events.append(
                CalibrationEvent(
                    t_s=t_s,
                    kind=CalibrationKind.ACCEL_OFFSET,
                    status=self.status,
                    duration_s=self._sum_dt,
                    n_samples=self._n,
                    thrust_scale=1.0,
                    relative_scale=1.0,
                    applied_scale=self._applied,
                    mean_thrust_n=T,
                    force_offset_b_z_n=meas,
                    accel_offset_n=meas,
                    landed_reference=True,
                )
            )
            return
        rel = (meas + self.accel_offset_n) / T
        ok = abs(rel - 1.0) <= self.params.scale_tolerance
        self.status = CalibrationStatus.OK if ok else CalibrationStatus.THRUST_SCALE_ERROR
        self.thrust_scale = rel * self._applied
        self.events.append(
            CalibrationEvent(
                t_s=t_s,
                kind=CalibrationKind.THRUST_SCALE,
                status=self.status,
                duration_s=self._sum_dt,
                n_samples=self._n,
                thrust_scale=self.thrust_scale,
                relative_scale=rel,
                applied_scale=self._applied,
                mean_thrust_n=T,
                force_offset_b_z_n=T - meas,  # mean of m a_b_z + T_model: the hybrid's body-z offset
                accel_offset_n=self.accel_offset_n,
                landed_reference=self.landed_reference,
            )
        )
