"""Autopilot personalities: how PX4 and ArduPilot Copter present the same simulated vehicle.

A personality maps the simulator's ``FlightMode`` onto the autopilot's mode numbers
(HEARTBEAT ``custom_mode``, DO_SET_MODE), chooses command results, declares the
parameters and default streams, and interprets setpoints the way the real
autopilot does (PX4: thrust is collective thrust; ArduPilot: a climb rate unless
GUID_OPTIONS bit 3 is set; ArduPilot GUIDED needs no prior setpoint stream and
has GUID_TIMEOUT instead of PX4's offboard-loss failsafe).
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from companion.core.frames import euler_to_quat, quat_to_euler
from companion.link._mav import mav
from companion.link.modes import (
    FLAG_ARMED,
    FLAG_AUTO,
    FLAG_CUSTOM,
    FLAG_GUIDED,
    FLAG_MANUAL,
    FLAG_STABILIZE,
    GUID_OPTIONS_THRUST_AS_THRUST,
    GUIDED_MODES,
    AutopilotKind,
    CopterMode,
    Px4AutoSubMode,
    Px4MainMode,
    px4_custom_mode,
)
from companion.link.msgids import MsgId
from sim.autopilot import CommandResult, FlightMode, OffboardSetpoint, SetpointKind, TakeoffProfile
from sim.mavlink.params import ParamDef, ParamEncoding, ParamStore, ParamType
from sim.mavlink.setpoints import AttitudeTarget, PositionTarget, SetpointRejected
from sim.simulator import Simulator

log = logging.getLogger(__name__)

Notify = Callable[[int, str], None]  # (MAV_SEVERITY, text) -> STATUSTEXT

PX4_MODE_OF: dict[FlightMode, tuple[Px4MainMode, Px4AutoSubMode]] = {
    FlightMode.MANUAL: (Px4MainMode.MANUAL, Px4AutoSubMode.NONE),
    FlightMode.POSITION: (Px4MainMode.POSCTL, Px4AutoSubMode.NONE),
    FlightMode.HOLD: (Px4MainMode.AUTO, Px4AutoSubMode.LOITER),
    FlightMode.TAKEOFF: (Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF),
    FlightMode.MISSION: (Px4MainMode.AUTO, Px4AutoSubMode.MISSION),
    FlightMode.LAND: (Px4MainMode.AUTO, Px4AutoSubMode.LAND),
    FlightMode.OFFBOARD: (Px4MainMode.OFFBOARD, Px4AutoSubMode.NONE),
}


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """The geodetic point of the local NED origin (flat-earth conversion is plenty for a sim)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float  # ground level (NED z = 0)

    EARTH_RADIUS_M = 6_378_137.0

    def to_global(self, pos_ned: np.ndarray) -> tuple[float, float, float]:
        lat = self.lat_deg + math.degrees(float(pos_ned[0]) / self.EARTH_RADIUS_M)
        r_lon = self.EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        lon = self.lon_deg + math.degrees(float(pos_ned[1]) / r_lon)
        return lat, lon, self.alt_amsl_m - float(pos_ned[2])


@dataclass(frozen=True, slots=True)
class Timing:
    """How closely the autopilot's timing follows the real one (docs/MAVLINK_SIM.md, "Fidelity").

    ``realistic``: the personality's pre-arm warm-up and take-off kinematics (ArduPilot: arming
    refused for ~33 s after boot, position streams and home withheld until then, take-off at
    WPNAV_SPEED_UP / WPNAV_ACCEL_Z after MOT_SPOOL_TIME); otherwise arming is accepted at once
    and the take-off climbs at the scenario's ``takeoff_speed_m_s``."""

    realistic: bool = False
    arm_warmup_s: float | None = None  # simulated s after boot before arming is accepted; None: the personality's

    def warmup_s(self, realistic_default_s: float) -> float:
        if self.arm_warmup_s is not None:
            return self.arm_warmup_s
        return realistic_default_s if self.realistic else 0.0


FAST = Timing()


def _version(major: int, minor: int, patch: int) -> int:
    return (major << 24) | (minor << 16) | (patch << 8) | mav.FIRMWARE_VERSION_TYPE_OFFICIAL


def _mav_type(n_rotors: int) -> int:
    return {4: mav.MAV_TYPE_QUADROTOR, 6: mav.MAV_TYPE_HEXAROTOR, 8: mav.MAV_TYPE_OCTOROTOR,
            3: mav.MAV_TYPE_TRICOPTER}.get(n_rotors, mav.MAV_TYPE_QUADROTOR)


