"""The safety envelope every setpoint passes through: tilt, thrust and rate
limits, and never a non-finite value.

Default tilt limit 35°: well inside PX4's failure detector (60° for 0.3 s) and
ArduPilot's crash check (30° of attitude *error* for 2 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

from companion.core.control.laws import attitude_thrust_from_force
from companion.core.frames import G_M_S2, Quat, Vec3
from companion.core.vehicle import VehicleParams


class EnvelopeClip(Enum):
    TILT = "tilt"
    THRUST_LOW = "thrust_low"
    THRUST_HIGH = "thrust_high"
    TILT_RATE = "tilt_rate"
    THRUST_RATE = "thrust_rate"
    NON_FINITE = "non_finite"  # the law produced NaN/Inf: the last good setpoint (or hover) is sent


@dataclass(frozen=True, slots=True)
class EnvelopeParams:
    tilt_max_deg: float = 35.0
    thrust_min_frac: float = 0.15  # of the weight: keep enough thrust for attitude control
    thrust_max_frac: float = 0.85  # of the vehicle's maximum thrust: keep headroom for the mixer
    tilt_rate_max_deg_s: float = 400.0  # change of the setpoint's thrust axis
    thrust_rate_max_frac_s: float = 8.0  # weights per second

    def __post_init__(self) -> None:
        for name in ("tilt_max_deg", "thrust_min_frac", "thrust_max_frac", "tilt_rate_max_deg_s",
                     "thrust_rate_max_frac_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"EnvelopeParams.{name} must be a finite number > 0, got {v!r}")
        if not self.tilt_max_deg < 80.0:
            raise ValueError("EnvelopeParams.tilt_max_deg must be below 80")
        if not self.thrust_max_frac <= 1.0:
            raise ValueError("EnvelopeParams.thrust_max_frac must be <= 1")


@dataclass(frozen=True, slots=True)
class AttitudeThrustSetpoint:
    """Ready for SET_ATTITUDE_TARGET: attitude (body-to-NED) and collective thrust."""

    t_s: float
    q_ned_b: Quat
    thrust_n: float
    thrust_norm: float  # 0..1 through the vehicle's output map (PX4 convention)
    clipped: tuple[EnvelopeClip, ...] = field(default=())


class Envelope:
    def __init__(self, vehicle: VehicleParams, params: EnvelopeParams | None = None) -> None:
        self.vehicle = vehicle
        self.p = params or EnvelopeParams()
        self.tmin = self.p.thrust_min_frac * vehicle.weight_n
        self.tmax = self.p.thrust_max_frac * vehicle.thrust_max_n
        self._last: AttitudeThrustSetpoint | None = None
        self._last_axis: Vec3 | None = None
        self._min_rate_dt_s = 0.0  # > 0: the next setpoint's rate limits count this long (not_flown)
        self.counts = {c: 0 for c in EnvelopeClip}

    def reset(self) -> None:
        self._last = None
        self._last_axis = None
        self._min_rate_dt_s = 0.0

    def not_flown(self, period_s: float) -> None:
        """The last setpoint was not flown (a monitor stream: the autopilot flies its own attitude and ignores
        it): the next one's rate limits count from ``period_s`` before it, as from a setpoint of the stream's
        schedule, however recently or long ago the last one was sent. So the first engaged setpoint does not
        depend on the phase of the monitor stream (a collision's tick comes between two scheduled ones, one IMU
        sample to a period or more after the last): its tilt and thrust change by one period's worth."""
        if not (math.isfinite(period_s) and period_s >= 0.0):
            raise ValueError(f"period_s must be a finite number >= 0, got {period_s!r}")
        self._min_rate_dt_s = period_s

    def apply(self, t_s: float, f_i_ned: Vec3, yaw_rad: float, q_now: Quat | None) -> AttitudeThrustSetpoint:
        clips: list[EnvelopeClip] = []
        fx, fy, fz = f_i_ned
        if q_now is not None:
            qn = math.sqrt(sum(c * c for c in q_now)) if all(math.isfinite(c) and abs(c) < 1e3 for c in q_now) else 0.0
            q_now = tuple(c / qn for c in q_now) if qn > 1e-6 else None  # type: ignore[assignment]
        if not all(math.isfinite(v) and abs(v) < 1e9 for v in (fx, fy, fz, yaw_rad)):
            return self._fallback(t_s, yaw_rad)
        # thrust axis: up component at least the minimum thrust, tilt within the limit
        up = max(-fz, self.tmin)
        fz = -up
        tan_max = math.tan(math.radians(self.p.tilt_max_deg))
        h = math.hypot(fx, fy)
        if h > up * tan_max:
            s = up * tan_max / h
            fx, fy = fx * s, fy * s
            clips.append(EnvelopeClip.TILT)
        # rate limit on the thrust axis direction
        n = math.sqrt(fx * fx + fy * fy + fz * fz)
        axis = (-fx / n, -fy / n, -fz / n)
        dt = t_s - self._last.t_s if self._last is not None else 0.0
        if self._min_rate_dt_s > 0.0:
            if dt > 0.0:
                dt = self._min_rate_dt_s
            self._min_rate_dt_s = 0.0
        if self._last_axis is not None and dt > 0.0:
            cosang = max(-1.0, min(1.0, sum(a * b for a, b in zip(axis, self._last_axis))))
            ang = math.acos(cosang)
            lim = math.radians(self.p.tilt_rate_max_deg_s) * dt
            if ang > lim:
                # turn by exactly ``lim`` towards the new axis, on the great circle through both (a chord
                # interpolation would turn by more than its fraction of ``ang`` past half-way)
                a = self._last_axis
                perp = (axis[0] - a[0] * cosang, axis[1] - a[1] * cosang, axis[2] - a[2] * cosang)
                pn = math.sqrt(perp[0] * perp[0] + perp[1] * perp[1] + perp[2] * perp[2])
                if pn > 1e-12:
                    cl, sl = math.cos(lim), math.sin(lim) / pn
                    turned = (a[0] * cl + perp[0] * sl, a[1] * cl + perp[1] * sl, a[2] * cl + perp[2] * sl)
                    tn = math.sqrt(turned[0] * turned[0] + turned[1] * turned[1] + turned[2] * turned[2])
                    axis = (turned[0] / tn, turned[1] / tn, turned[2] / tn)
                else:  # the opposite axis (cannot happen within the tilt limit): keep the last one
                    axis = a
                clips.append(EnvelopeClip.TILT_RATE)
        f_axis = (-axis[0] * n, -axis[1] * n, -axis[2] * n)
        try:
            q, thrust = attitude_thrust_from_force(f_axis, yaw_rad, q_now)
        except ValueError:
            return self._fallback(t_s, yaw_rad)
        if thrust < self.tmin:
            thrust = self.tmin
            clips.append(EnvelopeClip.THRUST_LOW)
        if thrust > self.tmax:
            thrust = self.tmax
            clips.append(EnvelopeClip.THRUST_HIGH)
        if self._last is not None and dt > 0.0:
            dmax = self.p.thrust_rate_max_frac_s * self.vehicle.weight_n * dt
            if abs(thrust - self._last.thrust_n) > dmax:
                thrust = self._last.thrust_n + math.copysign(dmax, thrust - self._last.thrust_n)
                clips.append(EnvelopeClip.THRUST_RATE)
        if not (all(math.isfinite(v) for v in q) and math.isfinite(thrust)):
            return self._fallback(t_s, yaw_rad)
        for c in clips:
            self.counts[c] += 1
        sp = AttitudeThrustSetpoint(t_s, q, thrust, self.vehicle.thrust_norm_from_n(thrust), tuple(clips))
        self._last = sp
        self._last_axis = axis
        return sp

    def _fallback(self, t_s: float, yaw_rad: float) -> AttitudeThrustSetpoint:
        self.counts[EnvelopeClip.NON_FINITE] += 1
        if self._last is not None:
            last = self._last
            sp = AttitudeThrustSetpoint(t_s, last.q_ned_b, last.thrust_n, last.thrust_norm, (EnvelopeClip.NON_FINITE,))
        else:
            yaw = yaw_rad if math.isfinite(yaw_rad) else 0.0
            q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            w = self.vehicle.mass_kg * G_M_S2
            sp = AttitudeThrustSetpoint(t_s, q, w, self.vehicle.thrust_norm_from_n(w), (EnvelopeClip.NON_FINITE,))
        self._last = sp
        # the next setpoint's tilt rate is limited from this one's axis (a first fallback is level)
        self._last_axis = _body_z(sp.q_ned_b)
        return sp

    def contains(self, sp: AttitudeThrustSetpoint, prev: AttitudeThrustSetpoint | None = None,
                 min_dt_s: float = 0.0) -> bool:
        """Is a setpoint inside the envelope (used by tests and by the daemon before sending)?

        With ``prev`` (the setpoint before it from the same envelope) the rate limits are checked too:
        the thrust axis turned by at most ``tilt_rate_max_deg_s`` and the thrust changed by at most
        ``thrust_rate_max_frac_s`` weights per second over the time between them (at least
        ``min_dt_s`` when ``prev`` was not flown: :meth:`not_flown`)."""
        w, x, y, z = sp.q_ned_b
        if not all(math.isfinite(v) for v in (w, x, y, z, sp.thrust_n, sp.thrust_norm, sp.t_s)):
            return False
        if abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) > 1e-6:
            return False
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (x * x + y * y)))))
        if not (tilt <= self.p.tilt_max_deg + 1e-6 and self.tmin - 1e-9 <= sp.thrust_n <= self.tmax + 1e-9
                and 0.0 <= sp.thrust_norm <= 1.0):
            return False
        if prev is None:
            return True
        dt = sp.t_s - prev.t_s
        if not dt > 0.0:
            return True  # the limits are per second: nothing to check between setpoints of the same time
        dt = max(dt, min_dt_s)
        a, b = _body_z(prev.q_ned_b), _body_z(sp.q_ned_b)
        ang = math.degrees(math.acos(max(-1.0, min(1.0, a[0] * b[0] + a[1] * b[1] + a[2] * b[2]))))
        return (ang <= self.p.tilt_rate_max_deg_s * dt * (1 + 1e-9) + 1e-6
                and abs(sp.thrust_n - prev.thrust_n)
                <= self.p.thrust_rate_max_frac_s * self.vehicle.weight_n * dt * (1 + 1e-9) + 1e-9)


def _body_z(q: Quat) -> Vec3:
    """Body z (the thrust axis, downwards) in NED of a unit quaternion: the third column of R."""
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
