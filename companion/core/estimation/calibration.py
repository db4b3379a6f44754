"""Thrust-scale check from hover (and landed) phases; reports, never silently absorbs.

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
"""

from __future__ import annotations

import math
from collections import deque
from enum import Enum

from companion.core.estimation.enums import CalibrationKind, CalibrationStatus
from companion.core.estimation.outputs import CalibrationEvent
from companion.core.estimation.params import CalibrationParams
from companion.core.frames import G_M_S2, Mat3, Vec3


class _Phase(Enum):
    NONE = 0
    HOVER = 1
    LANDED = 2


class ThrustScaleCalibrator:
    """Phase detector and window accumulator; time is an argument, events queue up until drained."""

    def __init__(self, params: CalibrationParams, mass_kg: float, applied_scale: float) -> None:
        self.params = params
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
        """Abort a running window (the estimator reset); keeps status and the landed reference."""
        self._smooth = None
        self._phase = _Phase.NONE
        self._clear()

    def _clear(self) -> None:
        self._sum_dt = self._sum_thrust = self._sum_meas = 0.0
        self._n = 0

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