class Personality(ABC):
    kind: AutopilotKind
    mav_autopilot: int
    param_encoding: ParamEncoding
    rejected_result: int  # MAV_RESULT of a valid command that cannot be done now
    origin: GeoOrigin
    flight_sw_version: int
    capabilities: int
    # HIGHRES_IMU: the mean over the stream interval (PX4's sensor_combined integrates delta velocity and
    # delta angle), or one IMU sample (ArduPilot sends its latest, filtered, sample)
    imu_interval_mean: bool = False
    unknown_request_result: int = mav.MAV_RESULT_DENIED  # REQUEST_MESSAGE of an id it cannot send
    REALISTIC_ARM_WARMUP_S: ClassVar[float] = 0.0  # simulated s from boot until arming is accepted
    PREARM_TEXT: ClassVar[str] = "Arming denied: not ready"

    def __init__(self, sim: Simulator, notify: Notify, timing: Timing = FAST) -> None:
        self.timing = timing
        self.arm_ready_t_s = sim.t_s + timing.warmup_s(self.REALISTIC_ARM_WARMUP_S)
        self.sim = sim
        self.ap = sim.autopilot
        self.notify = notify
        self.mav_type = _mav_type(sim.vehicle.n_rotors)
        self.params = ParamStore(self.param_defs(), self.param_encoding)
        self.params.add_hook(self._on_param)
        for name in self.params.names:
            self._on_param(name, self.params.get(name))
        self.home_ned = sim.est.pos_ned.copy()
        self.ap.mode_listeners.append(self._on_autopilot_mode)

    # ------------------------------------------------------------- declaration
    @abstractmethod
    def param_defs(self) -> list[ParamDef]: ...

    @abstractmethod
    def default_rates_hz(self) -> dict[int, float]:
        """Streams on at start (message id -> Hz on the simulator's clock)."""

    @abstractmethod
    def heartbeat_modes(self) -> tuple[int, int]:
        """(base_mode, custom_mode) for the HEARTBEAT."""

    def quantise_interval_us(self, interval_us: float) -> float | None:
        """The interval we will actually use, or None if the rate is refused."""
        return interval_us

    # ----------------------------------------------------------------- commands
    @abstractmethod
    def do_set_mode(self, base_mode: float, p2: float, p3: float) -> int: ...

    @abstractmethod
    def set_mode_message(self, base_mode: int, custom_mode: int) -> int: ...

    @abstractmethod
    def takeoff(self, altitude: float, relative_frame: bool | None) -> int:
        """NAV_TAKEOFF; ``relative_frame``: COMMAND_INT frame says relative (True) / AMSL (False)."""

    def prearm_ok(self) -> bool:
        """The pre-arm warm-up is over (always, with fast timing)."""
        return self.sim.t_s + 1e-9 >= self.arm_ready_t_s

    def position_ok(self) -> bool:
        """Position, home and odometry may be sent (ArduPilot: once its EKF has a position fix)."""
        return True

    def arm(self, force: bool) -> int:
        ap = self.ap
        if ap.armed:
            return mav.MAV_RESULT_ACCEPTED
        if not force and not self.prearm_ok():
            self.notify(mav.MAV_SEVERITY_CRITICAL, self.PREARM_TEXT)
            return self.rejected_result
        r = ap.arm(self.sim.t_s, self.sim.est)
        if r is CommandResult.ACCEPTED:
            self.home_ned = self.sim.est.pos_ned.copy()  # home is where we armed, as both autopilots do
            return mav.MAV_RESULT_ACCEPTED
        self.notify(mav.MAV_SEVERITY_CRITICAL, "Arming denied: not landed")
        return self.rejected_result

    def disarm(self, force: bool) -> int:
        r = self.ap.disarm(self.sim.t_s, force=force)
        if r is CommandResult.ACCEPTED:
            return mav.MAV_RESULT_ACCEPTED
        self.notify(mav.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
        return self.rejected_result

    def land(self) -> int:
        r = self.ap.land(self.sim.t_s, self.sim.est)
        return mav.MAV_RESULT_ACCEPTED if r is CommandResult.ACCEPTED else self.rejected_result

    def system_status(self) -> int:
        return mav.MAV_STATE_ACTIVE if self.ap.armed else mav.MAV_STATE_STANDBY

    # ---------------------------------------------------------------- setpoints
    @abstractmethod
    def attitude_setpoint(self, target: AttitudeTarget) -> OffboardSetpoint | None:
        """The autopilot setpoint for a validated SET_ATTITUDE_TARGET (None: ignored in this mode)."""

    def position_setpoint(self, target: PositionTarget) -> OffboardSetpoint | None:
        est = self.sim.est
        pos = None
        if target.pos_ned is not None:
            pos = np.array([est.pos_ned[i] if p is None else p for i, p in enumerate(target.pos_ned)])
        return OffboardSetpoint(
            kind=SetpointKind.POSITION, t_s=self.sim.t_s, pos_ned=pos,
            vel_ned=None if target.vel_ned is None else np.array(target.vel_ned),
            acc_ned=None if target.acc_ned is None else np.array(target.acc_ned),
            yaw_rad=target.yaw_rad)

    def apply_setpoint(self, sp: OffboardSetpoint) -> None:
        self.ap.set_offboard(sp)

    def tick(self, t_s: float) -> None:  # noqa: B027 - optional hook
        """Called after every physics step (keep it cheap)."""

    # ------------------------------------------------------------------- hooks
    def _on_param(self, name: str, value: float) -> None:  # noqa: B027 - optional hook
        """A parameter changed (also called once per parameter at start)."""

    def _on_autopilot_mode(self, mode: FlightMode, armed: bool) -> None:  # noqa: B027 - optional hook
        """The autopilot changed mode or arming state (commands, failsafes, land detector)."""

    # ----------------------------------------------------------------- helpers
    def _thrust_from_previous(self) -> OffboardSetpoint:
        prev = self.ap.offboard
        if prev.kind not in (SetpointKind.ATTITUDE, SetpointKind.RATES):
            raise SetpointRejected("thrust ignored and no previous thrust")
        return prev

    def _attitude_sp(self, target: AttitudeTarget, thrust_n: float, climb: float | None) -> OffboardSetpoint:
        t = self.sim.t_s
        if target.q_ned_b is not None:
            return OffboardSetpoint(kind=SetpointKind.ATTITUDE, t_s=t, q_ned_b=np.array(target.q_ned_b),
                                    thrust_n=thrust_n, climb_rate_m_s=climb)
        assert target.rates_b is not None
        return OffboardSetpoint(kind=SetpointKind.RATES, t_s=t, rates_b=np.array(target.rates_b),
                                thrust_n=thrust_n, climb_rate_m_s=climb)


# ============================================================================ PX4
class Px4Personality(Personality):
    kind = AutopilotKind.PX4
    imu_interval_mean = True
    mav_autopilot = mav.MAV_AUTOPILOT_PX4
    param_encoding = ParamEncoding.BYTEWISE
    rejected_result = mav.MAV_RESULT_TEMPORARILY_REJECTED
    origin = GeoOrigin(47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)
    flight_sw_version = _version(1, 15, 0)
    capabilities = (mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2)

    # COM_OBL_RC_ACT -> the autopilot's offboard-loss mode (no RC in the sim; others fall back to Hold)
    OBL_ACTIONS: ClassVar[dict[int, FlightMode]] = {0: FlightMode.POSITION, 4: FlightMode.LAND, 5: FlightMode.HOLD}

    def __init__(self, sim: Simulator, notify: Notify, timing: Timing = FAST) -> None:
        self._losses = sim.autopilot.offboard_losses
        super().__init__(sim, notify, timing)

    def param_defs(self) -> list[ParamDef]:
        v = self.sim.vehicle
        g = self.sim.scenario.autopilot
        R, I = ParamType.REAL32, ParamType.INT32
        return [
            ParamDef("COM_OF_LOSS_T", R, 1.0, 0.0, 60.0, "s", "offboard setpoint loss timeout"),
            ParamDef("COM_OBL_RC_ACT", I, 5, 0, 7, "", "offboard loss action: 0 Position, 4 Land, 5 Hold"),
            ParamDef("MPC_THR_HOVER", R, v.hover_thrust_norm, 0.0, 1.0, "", "hover thrust (vehicle model)",
                     readonly=True),
            ParamDef("MIS_TAKEOFF_ALT", R, 2.5, 0.0, 100.0, "m", "take-off altitude above home"),
            ParamDef("MPC_TILTMAX_AIR", R, g.tilt_max_deg, 20.0, 89.0, "deg", "maximum tilt"),
            ParamDef("MPC_TKO_SPEED", R, g.takeoff_speed_m_s, 0.0, 5.0, "m/s", "take-off speed", readonly=True),
            ParamDef("MPC_LAND_SPEED", R, g.land_speed_m_s, 0.0, 3.0, "m/s", "landing speed", readonly=True),
            ParamDef("THR_MDL_FAC", R, v.thrust_model_factor, 0.0, 1.0, "", "thrust model factor",
                     readonly=True),
            ParamDef("IMU_GYRO_RATEMAX", I, round(self.sim.imu.rate_hz), 0, 10000, "Hz", "IMU sample rate",
                     readonly=True),
            ParamDef("MAV_SYS_ID", I, 1, 1, 255, readonly=True),
            ParamDef("MAV_COMP_ID", I, 1, 1, 255, readonly=True),
            ParamDef("MAV_TYPE", I, self.mav_type, 0, 100, readonly=True),
            ParamDef("SYS_AUTOSTART", I, 4001, 0, 9_999_999, readonly=True),
        ]

    def default_rates_hz(self) -> dict[int, float]:
        # PX4's "onboard" MAVLink mode defaults (mavlink_main.cpp)
        return {
            MsgId.HIGHRES_IMU: 50.0, MsgId.ATTITUDE: 100.0, MsgId.ATTITUDE_QUATERNION: 50.0,
            MsgId.LOCAL_POSITION_NED: 30.0, MsgId.ODOMETRY: 30.0, MsgId.GLOBAL_POSITION_INT: 50.0,
            MsgId.ACTUATOR_OUTPUT_STATUS: 10.0, MsgId.SERVO_OUTPUT_RAW: 10.0, MsgId.ATTITUDE_TARGET: 10.0,
            MsgId.EXTENDED_SYS_STATE: 5.0, MsgId.SYS_STATUS: 5.0, MsgId.HOME_POSITION: 0.5,
            MsgId.SYSTEM_TIME: 1.0, MsgId.TIMESYNC: 10.0,
        }

    def heartbeat_modes(self) -> tuple[int, int]:
        ap = self.ap
        main, sub = PX4_MODE_OF[ap.mode]
        base = FLAG_CUSTOM
        if main is Px4MainMode.MANUAL:
            base |= FLAG_MANUAL | FLAG_STABILIZE
        elif main in (Px4MainMode.POSCTL, Px4MainMode.ALTCTL):
            base |= FLAG_MANUAL | FLAG_STABILIZE | FLAG_GUIDED
        else:
            base |= FLAG_AUTO | FLAG_STABILIZE | FLAG_GUIDED
        if ap.armed:
            base |= FLAG_ARMED
        return base, px4_custom_mode(main, sub)

    # ---------------------------------------------------------------- commands
    def _mode_result(self, r: CommandResult) -> int:
        return mav.MAV_RESULT_ACCEPTED if r is CommandResult.ACCEPTED else self.rejected_result

    def do_set_mode(self, base_mode: float, p2: float, p3: float) -> int:
        if not math.isfinite(base_mode) or not (int(base_mode) & FLAG_CUSTOM):
            return mav.MAV_RESULT_DENIED  # base_mode-only switching is not supported
        if not (math.isfinite(p2) and math.isfinite(p3)):
            return mav.MAV_RESULT_DENIED
        return self._set_px4_mode(int(p2), int(p3))

    def set_mode_message(self, base_mode: int, custom_mode: int) -> int:
        if not base_mode & FLAG_CUSTOM:
            return mav.MAV_RESULT_DENIED
        return self._set_px4_mode((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)

    def _set_px4_mode(self, main_i: int, sub_i: int) -> int:
        ap, t, est = self.ap, self.sim.t_s, self.sim.est
        try:
            main = Px4MainMode(main_i)
        except ValueError:
            return mav.MAV_RESULT_DENIED
        if main is Px4MainMode.MANUAL:
            return self._mode_result(ap.set_mode(FlightMode.MANUAL, t, est))
        if main in (Px4MainMode.POSCTL, Px4MainMode.ALTCTL):
            return self._mode_result(ap.set_mode(FlightMode.POSITION, t, est))
        if main is Px4MainMode.OFFBOARD:
            r = ap.set_mode(FlightMode.OFFBOARD, t, est)
            if r is not CommandResult.ACCEPTED:
                self.notify(mav.MAV_SEVERITY_CRITICAL, "Switching to Offboard denied: no setpoint stream")
            return self._mode_result(r)
        if main is Px4MainMode.AUTO:
            try:
                sub = Px4AutoSubMode(sub_i)
            except ValueError:
                return mav.MAV_RESULT_DENIED
            if sub is Px4AutoSubMode.LOITER:
                return self._mode_result(ap.set_mode(FlightMode.HOLD, t, est))
            if sub is Px4AutoSubMode.MISSION:
                return self._mode_result(ap.set_mode(FlightMode.MISSION, t, est))
            if sub is Px4AutoSubMode.LAND:
                return self._mode_result(ap.land(t, est))
            if sub is Px4AutoSubMode.TAKEOFF:
                return self._mode_result(ap.takeoff(t, est, self.params.get("MIS_TAKEOFF_ALT")))
            return mav.MAV_RESULT_DENIED  # READY, RTL, ...: not simulated
        return mav.MAV_RESULT_DENIED  # ACRO, STABILIZED, RATTITUDE: need a pilot

    def takeoff(self, altitude: float, relative_frame: bool | None) -> int:
        # PX4: param7 is AMSL (NaN: MIS_TAKEOFF_ALT above home)
        if math.isnan(altitude):
            rel = self.params.get("MIS_TAKEOFF_ALT")
        elif relative_frame:
            rel = altitude
        else:
            rel = altitude - self.origin.alt_amsl_m
        if not (math.isfinite(rel) and 0.0 < rel <= 100.0):
            return mav.MAV_RESULT_DENIED
        if not self.ap.armed:
            self.notify(mav.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
        return self._mode_result(self.ap.takeoff(self.sim.t_s, self.sim.est, rel))

    # --------------------------------------------------------------- setpoints
    def attitude_setpoint(self, target: AttitudeTarget) -> OffboardSetpoint | None:
        if target.thrust is None:
            thrust_n = self._thrust_from_previous().thrust_n
        else:
            thrust_n = self.sim.vehicle.thrust_n_from_norm(target.thrust)  # collective thrust, normalised
        return self._attitude_sp(target, thrust_n, None)

    # -------------------------------------------------------------------- hooks
    def _on_param(self, name: str, value: float) -> None:
        if name == "COM_OF_LOSS_T":
            self.ap.offboard_loss_timeout_s = value
        elif name == "COM_OBL_RC_ACT":
            self.ap.offboard_loss_mode = self.OBL_ACTIONS.get(int(value), FlightMode.HOLD)
        elif name == "MPC_TILTMAX_AIR":
            self.ap.tilt_max_rad = math.radians(value)

    def _on_autopilot_mode(self, mode: FlightMode, armed: bool) -> None:
        if self.ap.offboard_losses != self._losses:
            self._losses = self.ap.offboard_losses
            self.notify(mav.MAV_SEVERITY_CRITICAL, f"Failsafe: offboard lost, {PX4_MODE_NAMES[mode]}")


PX4_MODE_NAMES = {FlightMode.MANUAL: "Manual", FlightMode.POSITION: "Position", FlightMode.HOLD: "Hold",
                  FlightMode.TAKEOFF: "Takeoff", FlightMode.MISSION: "Mission", FlightMode.LAND: "Land",
                  FlightMode.OFFBOARD: "Offboard"}


# ====================================================================== ArduPilot
class ArduPilotPersonality(Personality):
    kind = AutopilotKind.ARDUPILOT
    mav_autopilot = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    param_encoding = ParamEncoding.C_CAST
    rejected_result = mav.MAV_RESULT_FAILED
    unknown_request_result = mav.MAV_RESULT_FAILED  # seen on a real SITL (PX4 says DENIED)
    # a real ArduCopter SITL accepts arming ~33-38 s after boot (EKF and GPS warm-up)
    REALISTIC_ARM_WARMUP_S: ClassVar[float] = 33.0
    PREARM_TEXT: ClassVar[str] = "PreArm: EKF still initialising"
    origin = GeoOrigin(-35.363261, 149.165230, 584.0)  # ArduPilot SITL's default home (CMAC)
    flight_sw_version = _version(4, 6, 0)
    capabilities = (mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
    MAIN_LOOP_HZ = 400.0  # stream intervals are whole milliseconds, no faster than the main loop
    ARMABLE = (CopterMode.STABILIZE, CopterMode.ACRO, CopterMode.ALT_HOLD, CopterMode.LOITER, CopterMode.POSHOLD,
               CopterMode.GUIDED, CopterMode.GUIDED_NOGPS)

    def __init__(self, sim: Simulator, notify: Notify, timing: Timing = FAST) -> None:
        self.mode = {FlightMode.MANUAL: CopterMode.STABILIZE, FlightMode.HOLD: CopterMode.LOITER,
                     FlightMode.POSITION: CopterMode.POSHOLD, FlightMode.MISSION: CopterMode.AUTO,
                     FlightMode.TAKEOFF: CopterMode.GUIDED, FlightMode.LAND: CopterMode.LAND,
                     FlightMode.OFFBOARD: CopterMode.GUIDED}[sim.autopilot.mode]
        self._last_ext_sp_t = -math.inf  # last setpoint from outside (GUID_TIMEOUT)
        self._timed_out = False
        super().__init__(sim, notify, timing)
        # ArduPilot has no PX4-style offboard-loss failsafe in GUIDED; GUID_TIMEOUT levels and holds instead
        self.ap.offboard_loss_timeout_s = math.inf

    def param_defs(self) -> list[ParamDef]:
        v = self.sim.vehicle
        g = self.sim.scenario.autopilot
        R, I32, I16, I8 = ParamType.REAL32, ParamType.INT32, ParamType.INT16, ParamType.INT8
        frame_class = {4: 1, 6: 2, 8: 3, 3: 7}.get(v.n_rotors, 1)
        return [
            ParamDef("GUID_OPTIONS", I32, 0, 0, 65535, "", "bit 3 (8): SET_ATTITUDE_TARGET thrust is thrust"),
            ParamDef("GUID_TIMEOUT", R, 3.0, 0.1, 5.0, "s", "guided attitude/velocity target timeout"),
            ParamDef("MOT_THST_HOVER", R, v.hover_thrust_norm, 0.0, 1.0, "", "hover throttle (vehicle model)",
                     readonly=True),
            ParamDef("MOT_THST_EXPO", R, v.thrust_model_factor, 0.0, 1.0, "", "thrust curve expo", readonly=True),
            ParamDef("WPNAV_SPEED_UP", R, 250.0, 10.0, 1000.0, "cm/s", "climb rate at thrust 1 (climb-rate mode)"),
            ParamDef("WPNAV_SPEED_DN", R, 150.0, 10.0, 500.0, "cm/s", "descent rate at thrust 0"),
            ParamDef("WPNAV_ACCEL_Z", R, 100.0, 50.0, 500.0, "cm/s/s", "vertical acceleration (realistic take-off)"),
            ParamDef("PSC_POSZ_P", R, 1.0, 0.5, 2.0, "1/s", "altitude P gain (realistic take-off shaping)"),
            ParamDef("PILOT_TKOFF_ALT", R, 0.0, 0.0, 1000.0, "cm", "pilot take-off altitude (no RC: unused)"),
            ParamDef("PILOT_SPEED_UP", I16, 250, 50, 500, "cm/s", "pilot climb rate (no RC: unused)"),
            ParamDef("MOT_SPIN_ARM", R, 0.10, 0.0, 0.2, "", "motor output when armed (information)", readonly=True),
            ParamDef("MOT_SPIN_MIN", R, 0.15, 0.0, 0.3, "", "lowest motor output in flight (information)",
                     readonly=True),
            ParamDef("MOT_SPOOL_TIME", R, 0.5, 0.05, 2.0, "s", "spool-up time before a realistic take-off climbs"),
            ParamDef("TKOFF_SLEW_TIME", R, 2.0, 0.25, 5.0, "s", "take-off throttle ramp 0..1 (lift-off at hover)"),
            ParamDef("ANGLE_MAX", I16, round(g.tilt_max_deg * 100.0), 1000, 8000, "cdeg", "maximum lean angle"),
            ParamDef("LAND_SPEED", I16, round(g.land_speed_m_s * 100.0), 30, 200, "cm/s", "landing speed",
                     readonly=True),
            ParamDef("SYSID_THISMAV", I16, 1, 1, 255, readonly=True),
            ParamDef("FRAME_CLASS", I8, frame_class, 0, 20, readonly=True),
            ParamDef("SIM_SPEEDUP", R, 1.0, 0.0, 1e6, "", "simulated seconds per wall second", readonly=True),
        ]

    def default_rates_hz(self) -> dict[int, float]:
        return {}  # nothing but HEARTBEAT until a client asks (seen on a real SITL)

    def quantise_interval_us(self, interval_us: float) -> float | None:
        interval_ms = math.floor(interval_us / 1000.0)
        if interval_ms < 1000.0 / self.MAIN_LOOP_HZ:
            return None
        return interval_ms * 1000.0

    # the simulator's modes in which its position controller runs (ArduPilot: pos_control xy active)
    _TAKEOFF_PARAMS = ("WPNAV_SPEED_UP", "WPNAV_ACCEL_Z", "PSC_POSZ_P", "MOT_SPOOL_TIME", "TKOFF_SLEW_TIME")
    _POSITION_CONTROLLED = (FlightMode.TAKEOFF, FlightMode.HOLD, FlightMode.POSITION, FlightMode.MISSION,
                            FlightMode.LAND)

    def heartbeat_modes(self) -> tuple[int, int]:
        # as ArduCopter's GCS_MAVLINK_Copter::base_mode(): stabilize, manual input and custom mode always,
        # GUIDED while the horizontal position controller runs, never AUTO
        base = FLAG_CUSTOM | FLAG_STABILIZE | FLAG_MANUAL
        ap = self.ap
        if ap.armed and not ap.landed and self._position_controlled():  # on the ground it idles, uncontrolled
            base |= FLAG_GUIDED
        if ap.armed:
            base |= FLAG_ARMED
        return base, int(self.mode)

    def _position_controlled(self) -> bool:
        ap = self.ap
        if self.mode in (CopterMode.STABILIZE, CopterMode.ACRO, CopterMode.ALT_HOLD):
            return False
        if ap.mode is FlightMode.OFFBOARD:
            return ap.offboard.kind is SetpointKind.POSITION
        return ap.mode in self._POSITION_CONTROLLED

    def position_ok(self) -> bool:
        return self.prearm_ok()  # a real SITL sends LOCAL_POSITION_NED only once its EKF has a position fix

    # ---------------------------------------------------------------- commands
    def do_set_mode(self, base_mode: float, p2: float, p3: float) -> int:
        if not math.isfinite(base_mode) or not (int(base_mode) & FLAG_CUSTOM) or not math.isfinite(p2):
            return mav.MAV_RESULT_FAILED
        return self.set_copter_mode(int(p2))

    def set_mode_message(self, base_mode: int, custom_mode: int) -> int:
        if not base_mode & FLAG_CUSTOM:
            return mav.MAV_RESULT_FAILED
        return self.set_copter_mode(custom_mode)

    def set_copter_mode(self, number: int) -> int:
        ap, t, est = self.ap, self.sim.t_s, self.sim.est
        try:
            cm = CopterMode(number)
        except ValueError:
            return mav.MAV_RESULT_FAILED
        if cm is self.mode:
            return mav.MAV_RESULT_ACCEPTED  # ArduPilot does not re-initialise the current mode
        old = self.mode
        flying = ap.armed and not ap.landed
        r: CommandResult
        if cm in (CopterMode.STABILIZE, CopterMode.ACRO):
            # manual throttle with no pilot in the loop: refused in the air
            r = CommandResult.DENIED if flying else ap.set_mode(FlightMode.MANUAL, t, est)
        elif cm in (CopterMode.ALT_HOLD, CopterMode.POSHOLD):
            r = ap.set_mode(FlightMode.POSITION, t, est)
        elif cm in (CopterMode.LOITER, CopterMode.BRAKE):
            r = ap.set_mode(FlightMode.HOLD, t, est)
        elif cm is CopterMode.AUTO:
            r = ap.set_mode(FlightMode.MISSION, t, est)
        elif cm in GUIDED_MODES:
            # GUIDED starts by holding position; setpoints take over as they arrive
            r = CommandResult.ACCEPTED if ap.mode is FlightMode.TAKEOFF else ap.set_mode(FlightMode.HOLD, t, est)
            self._last_ext_sp_t = -math.inf
            self._timed_out = False
        elif cm is CopterMode.LAND:
            r = ap.land(t, est) if ap.armed else CommandResult.ACCEPTED
        else:
            r = CommandResult.DENIED  # RTL, CIRCLE, ...: not simulated
        if r is not CommandResult.ACCEPTED:
            return mav.MAV_RESULT_FAILED
        log.info("t=%.3f ArduPilot mode %s -> %s", t, old.name, cm.name)
        self.mode = cm
        return mav.MAV_RESULT_ACCEPTED

    def arm(self, force: bool) -> int:
        if self.mode not in self.ARMABLE and not force:
            self.notify(mav.MAV_SEVERITY_CRITICAL, f"Arm: Mode not armable ({self.mode.name})")
            return mav.MAV_RESULT_FAILED
        return super().arm(force)

    def land(self) -> int:
        r = super().land()
        if r == mav.MAV_RESULT_ACCEPTED:
            self.mode = CopterMode.LAND
        return r

    def takeoff(self, altitude: float, relative_frame: bool | None) -> int:
        # ArduPilot: only in GUIDED, armed and on the ground; param7 is metres above home
        ap = self.ap
        if self.mode not in GUIDED_MODES or not ap.armed or not ap.landed:
            return mav.MAV_RESULT_FAILED
        if not (math.isfinite(altitude) and 0.0 < altitude <= 100.0):
            return mav.MAV_RESULT_FAILED
        r = ap.takeoff(self.sim.t_s, self.sim.est, altitude)
        return mav.MAV_RESULT_ACCEPTED if r is CommandResult.ACCEPTED else mav.MAV_RESULT_FAILED

    # --------------------------------------------------------------- setpoints
    def attitude_setpoint(self, target: AttitudeTarget) -> OffboardSetpoint | None:
        if self.mode not in GUIDED_MODES:
            return None  # ArduPilot ignores SET_ATTITUDE_TARGET outside GUIDED / GUIDED_NOGPS
        v = self.sim.vehicle
        thrust_as_thrust = bool(self.params.get_int("GUID_OPTIONS") & GUID_OPTIONS_THRUST_AS_THRUST)
        if target.thrust is None:
            prev = self._thrust_from_previous()
            return self._attitude_sp(target, prev.thrust_n, prev.climb_rate_m_s)
        if thrust_as_thrust:
            return self._attitude_sp(target, v.thrust_n_from_norm(target.thrust), None)
        # thrust 0.5 holds altitude; 1 climbs at WPNAV_SPEED_UP, 0 descends at WPNAV_SPEED_DN
        th = target.thrust
        if th >= 0.5:
            climb = (th - 0.5) * 2.0 * self.params.get("WPNAV_SPEED_UP") / 100.0
        else:
            climb = (th - 0.5) * 2.0 * self.params.get("WPNAV_SPEED_DN") / 100.0
        return self._attitude_sp(target, v.weight_n, climb)

    def position_setpoint(self, target: PositionTarget) -> OffboardSetpoint | None:
        if self.mode is not CopterMode.GUIDED:
            return None  # GUIDED_NOGPS takes attitude targets only
        return super().position_setpoint(target)

    def apply_setpoint(self, sp: OffboardSetpoint) -> None:
        ap = self.ap
        ap.set_offboard(sp)
        self._last_ext_sp_t = sp.t_s
        self._timed_out = False
        if ap.mode is FlightMode.OFFBOARD or not ap.armed:
            return
        if ap.landed and sp.kind is SetpointKind.POSITION:
            return  # on the ground ArduPilot waits for a take-off before position targets
        ap.engage_guided(self.sim.t_s)

    def tick(self, t_s: float) -> None:
        ap = self.ap
        if self._timed_out or ap.mode is not FlightMode.OFFBOARD:
            return
        if t_s - self._last_ext_sp_t <= self.params.get("GUID_TIMEOUT") or self.mode not in GUIDED_MODES:
            return
        self._timed_out = True
        sp = ap.offboard
        est = self.sim.est
        if sp.kind in (SetpointKind.ATTITUDE, SetpointKind.RATES):
            # attitude target timed out: level, hold the heading, climb rate zero
            yaw = float(quat_to_euler(est.q_ned_b)[2])
            ap.set_offboard(OffboardSetpoint(kind=SetpointKind.ATTITUDE, t_s=t_s, q_ned_b=euler_to_quat(0.0, 0.0, yaw),
                                             thrust_n=self.sim.vehicle.weight_n, climb_rate_m_s=0.0))
            log.info("t=%.3f GUID_TIMEOUT: no attitude target for %.1f s, levelling", t_s,
                     t_s - self._last_ext_sp_t)
        elif sp.kind is SetpointKind.POSITION and sp.pos_ned is None:
            # velocity target timed out: stop and hold here
            ap.set_offboard(OffboardSetpoint(kind=SetpointKind.POSITION, t_s=t_s, pos_ned=est.pos_ned.copy()))
            log.info("t=%.3f GUID_TIMEOUT: no velocity target, holding position", t_s)

    # -------------------------------------------------------------------- hooks
    def _on_param(self, name: str, value: float) -> None:
        if name == "ANGLE_MAX":
            self.ap.tilt_max_rad = math.radians(value / 100.0)
        elif self.timing.realistic and name in self._TAKEOFF_PARAMS:
            p = self.params
            # ArduPilot: motors spool up, then the take-off throttle ramps over TKOFF_SLEW_TIME and the
            # vehicle leaves the ground when it reaches hover throttle; then the z controller's kinematics
            spool = p.get("MOT_SPOOL_TIME") + p.get("TKOFF_SLEW_TIME") * p.get("MOT_THST_HOVER")
            self.ap.takeoff_profile = TakeoffProfile(
                speed_up_m_s=p.get("WPNAV_SPEED_UP") / 100.0, accel_m_s2=p.get("WPNAV_ACCEL_Z") / 100.0,
                pos_gain_1_s=p.get("PSC_POSZ_P"), spool_s=spool)

    def _on_autopilot_mode(self, mode: FlightMode, armed: bool) -> None:
        if mode is FlightMode.LAND:
            self.mode = CopterMode.LAND
        elif mode is FlightMode.MISSION:
            self.mode = CopterMode.AUTO
        elif mode is FlightMode.TAKEOFF and self.mode not in GUIDED_MODES:
            self.mode = CopterMode.GUIDED
        elif mode is FlightMode.HOLD and self.mode in (CopterMode.AUTO, CopterMode.STABILIZE):
            self.mode = CopterMode.LOITER


def make_personality(kind: AutopilotKind, sim: Simulator, notify: Notify, timing: Timing = FAST) -> Personality:
    if kind is AutopilotKind.PX4:
        return Px4Personality(sim, notify, timing)
    return ArduPilotPersonality(sim, notify, timing)
