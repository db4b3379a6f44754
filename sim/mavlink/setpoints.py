"""Decoding and validating offboard / guided setpoints (pure functions, no I/O).

SET_ATTITUDE_TARGET and SET_POSITION_TARGET_LOCAL_NED are checked field by field,
honouring the type masks; a non-finite or out-of-range field used by the mask
raises :class:`SetpointRejected` and the setpoint never reaches the autopilot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntFlag

# limits beyond which a field is "out of range" (not clamped: rejected)
MAX_RATE_RAD_S = 35.0  # 2000 deg/s, a typical gyro's full scale
QUAT_NORM_TOL = 0.1  # |q| must be within 1 +- this before we normalise it
MAX_POS_M = 10_000.0
MAX_VEL_M_S = 50.0
MAX_ACC_M_S2 = 50.0


class AttitudeMask(IntFlag):
    """ATTITUDE_TARGET_TYPEMASK bits: set = ignore that field."""

    BODY_ROLL_RATE_IGNORE = 1
    BODY_PITCH_RATE_IGNORE = 2
    BODY_YAW_RATE_IGNORE = 4
    THRUST_BODY_SET = 32  # PX4 reads thrust_body[3] (not in pymavlink's common dialect)
    THROTTLE_IGNORE = 64
    ATTITUDE_IGNORE = 128


class PositionMask(IntFlag):
    """POSITION_TARGET_TYPEMASK bits: set = ignore that field."""

    X_IGNORE = 1
    Y_IGNORE = 2
    Z_IGNORE = 4
    VX_IGNORE = 8
    VY_IGNORE = 16
    VZ_IGNORE = 32
    AX_IGNORE = 64
    AY_IGNORE = 128
    AZ_IGNORE = 256
    FORCE_SET = 512
    YAW_IGNORE = 1024
    YAW_RATE_IGNORE = 2048


MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8


class SetpointRejected(ValueError):
    """A setpoint with a bad field; the message names it."""


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """A validated SET_ATTITUDE_TARGET: exactly one of q_ned_b / rates_b is set."""

    q_ned_b: tuple[float, float, float, float] | None  # unit quaternion, body -> NED (w, x, y, z)
    rates_b: tuple[float, float, float] | None  # rad/s, body FRD
    thrust: float | None  # the raw thrust field, 0..1; None when ignored


@dataclass(frozen=True, slots=True)
class PositionTarget:
    """A validated SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED; BODY_NED velocities are rotated by yaw)."""

    pos_ned: tuple[float | None, float | None, float | None] | None  # None per axis: not controlled
    vel_ned: tuple[float, float, float] | None
    acc_ned: tuple[float, float, float] | None
    yaw_rad: float | None


def _finite(name: str, v: float, limit: float) -> float:
    if not math.isfinite(v):
        raise SetpointRejected(f"{name} not finite")
    if abs(v) > limit:
        raise SetpointRejected(f"{name} out of range")
    return float(v)


def decode_attitude_target(type_mask: int, q: list[float] | tuple[float, ...], roll_rate: float,
                           pitch_rate: float, yaw_rate: float, thrust: float) -> AttitudeTarget:
    m = AttitudeMask(type_mask & 0xFF)
    if AttitudeMask.THRUST_BODY_SET in m:
        raise SetpointRejected("thrust_body not supported")
    thrust_v: float | None = None
    if AttitudeMask.THROTTLE_IGNORE not in m:
        if not math.isfinite(thrust):
            raise SetpointRejected("thrust not finite")
        if not 0.0 <= thrust <= 1.0:
            raise SetpointRejected("thrust out of range")
        thrust_v = float(thrust)
    if AttitudeMask.ATTITUDE_IGNORE not in m:
        if len(q) != 4 or not all(math.isfinite(x) for x in q):
            raise SetpointRejected("q not finite")
        n = math.sqrt(sum(x * x for x in q))
        if abs(n - 1.0) > QUAT_NORM_TOL:
            raise SetpointRejected("q not a unit quaternion")
        w, x, y, z = (float(c) / n for c in q)
        if w < 0.0:  # same rotation, canonical sign
            w, x, y, z = -w, -x, -y, -z
        return AttitudeTarget(q_ned_b=(w, x, y, z), rates_b=None, thrust=thrust_v)
    ignore = (AttitudeMask.BODY_ROLL_RATE_IGNORE, AttitudeMask.BODY_PITCH_RATE_IGNORE,
              AttitudeMask.BODY_YAW_RATE_IGNORE)
    if all(b in m for b in ignore):
        raise SetpointRejected("attitude and body rates all ignored")
    rates = tuple(0.0 if b in m else _finite(name, v, MAX_RATE_RAD_S)
                  for b, name, v in zip(ignore, ("roll rate", "pitch rate", "yaw rate"),
                                        (roll_rate, pitch_rate, yaw_rate)))
    return AttitudeTarget(q_ned_b=None, rates_b=(rates[0], rates[1], rates[2]), thrust=thrust_v)


def decode_position_target(frame: int, type_mask: int, pos: tuple[float, float, float],
                           vel: tuple[float, float, float], acc: tuple[float, float, float], yaw: float,
                           current_yaw_rad: float) -> PositionTarget:
    if frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED):
        raise SetpointRejected(f"frame {frame} not supported")
    m = PositionMask(type_mask & 0xFFFF)
    if PositionMask.FORCE_SET in m:
        raise SetpointRejected("force setpoints not supported")
    pbits = (PositionMask.X_IGNORE, PositionMask.Y_IGNORE, PositionMask.Z_IGNORE)
    vbits = (PositionMask.VX_IGNORE, PositionMask.VY_IGNORE, PositionMask.VZ_IGNORE)
    abits = (PositionMask.AX_IGNORE, PositionMask.AY_IGNORE, PositionMask.AZ_IGNORE)
    axes = "xyz"
    p_axes = [None if b in m else _finite(f"position {a}", v, MAX_POS_M) for b, a, v in zip(pbits, axes, pos)]
    v_used = [b not in m for b in vbits]
    a_used = [b not in m for b in abits]
    v_axes = [_finite(f"velocity {a}", v, MAX_VEL_M_S) if u else 0.0 for u, a, v in zip(v_used, axes, vel)]
    a_axes = [_finite(f"acceleration {a}", v, MAX_ACC_M_S2) if u else 0.0 for u, a, v in zip(a_used, axes, acc)]
    yaw_v: float | None = None
    if PositionMask.YAW_IGNORE not in m:
        if not math.isfinite(yaw):
            raise SetpointRejected("yaw not finite")
        yaw_v = math.remainder(float(yaw), 2.0 * math.pi)
    if all(p is None for p in p_axes) and not any(v_used) and not any(a_used) and yaw_v is None:
        raise SetpointRejected("all fields ignored")
    if frame == MAV_FRAME_BODY_NED:
        if any(p is not None for p in p_axes):
            raise SetpointRejected("BODY_NED positions not supported")
        c, s = math.cos(current_yaw_rad), math.sin(current_yaw_rad)
        v_axes = [c * v_axes[0] - s * v_axes[1], s * v_axes[0] + c * v_axes[1], v_axes[2]]
        a_axes = [c * a_axes[0] - s * a_axes[1], s * a_axes[0] + c * a_axes[1], a_axes[2]]
    pos_t = None if all(p is None for p in p_axes) else (p_axes[0], p_axes[1], p_axes[2])
    vel_t = (v_axes[0], v_axes[1], v_axes[2]) if any(v_used) else None
    acc_t = (a_axes[0], a_axes[1], a_axes[2]) if any(a_used) else None
    return PositionTarget(pos_ned=pos_t, vel_ned=vel_t, acc_ned=acc_t, yaw_rad=yaw_v)
