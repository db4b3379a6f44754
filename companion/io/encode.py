"""Outgoing MAVLink: SET_ATTITUDE_TARGET from a :class:`SetpointCommand`, behind a safety check,
and the few commands the daemon sends (PARAM_SET, DO_SET_MODE, SET_MESSAGE_INTERVAL).

SET_ATTITUDE_TARGET, two forms:

* attitude: type_mask 0b0000_0111 (body rates ignored), the unit quaternion of
  ``cmd.q_ned_b`` with ``w >= 0``;
* body rates (``cmd.rates_b`` set): type_mask 0b1000_0000 (attitude ignored) and an
  all-zero quaternion, as MAVSDK's AttitudeRate sends it (neither PX4 nor ArduPilot reads q then).

The thrust field: PX4, and ArduPilot with GUID_OPTIONS bit 3 (8) set, read normalised
collective thrust, ``cmd.thrust_norm``. ArduPilot GUIDED with bit 3 clear reads a climb-rate
command: 0.5 holds altitude, 1 climbs at WPNAV_SPEED_UP, 0 descends at WPNAV_SPEED_DN, so
``thrust = 0.5 + climb / (2 up)`` (climb >= 0) or ``0.5 + climb / (2 down)``, saturated to [0, 1]
as the autopilot saturates the climb rate itself.

Safety, on every message: every number of the command finite, the quaternion unit (within
``QUAT_NORM_TOL``: a larger error is a controller bug, not rounding), the tilt (angle between
body z and NED z) within ``tilt_max_deg``, normalised thrust in [0, 1], body rates within
``max_rate_rad_s``. Anything else raises :class:`UnsafeSetpoint` and nothing is built:
attitude is never clamped into the envelope silently.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

from companion.core.control.command import SetpointCommand
from companion.link._mav import MAVLink, mav
from companion.link.modes import (
    FLAG_CUSTOM,
    AutopilotKind,
    CopterMode,
    Px4AutoSubMode,
    Px4MainMode,
    px4_custom_mode,
)

TYPE_MASK_ATTITUDE = 0b0000_0111  # ignore the three body rates: fly the quaternion
TYPE_MASK_RATES = 0b1000_0000  # ignore the attitude: fly the body rates
QUAT_NORM_TOL = 1e-3  # |q| - 1 allowed before normalising
DEFAULT_MAX_RATE_RAD_S = 10.0  # ~570 deg/s: beyond any reflex this companion commands
PARAM_ID_LEN = 16


class UnsafeSetpoint(ValueError):
    """A setpoint outside the safety envelope or with a non-finite field; never sent. The message says why."""


def _finite(name: str, v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise UnsafeSetpoint(f"{name} not a number: {v!r}") from None
    if not math.isfinite(f):
        raise UnsafeSetpoint(f"{name} not finite: {v!r}")
    return f


def _components(name: str, v: Any, n: int) -> tuple[Any, ...]:
    try:
        t = tuple(v)
    except TypeError:
        raise UnsafeSetpoint(f"{name} is not a vector") from None
    if len(t) != n:
        raise UnsafeSetpoint(f"{name} must have {n} components, has {len(t)}")
    return t


@dataclass(frozen=True, slots=True)
class SetpointEncoder:
    """The fixed parameters of one link's SET_ATTITUDE_TARGET stream."""

    autopilot: AutopilotKind
    target_system: int
    target_component: int
    tilt_max_deg: float  # the companion's own envelope, at most the autopilot's (MPC_TILTMAX_AIR / ANGLE_MAX)
    thrust_is_climb_rate: bool = False  # ArduPilot GUIDED with GUID_OPTIONS bit 3 clear
    climb_up_m_s: float = 2.5  # WPNAV_SPEED_UP / 100: the climb rate at thrust 1
    climb_down_m_s: float = 1.5  # WPNAV_SPEED_DN / 100: the descent rate at thrust 0
    max_rate_rad_s: float = DEFAULT_MAX_RATE_RAD_S

    def __post_init__(self) -> None:
        if not (0 <= self.target_system <= 255 and 0 <= self.target_component <= 255):
            raise ValueError("target system and component must be 0..255")
        if not (math.isfinite(self.tilt_max_deg) and 0.0 < self.tilt_max_deg <= 90.0):
            raise ValueError(f"tilt_max_deg must be in (0, 90], got {self.tilt_max_deg}")
        if self.thrust_is_climb_rate and self.autopilot is not AutopilotKind.ARDUPILOT:
            raise ValueError("only ArduPilot reads the thrust field as a climb rate")
        for name, v in (("climb_up_m_s", self.climb_up_m_s), ("climb_down_m_s", self.climb_down_m_s),
                        ("max_rate_rad_s", self.max_rate_rad_s)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be positive, got {v}")

    def thrust_field(self, cmd: SetpointCommand) -> float:
        """SET_ATTITUDE_TARGET's thrust for this command (UnsafeSetpoint if it has none)."""
        if self.thrust_is_climb_rate:
            climb = _finite("climb_rate_m_s", cmd.climb_rate_m_s)
            th = 0.5 + climb / (2.0 * (self.climb_up_m_s if climb >= 0.0 else self.climb_down_m_s))
            return min(1.0, max(0.0, th))
        th = _finite("thrust_norm", cmd.thrust_norm)
        if not 0.0 <= th <= 1.0:
            raise UnsafeSetpoint(f"thrust_norm {th} outside [0, 1]")
        return th

    def encode(self, m: MAVLink, cmd: SetpointCommand, time_boot_ms: int) -> mav.MAVLink_set_attitude_target_message:
        """The message for ``cmd``; raises :class:`UnsafeSetpoint` instead of building an unsafe one."""
        if not isinstance(time_boot_ms, int) or time_boot_ms < 0:
            raise UnsafeSetpoint(f"time_boot_ms must be a non-negative integer, got {time_boot_ms!r}")
        _finite("t_s", cmd.t_s)
        _finite("thrust_n", cmd.thrust_n)
        _finite("thrust_norm", cmd.thrust_norm)
        _finite("climb_rate_m_s", cmd.climb_rate_m_s)
        q = _components("q_ned_b", cmd.q_ned_b, 4)
        w, x, y, z = (_finite(f"q_ned_b[{i}]", c) for i, c in enumerate(q))
        thrust = self.thrust_field(cmd)
        t_ms = time_boot_ms & 0xFFFFFFFF  # the uint32 field wraps after 49.7 days, like the autopilot's own
        if cmd.rates_b is not None:
            rates = tuple(_finite(f"rates_b[{i}]", r) for i, r in enumerate(_components("rates_b", cmd.rates_b, 3)))
            for i, r in enumerate(rates):
                if abs(r) > self.max_rate_rad_s:
                    raise UnsafeSetpoint(f"rates_b[{i}] {r:.3f} rad/s beyond {self.max_rate_rad_s} rad/s")
            return m.set_attitude_target_encode(t_ms, self.target_system, self.target_component, TYPE_MASK_RATES,
                                                [0.0, 0.0, 0.0, 0.0], rates[0], rates[1], rates[2], thrust)
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if abs(n - 1.0) > QUAT_NORM_TOL:
            raise UnsafeSetpoint(f"q_ned_b not a unit quaternion (|q| = {n:.6f})")
        w, x, y, z = w / n, x / n, y / n, z / n
        if w < 0.0:  # the same rotation, canonical sign
            w, x, y, z = -w, -x, -y, -z
        # body z in NED has NED-z component R[2][2] = 1 - 2 (x^2 + y^2) = cos(tilt)
        cos_tilt = min(1.0, max(-1.0, 1.0 - 2.0 * (x * x + y * y)))
        tilt_deg = math.degrees(math.acos(cos_tilt))
        if tilt_deg > self.tilt_max_deg:
            raise UnsafeSetpoint(f"tilt {tilt_deg:.1f} deg beyond {self.tilt_max_deg:.1f} deg")
        return m.set_attitude_target_encode(t_ms, self.target_system, self.target_component, TYPE_MASK_ATTITUDE,
                                            [w, x, y, z], 0.0, 0.0, 0.0, thrust)


def encode_setpoint(m: MAVLink, cmd: SetpointCommand, *, autopilot: AutopilotKind, time_boot_ms: int,
                    target_system: int, target_component: int, tilt_max_deg: float,
                    thrust_is_climb_rate: bool = False, climb_up_m_s: float = 2.5, climb_down_m_s: float = 1.5,
                    max_rate_rad_s: float = DEFAULT_MAX_RATE_RAD_S) -> mav.MAVLink_set_attitude_target_message:
    """One-shot form of :meth:`SetpointEncoder.encode`."""
    enc = SetpointEncoder(autopilot=autopilot, target_system=target_system, target_component=target_component,
                          tilt_max_deg=tilt_max_deg, thrust_is_climb_rate=thrust_is_climb_rate,
                          climb_up_m_s=climb_up_m_s, climb_down_m_s=climb_down_m_s, max_rate_rad_s=max_rate_rad_s)
    return enc.encode(m, cmd, time_boot_ms)


# ------------------------------------------------------------------- commands
_INT_PARAM_FORMATS = {
    mav.MAV_PARAM_TYPE_UINT8: ("<I", 0, 0xFF), mav.MAV_PARAM_TYPE_INT8: ("<i", -0x80, 0x7F),
    mav.MAV_PARAM_TYPE_UINT16: ("<I", 0, 0xFFFF), mav.MAV_PARAM_TYPE_INT16: ("<i", -0x8000, 0x7FFF),
    mav.MAV_PARAM_TYPE_UINT32: ("<I", 0, 0xFFFFFFFF), mav.MAV_PARAM_TYPE_INT32: ("<i", -0x80000000, 0x7FFFFFFF),
}


def param_wire_value(autopilot: AutopilotKind, value: float, param_type: int) -> float:
    """The PARAM_SET float for ``value``: PX4 puts an integer's bits in the float ("bytewise"),
    ArduPilot the value converted to float ("C-cast")."""
    if not math.isfinite(value):
        raise ValueError(f"parameter value not finite: {value!r}")
    if param_type == mav.MAV_PARAM_TYPE_REAL32:
        return float(value)
    fmt = _INT_PARAM_FORMATS.get(param_type)
    if fmt is None:
        raise ValueError(f"unsupported param_type {param_type}")
    code, lo, hi = fmt
    if value != int(value) or not lo <= value <= hi:
        raise ValueError(f"{value} is not an integer of param_type {param_type}")
    if autopilot is AutopilotKind.ARDUPILOT:
        return float(value)
    f = struct.unpack("<f", struct.pack(code, int(value)))[0]
    if struct.pack("<f", f) != struct.pack(code, int(value)):
        # bits of a signalling NaN do not survive a Python float: such a value cannot be sent bytewise
        raise ValueError(f"{int(value)} cannot be carried bytewise in a float")
    return float(f)


def encode_param_set(m: MAVLink, *, autopilot: AutopilotKind, target_system: int, target_component: int,
                     name: str, value: float, param_type: int) -> mav.MAVLink_param_set_message:
    """PARAM_SET (ValueError for a bad name, type or value)."""
    if not 0 < len(name) <= PARAM_ID_LEN or not name.isascii():
        raise ValueError(f"parameter name {name!r} must be 1..16 ASCII characters")
    wire = param_wire_value(autopilot, value, param_type)
    return m.param_set_encode(target_system, target_component, name.encode("ascii"), wire, param_type)


def px4_offboard_custom_mode() -> int:
    """PX4 OFFBOARD as a HEARTBEAT / DO_SET_MODE custom_mode."""
    return px4_custom_mode(Px4MainMode.OFFBOARD)


def px4_hold_custom_mode() -> int:
    """PX4 AUTO.LOITER (Hold), where MAVSDK's offboard ``stop()`` goes."""
    return px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LOITER)


