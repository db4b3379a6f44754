"""PX4 and ArduPilot Copter mode numbers and HEARTBEAT flags (one table for the simulator and the daemon),
and their mapping onto the common :class:`companion.core.samples.AutopilotMode`."""

from __future__ import annotations

from enum import Enum, IntEnum

from companion.core.samples import AutopilotMode
from companion.link._mav import mav

# HEARTBEAT base_mode flags
FLAG_CUSTOM = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
FLAG_AUTO = mav.MAV_MODE_FLAG_AUTO_ENABLED
FLAG_GUIDED = mav.MAV_MODE_FLAG_GUIDED_ENABLED
FLAG_STABILIZE = mav.MAV_MODE_FLAG_STABILIZE_ENABLED
FLAG_MANUAL = mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
FLAG_ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED

FORCE_MAGIC = (21196.0, 2989.0)  # MAVLink / PX4 and ArduPilot force-arm/disarm magic numbers


class AutopilotKind(Enum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"


class Px4MainMode(IntEnum):
    """PX4 ``px4_custom_mode`` main modes (custom_mode bits 16..23)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class Px4AutoSubMode(IntEnum):
    """PX4 AUTO sub-modes (custom_mode bits 24..31)."""

    NONE = 0
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class CopterMode(IntEnum):
    """ArduPilot Copter flight mode numbers (HEARTBEAT custom_mode, DO_SET_MODE param2)."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21


def px4_custom_mode(main: Px4MainMode, sub: Px4AutoSubMode = Px4AutoSubMode.NONE) -> int:
    """PX4 packs main_mode << 16 | sub_mode << 24 (the low 16 bits are reserved)."""
    return (int(main) << 16) | (int(sub) << 24)


GUIDED_MODES = (CopterMode.GUIDED, CopterMode.GUIDED_NOGPS)
GUID_OPTIONS_THRUST_AS_THRUST = 8  # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust, not climb rate


def px4_mode_of(custom_mode: int) -> AutopilotMode:
    """The common mode of a PX4 HEARTBEAT ``custom_mode``."""
    main_i, sub_i = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    try:
        main = Px4MainMode(main_i)
    except ValueError:
        return AutopilotMode.OTHER
    if main is Px4MainMode.AUTO:
        try:
            sub = Px4AutoSubMode(sub_i)
        except ValueError:
            return AutopilotMode.OTHER
        return _PX4_AUTO.get(sub, AutopilotMode.OTHER)
    return _PX4_MAIN.get(main, AutopilotMode.OTHER)


def copter_mode_of(custom_mode: int) -> AutopilotMode:
    """The common mode of an ArduPilot Copter HEARTBEAT ``custom_mode``."""
    try:
        return _COPTER.get(CopterMode(custom_mode), AutopilotMode.OTHER)
    except ValueError:
        return AutopilotMode.OTHER


_PX4_MAIN = {Px4MainMode.MANUAL: AutopilotMode.MANUAL, Px4MainMode.STABILIZED: AutopilotMode.MANUAL,
             Px4MainMode.ACRO: AutopilotMode.MANUAL, Px4MainMode.RATTITUDE: AutopilotMode.MANUAL,
             Px4MainMode.ALTCTL: AutopilotMode.ALTITUDE, Px4MainMode.POSCTL: AutopilotMode.POSITION,
             Px4MainMode.OFFBOARD: AutopilotMode.OFFBOARD}
_PX4_AUTO = {Px4AutoSubMode.LOITER: AutopilotMode.HOLD, Px4AutoSubMode.MISSION: AutopilotMode.MISSION,
             Px4AutoSubMode.TAKEOFF: AutopilotMode.TAKEOFF, Px4AutoSubMode.LAND: AutopilotMode.LAND,
             Px4AutoSubMode.RTL: AutopilotMode.RETURN, Px4AutoSubMode.READY: AutopilotMode.OTHER}
_COPTER = {CopterMode.STABILIZE: AutopilotMode.MANUAL, CopterMode.ACRO: AutopilotMode.MANUAL,
           CopterMode.ALT_HOLD: AutopilotMode.ALTITUDE, CopterMode.POSHOLD: AutopilotMode.POSITION,
           CopterMode.LOITER: AutopilotMode.HOLD, CopterMode.BRAKE: AutopilotMode.HOLD,
           CopterMode.AUTO: AutopilotMode.MISSION, CopterMode.LAND: AutopilotMode.LAND,
           CopterMode.RTL: AutopilotMode.RETURN, CopterMode.SMART_RTL: AutopilotMode.RETURN,
           CopterMode.GUIDED: AutopilotMode.OFFBOARD, CopterMode.GUIDED_NOGPS: AutopilotMode.OFFBOARD}
