"""MAVLink message ids by name: those the simulator streams and the daemon requests."""

from __future__ import annotations

from enum import IntEnum


class MsgId(IntEnum):
    HEARTBEAT = 0
    SYS_STATUS = 1
    SYSTEM_TIME = 2
    PING = 4
    PARAM_VALUE = 22
    ATTITUDE = 30
    ATTITUDE_QUATERNION = 31
    LOCAL_POSITION_NED = 32
    GLOBAL_POSITION_INT = 33
    SERVO_OUTPUT_RAW = 36
    ATTITUDE_TARGET = 83
    HIGHRES_IMU = 105
    TIMESYNC = 111
    AUTOPILOT_VERSION = 148
    HOME_POSITION = 242
    MESSAGE_INTERVAL = 244
    EXTENDED_SYS_STATE = 245
    STATUSTEXT = 253
    ODOMETRY = 331
    ACTUATOR_OUTPUT_STATUS = 375