def encode_set_mode(m: MAVLink, autopilot: AutopilotKind, custom_mode: int, *, target_system: int,
                    target_component: int) -> mav.MAVLink_command_long_message:
    """COMMAND_LONG MAV_CMD_DO_SET_MODE: PX4 param2/3 = main/sub mode of ``custom_mode``;
    ArduPilot param2 = the Copter mode number (``custom_mode`` itself)."""
    if not isinstance(custom_mode, int) or not 0 <= custom_mode <= 0xFFFFFFFF:
        raise ValueError(f"custom_mode must be a uint32, got {custom_mode!r}")
    if autopilot is AutopilotKind.PX4:
        p2, p3 = float((custom_mode >> 16) & 0xFF), float((custom_mode >> 24) & 0xFF)
    else:
        CopterMode(custom_mode)  # ValueError for a number Copter does not have
        p2, p3 = float(custom_mode), 0.0
    return m.command_long_encode(target_system, target_component, mav.MAV_CMD_DO_SET_MODE, 0, float(FLAG_CUSTOM),
                                 p2, p3, 0.0, 0.0, 0.0, 0.0)


def set_message_interval(m: MAVLink, msg_id: int, hz: float | None, *, target_system: int,
                         target_component: int) -> mav.MAVLink_command_long_message:
    """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (511): ``hz`` > 0 that rate, 0 stop the stream,
    None the autopilot's default rate."""
    if not isinstance(msg_id, int) or not 0 <= msg_id <= 0xFFFFFF:
        raise ValueError(f"msg_id must be a MAVLink message id, got {msg_id!r}")
    if hz is None:
        interval_us = 0.0
    elif not math.isfinite(hz) or hz < 0.0:
        raise ValueError(f"hz must be >= 0, got {hz!r}")
    elif hz == 0.0:
        interval_us = -1.0
    else:
        interval_us = float(max(1, round(1e6 / hz)))
    return m.command_long_encode(target_system, target_component, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                 float(msg_id), interval_us, 0.0, 0.0, 0.0, 0.0, 0.0)
