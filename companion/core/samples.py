"""Typed, timestamped samples: what every driver (live MAVLink, log replay, the
in-process simulator) hands to the pipeline.

Each sample starts with its timestamp ``t_s`` on the *vehicle's* clock (seconds,
from the message's ``time_usec``/``time_boot_ms``; never the wall clock). Vectors
are plain float tuples; frames are in the field names.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from companion.core.frames import Quat, Vec3


@dataclass(frozen=True, slots=True)
class ImuSample:
    """Specific force and angular rate, body axes (HIGHRES_IMU, sensor_combined)."""

    t_s: float
    accel_b: Vec3  # m/s^2, specific force (hover: (0, 0, -g))
    gyro_b: Vec3  # rad/s


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """The autopilot's attitude estimate (ATTITUDE_QUATERNION, vehicle_attitude)."""

    t_s: float
    q_ned_b: Quat  # (w, x, y, z), body-to-NED
    rates_b: Vec3 | None = None  # rad/s, if the message carries them


@dataclass(frozen=True, slots=True)
class MotorOutputs:
    """What the autopilot commands its motors: normalised 0..1 in autopilot output order.

    From ACTUATOR_OUTPUT_STATUS / actuator_motors (already normalised) or
    SERVO_OUTPUT_RAW / RCOU (PWM, normalised through the vehicle's output map).
    """

    t_s: float
    outputs: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class LocalPosition:
    """The autopilot's local position estimate (LOCAL_POSITION_NED, vehicle_local_position)."""

    t_s: float
    pos_ned: Vec3  # m
    vel_ned: Vec3  # m/s


class LandedState(Enum):
    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True, slots=True)
class LandedStateSample:
    """The autopilot's own land detector (EXTENDED_SYS_STATE, vehicle_land_detected)."""

    t_s: float
    state: LandedState


@dataclass(frozen=True, slots=True)
class ThrustSetpoint:
    """A commanded collective thrust and attitude (SET_ATTITUDE_TARGET, ATTITUDE_TARGET)."""

    t_s: float
    q_ned_b: Quat
    thrust_n: float  # N, along -z_b


class AutopilotMode(Enum):
    """The autopilot's flight mode, common to PX4 and ArduPilot (HEARTBEAT ``custom_mode`` decoded)."""

    MANUAL = "manual"  # PX4 MANUAL/STABILIZED/ACRO, ArduPilot STABILIZE/ACRO
    ALTITUDE = "altitude"  # PX4 ALTCTL, ArduPilot ALT_HOLD
    POSITION = "position"  # PX4 POSCTL, ArduPilot POSHOLD
    HOLD = "hold"  # PX4 AUTO.LOITER, ArduPilot LOITER / BRAKE
    MISSION = "mission"  # PX4 AUTO.MISSION, ArduPilot AUTO
    TAKEOFF = "takeoff"  # PX4 AUTO.TAKEOFF
    LAND = "land"  # PX4 AUTO.LAND, ArduPilot LAND
    RETURN = "return"  # PX4 AUTO.RTL, ArduPilot RTL / SMART_RTL
    OFFBOARD = "offboard"  # PX4 OFFBOARD, ArduPilot GUIDED / GUIDED_NOGPS: external setpoints are flown
    OTHER = "other"


@dataclass(frozen=True, slots=True)
class AutopilotStateSample:
    """Armed state and flight mode from the autopilot's HEARTBEAT (stamped with the latest vehicle time)."""

    t_s: float
    armed: bool
    mode: AutopilotMode
    custom_mode: int  # the raw number, to restore exactly the mode the autopilot was in
