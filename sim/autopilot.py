"""The simulated autopilot: modes, arming, land detector, and the cascaded
controller of the paper's Fig. 1 (position controller (5) here, at
``position_rate_hz``; attitude controller (6) at the physics rate, compiled in
``sim.kernel``).

It flies on its own *estimate* of the state (``sim.sensors.EstimateModel``), as
PX4 would. External setpoints (MAVLink offboard/guided, or the in-process
companion of ``companion evaluate``) come in through ``set_offboard_*``.

Normalised thrust (0..1) maps to newtons through the vehicle's output map:
``T = N k_f Omega_max^2 rel(thrust_norm)`` (companion.core.vehicle).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from companion.core.frames import G_M_S2, quat_to_rot
from companion.core.vehicle import VehicleParams
from sim.kernel import autopilot as kernel
from sim.kernel import reference
from sim.kernel.autopilot import (
    C_MODE,
    C_QD,
    C_THRUST,
    C_WD,
    MODE_ATTITUDE,
    MODE_IDLE,
    MODE_OFF,
    MODE_RATES,
    clamp_thrust,
    next_event_t,
    next_tick_t,
    position_control,
    tick_due,
)
from sim.scenario import AutopilotGains
from sim.trajectory import WaypointTrajectory

log = logging.getLogger(__name__)

# PX4's rule for entering OFFBOARD: a setpoint stream faster than this for at least this long
OFFBOARD_STREAM_MIN_HZ = 2.0
OFFBOARD_STREAM_MIN_S = 1.0
OFFBOARD_LOSS_TIMEOUT_S = 1.0  # PX4 COM_OF_LOSS_T
# in OFFBOARD the setpoint-loss timer is checked at least this often (the simulator's blocks end there)
OFFBOARD_CHECK_PERIOD_S = 0.004
# ArduPilot GUIDED climb rate: the altitude target restarts from the vehicle after a gap longer than this
CLIMB_RESTART_GAP_S = 0.05
LAND_DETECT_HEIGHT_M = 0.5  # the land detector looks at the vehicle only this close to the ground
LAND_DETECT_THRUST_FRAC = 0.7  # ... and only below this thrust (of the weight), or in LAND
# how far above the land detector's height the estimate must be for updates to be held over several IMU
# samples: far more than the estimate's noise (at most 0.03 m) and the motion within a block
HOLD_CLEARANCE_M = 0.25
# a landed vehicle counts as airborne again once its commanded thrust exceeds this share of the weight: an
# offboard attitude / rates setpoint's, or the position controller's (outside LAND)
OFFBOARD_LIFTOFF_THRUST_FRAC = 0.6
LIFTOFF_THRUST_FRAC = 0.9


class FlightMode(Enum):
    """Autopilot modes (the MAVLink endpoint maps them onto PX4 / ArduPilot numbers)."""

    MANUAL = "manual"  # disarmed or idle on the ground
    TAKEOFF = "takeoff"
    HOLD = "hold"  # hold position (PX4 AUTO.LOITER, ArduPilot LOITER/BRAKE)
    POSITION = "position"  # hold position, pilot-style (PX4 POSCTL, ArduPilot POSHOLD)
    MISSION = "mission"  # fly the scenario's waypoints (PX4 AUTO.MISSION, ArduPilot AUTO)
    LAND = "land"
    OFFBOARD = "offboard"  # external setpoints (PX4 OFFBOARD, ArduPilot GUIDED / GUIDED_NOGPS)


class SetpointKind(Enum):
    NONE = 0
    ATTITUDE = 1  # quaternion + collective thrust
    RATES = 2  # body rates + collective thrust
    POSITION = 3  # position / velocity / acceleration / yaw targets


@dataclass(slots=True)
class OffboardSetpoint:
    kind: SetpointKind = SetpointKind.NONE
    t_s: float = -1.0
    q_ned_b: np.ndarray | None = None
    rates_b: np.ndarray | None = None
    thrust_n: float = 0.0
    pos_ned: np.ndarray | None = None  # None: not controlled
    vel_ned: np.ndarray | None = None
    acc_ned: np.ndarray | None = None
    yaw_rad: float | None = None
    # ArduPilot GUIDED (addition): thrust is a climb-rate command, m/s up; None = use thrust_n
    climb_rate_m_s: float | None = None


@dataclass(frozen=True, slots=True)
class TakeoffProfile:
    """A take-off shaped like ArduPilot's (its "realistic" timing): the motors spool up for
    ``spool_s``, then the altitude reference climbs with the position controller's kinematic
    limits: a sqrt controller on the remaining height (gain ``pos_gain_1_s``, as PSC_POSZ_P),
    speed at most ``speed_up_m_s`` (WPNAV_SPEED_UP), acceleration at most ``accel_m_s2``
    (WPNAV_ACCEL_Z). Without a profile the reference climbs at ``takeoff_speed_m_s`` at once."""

    speed_up_m_s: float  # m/s
    accel_m_s2: float  # m/s^2
    pos_gain_1_s: float  # 1/s
    spool_s: float  # s, motors at idle before the climb starts

    def climb_speed(self, remaining_m: float) -> float:
        """Speed (m/s, up) the reference should have with ``remaining_m`` still to climb (sqrt controller)."""
        k, a = self.pos_gain_1_s, self.accel_m_s2
        if remaining_m <= 0.0:
            return 0.0
        linear_m = a / (k * k)  # below this the controller is linear (P), above it sqrt-shaped
        if remaining_m <= linear_m:
            v = k * remaining_m
        else:
            v = math.sqrt(2.0 * a * (remaining_m - 0.5 * linear_m))
        return min(v, self.speed_up_m_s)


class CommandResult(Enum):
    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2


@dataclass(frozen=True, slots=True)
class EstimatedState:
    t_s: float
    pos_ned: np.ndarray
    vel_ned: np.ndarray
    q_ned_b: np.ndarray
    rates_b: np.ndarray


class Autopilot:
    def __init__(self, vehicle: VehicleParams, gains: AutopilotGains, trajectory: WaypointTrajectory,
                 ground_z_ned: float = 0.0) -> None:
        self.vehicle = vehicle
        self.gains = gains
        # the vehicle's derived figures, once (VehicleParams computes them on every access)
        self._weight_n = vehicle.weight_n
        self._thrust_max_n = vehicle.thrust_max_n
        self.trajectory = trajectory
        self.kp = np.array(gains.kp)
        self.kd = np.array(gains.kd)
        self.tilt_max_rad = math.radians(gains.tilt_max_deg)
        self.pos_period_s = 1.0 / gains.position_rate_hz
        self.ground_z_ned = ground_z_ned
        self.armed = False
        self.mode = FlightMode.MANUAL
        self.landed = True
        self.offboard = OffboardSetpoint()
        self.offboard_loss_timeout_s = OFFBOARD_LOSS_TIMEOUT_S
        self.offboard_stream_min_hz = OFFBOARD_STREAM_MIN_HZ
        self.offboard_stream_min_s = OFFBOARD_STREAM_MIN_S
        self._stream_start_t = -1.0  # when the current unbroken setpoint stream began; < 0: none
        self.offboard_loss_mode = FlightMode.HOLD
        self.offboard_losses = 0
        # position-control references
        self.r_d = np.zeros(3)
        self.v_d = np.zeros(3)
        self.a_d = np.zeros(3)
        self.yaw_d = 0.0
        self._takeoff_target_z = -1.0
        self.takeoff_profile: TakeoffProfile | None = None  # None: climb at gains.takeoff_speed_m_s
        self._takeoff_t0 = 0.0
        self._takeoff_v_m_s = 0.0  # the shaped reference's climb speed (up positive)
        self._next_pos_t = 0.0
        self._q_d = np.array([1.0, 0.0, 0.0, 0.0])
        self._thrust_n = 0.0
        self._land_timer_s = 0.0
        self._last_t = 0.0
        # ArduPilot GUIDED climb-rate control: its altitude target and when it last ran (< 0: never)
        self._climb_z_d = 0.0
        self._climb_last_t = -1.0
        self.mode_listeners: list = []  # callables(mode, armed) on every change
        # the position loop as the kernel runs it (sim.kernel.autopilot.A_*): the constants once, the rest in
        # kernel_ticks() and back in from_kernel()
        A = np.zeros(kernel.A_LEN)
        A[kernel.A_PERIOD] = self.pos_period_s
        A[kernel.A_MASS] = vehicle.mass_kg
        A[kernel.A_G] = G_M_S2
        A[kernel.A_KP : kernel.A_KP + 3] = self.kp
        A[kernel.A_KD : kernel.A_KD + 3] = self.kd
        A[kernel.A_TILT_MAX] = self.tilt_max_rad
        A[kernel.A_THRUST_MAX] = self._thrust_max_n
        A[kernel.A_DETECT_THRUST] = LAND_DETECT_THRUST_FRAC * self._weight_n
        self.kernel_state = A

    # ------------------------------------------------------------------ commands
    def _set_mode(self, mode: FlightMode, t_s: float) -> None:
        if mode is not self.mode:
            log.info("t=%.3f mode %s -> %s", t_s, self.mode.value, mode.value)
            self.mode = mode
            for f in self.mode_listeners:
                f(mode, self.armed)

    def arm(self, t_s: float, est: EstimatedState) -> CommandResult:
        if self.armed:
            return CommandResult.ACCEPTED
        if not self.landed:
            return CommandResult.DENIED
        self.armed = True
        self._hold_here(est)
        log.info("t=%.3f armed", t_s)
        for f in self.mode_listeners:
            f(self.mode, self.armed)
        return CommandResult.ACCEPTED

    def disarm(self, t_s: float, force: bool = False) -> CommandResult:
        if not self.armed:
            return CommandResult.ACCEPTED
        if not self.landed and not force:
            return CommandResult.DENIED
        self.armed = False
        self._set_mode(FlightMode.MANUAL, t_s)
        log.info("t=%.3f disarmed", t_s)
        for f in self.mode_listeners:
            f(self.mode, self.armed)
        return CommandResult.ACCEPTED

    def takeoff(self, t_s: float, est: EstimatedState, altitude_m: float | None = None) -> CommandResult:
        if not self.armed:
            return CommandResult.DENIED
        alt = altitude_m if altitude_m is not None else self.gains.takeoff_altitude_m
        self._hold_here(est)
        self._takeoff_target_z = self.ground_z_ned - alt
        self._takeoff_t0 = t_s
        self._takeoff_v_m_s = 0.0
        self._set_mode(FlightMode.TAKEOFF, t_s)
        return CommandResult.ACCEPTED

    def land(self, t_s: float, est: EstimatedState) -> CommandResult:
        if not self.armed:
            return CommandResult.DENIED
        self._hold_here(est)
        self._land_timer_s = 0.0
        self._set_mode(FlightMode.LAND, t_s)
        return CommandResult.ACCEPTED

    def set_mode(self, mode: FlightMode, t_s: float, est: EstimatedState) -> CommandResult:
        if mode is FlightMode.OFFBOARD:
            if not self.offboard_stream_ok(t_s):
                return CommandResult.DENIED
            self._set_mode(mode, t_s)
            return CommandResult.ACCEPTED
        if mode is FlightMode.LAND:
            return self.land(t_s, est)
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(t_s, est)
        if mode in (FlightMode.HOLD, FlightMode.POSITION):
            if self.mode is not mode:
                self._hold_here(est)
            self._set_mode(mode, t_s)
            return CommandResult.ACCEPTED
        if mode is FlightMode.MISSION:
            if self.trajectory.empty:
                return CommandResult.DENIED
            self._set_mode(mode, t_s)
            return CommandResult.ACCEPTED
        if mode is FlightMode.MANUAL:
            if self.armed and not self.landed:
                return CommandResult.DENIED
            self._set_mode(mode, t_s)
            return CommandResult.ACCEPTED
        return CommandResult.DENIED

    # offboard setpoint stream
    def set_offboard(self, sp: OffboardSetpoint) -> None:
        if self._stream_start_t < 0 or sp.t_s - self.offboard.t_s > 1.0 / self.offboard_stream_min_hz:
            self._stream_start_t = sp.t_s
        self.offboard = sp

    def offboard_stream_ok(self, t_s: float) -> bool:
        """PX4: setpoints faster than 2 Hz for at least 1 s before OFFBOARD is accepted."""
        sp = self.offboard
        if sp.kind is SetpointKind.NONE or self._stream_start_t < 0:
            return False
        if t_s - sp.t_s > 1.0 / self.offboard_stream_min_hz:
            return False
        return sp.t_s - self._stream_start_t >= self.offboard_stream_min_s - 1e-9

    def _hold_here(self, est: EstimatedState) -> None:
        self.r_d = est.pos_ned.copy()
        self.v_d = np.zeros(3)
        self.a_d = np.zeros(3)
        R = quat_to_rot(est.q_ned_b)
        self.yaw_d = math.atan2(R[1, 0], R[0, 0])

    def set_hover_state(self, est: EstimatedState) -> None:
        """Start armed and flying (scenarios with ``initial.state = "hover"``)."""
        self.armed = True
        self.landed = False
        self._hold_here(est)
        self.mode = FlightMode.HOLD
        self._thrust_n = self._weight_n

    # ----------------------------------------------------------------- control
    def next_event_t_s(self, t_s: float) -> float:
        """The first time after ``t_s`` at which :meth:`update` must run again: the next position-loop
        tick, or sooner in OFFBOARD (its setpoint-loss timer). Until then the control vector it filled
        holds (the attitude loop runs in the kernel at every physics step)."""
        nxt = next_event_t(self._next_pos_t, self.pos_period_s, t_s)
        if self.mode is FlightMode.OFFBOARD:
            nxt = min(nxt, t_s + OFFBOARD_CHECK_PERIOD_S)
        return nxt

    def held_until_s(self, est: EstimatedState) -> float:
        """Until when would every :meth:`update` leave the control vector as it is and change nothing but its
        time stamp (and the land detector's timer, reset)? For ever (``inf``) when disarmed, at idle on the
        ground or in MANUAL; until the next position-loop tick when flying in HOLD, POSITION, MISSION or LAND
        while the land detector cannot count (in MISSION; with the thrust above its threshold outside LAND;
        or ``HOLD_CLEARANCE_M`` above the height where it starts to look); otherwise not at all (``-inf``).
        The simulator may skip those updates in a compiled call, and tells :meth:`from_kernel`."""
        if not self.armed:
            return math.inf
        if self.landed:
            return math.inf if self.mode in (FlightMode.MANUAL, FlightMode.HOLD, FlightMode.POSITION) else -math.inf
        if self.mode is FlightMode.MANUAL:
            return math.inf
        if self.mode not in (FlightMode.HOLD, FlightMode.POSITION, FlightMode.MISSION, FlightMode.LAND):
            return -math.inf
        # in LAND the detector counts whatever the thrust: only the height keeps it idle
        thrust_n = -math.inf if self.mode is FlightMode.LAND else self._thrust_n
        detector_idle = (self.mode is FlightMode.MISSION  # not one of the land detector's modes
                         or kernel.land_detector_idle(thrust_n, LAND_DETECT_THRUST_FRAC * self._weight_n,
                                                      float(est.pos_ned[2]), self._detector_clear_z()))
        return self._next_pos_t if detector_idle else -math.inf  # update() ticks at t + 1e-12 >= _next_pos_t

    def _detector_clear_z(self) -> float:
        """Above this (NED z below it) the land detector cannot start counting before the next update."""
        return self.ground_z_ned - LAND_DETECT_HEIGHT_M - HOLD_CLEARANCE_M

    def kernel_ticks(self, est: EstimatedState) -> int:
        """Prepare :attr:`kernel_state` for a compiled call that runs this autopilot's later updates itself,
        and say how (``sim.kernel.autopilot.TICKS_*``): flying a mission, its position-loop ticks; flying in
        HOLD or POSITION, its ticks while the land detector cannot count; otherwise none, the updates held
        until :meth:`held_until_s`. Read the result back with :meth:`from_kernel`."""
        A = self.kernel_state
        flying = self.armed and not self.landed
        if flying and self.mode is FlightMode.MISSION:
            ticks = kernel.TICKS_MISSION
        elif flying and self.mode in (FlightMode.HOLD, FlightMode.POSITION):
            ticks = kernel.TICKS_HOLD
        else:
            ticks = kernel.TICKS_NONE
            A[kernel.A_HELD_UNTIL] = self.held_until_s(est)
        A[kernel.A_TICKS] = ticks
        A[kernel.A_NEXT_TICK] = self._next_pos_t
        A[kernel.A_LAST_T] = self._last_t
        if ticks != kernel.TICKS_NONE:
            A[kernel.A_DETECT_Z] = self._detector_clear_z()
            A[kernel.A_THRUST] = self._thrust_n
            A[kernel.A_QD : kernel.A_QD + 4] = self._q_d
            r = kernel.A_REF
            A[r + reference.REF_POS : r + reference.REF_POS + 3] = self.r_d
            A[r + reference.REF_VEL : r + reference.REF_VEL + 3] = self.v_d
            A[r + reference.REF_ACC : r + reference.REF_ACC + 3] = self.a_d
            A[r + reference.REF_YAW] = self.yaw_d
        return ticks

    def from_kernel(self) -> None:
        """The updates a compiled call ran (see :meth:`kernel_ticks`) happened, the last at
        ``kernel_state[A_LAST_T]``: their time stamp, the land detector's timer (reset, clear of the ground or
        above its thrust) and, with ticks, the position loop's reference, command and next tick."""
        A = self.kernel_state
        self._last_t = float(A[kernel.A_LAST_T])
        if self.armed and not self.landed:
            self._land_timer_s = 0.0
        ticks = int(A[kernel.A_TICKS])
        if ticks == kernel.TICKS_NONE:
            return
        self._next_pos_t = float(A[kernel.A_NEXT_TICK])
        self._thrust_n = float(A[kernel.A_THRUST])
        self._q_d[:] = A[kernel.A_QD : kernel.A_QD + 4]
        if ticks == kernel.TICKS_MISSION:
            r = kernel.A_REF
            self.r_d = A[r + reference.REF_POS : r + reference.REF_POS + 3].copy()
            self.v_d = A[r + reference.REF_VEL : r + reference.REF_VEL + 3].copy()
            self.a_d = A[r + reference.REF_ACC : r + reference.REF_ACC + 3].copy()
            self.yaw_d = float(A[r + reference.REF_YAW])

    def update(self, est: EstimatedState, C: np.ndarray) -> None:
        """Fill the kernel's control vector for the steps until :meth:`next_event_t_s` (its attitude and
        rate estimates, ``C_EST_*``, the kernel fills at every step from the noisy truth)."""
        t = est.t_s
        dt = t - self._last_t
        self._last_t = t
        self._update_land_detector(est, dt)
        if not self.armed:
            C[C_MODE] = MODE_OFF
            return
        if self.mode is FlightMode.OFFBOARD and t - self.offboard.t_s > self.offboard_loss_timeout_s:
            self.offboard_losses += 1
            log.warning("t=%.3f offboard setpoints lost for %.2f s: failsafe to %s",
                        t, t - self.offboard.t_s, self.offboard_loss_mode.value)
            self._hold_here(est)
            self._set_mode(self.offboard_loss_mode, t)
        if self.mode is FlightMode.MANUAL or (self.landed and self.mode in (FlightMode.HOLD, FlightMode.POSITION)):
            C[C_MODE] = MODE_IDLE
            return
        if self.mode is FlightMode.OFFBOARD and self.offboard.kind in (SetpointKind.ATTITUDE, SetpointKind.RATES):
            sp = self.offboard
            if sp.kind is SetpointKind.ATTITUDE:
                C[C_MODE] = MODE_ATTITUDE
                C[C_QD : C_QD + 4] = sp.q_ned_b
            else:
                C[C_MODE] = MODE_RATES
                C[C_WD : C_WD + 3] = sp.rates_b
            thrust_n = sp.thrust_n
            if sp.climb_rate_m_s is not None:  # ArduPilot GUIDED climb-rate semantics (addition)
                if self.landed and sp.climb_rate_m_s <= 0.0:
                    C[C_MODE] = MODE_IDLE  # stays on the ground, motors at idle
                    return
                thrust_n = self._climb_rate_thrust(est, dt, sp.climb_rate_m_s)
            C[C_THRUST] = min(max(thrust_n, 0.0), self._thrust_max_n)
            if self.landed and thrust_n > OFFBOARD_LIFTOFF_THRUST_FRAC * self._weight_n:
                self.landed = False
            return
        if (self.mode is FlightMode.TAKEOFF and self.takeoff_profile is not None and self.landed
                and t - self._takeoff_t0 < self.takeoff_profile.spool_s):
            C[C_MODE] = MODE_IDLE  # spooling up: the climb starts when the motors are at speed
            return
        if tick_due(self._next_pos_t, t):
            self._next_pos_t = next_tick_t(self._next_pos_t, self.pos_period_s, t)
            self._update_reference(est)
            self._position_control(est)
        C[C_MODE] = MODE_ATTITUDE
        C[C_QD : C_QD + 4] = self._q_d
        C[C_THRUST] = self._thrust_n

    def _update_reference(self, est: EstimatedState) -> None:
        t = est.t_s
        dt = self.pos_period_s
        if self.mode is FlightMode.TAKEOFF and self.takeoff_profile is not None:
            self.landed = False
            self._shaped_takeoff_reference(est, dt)
        elif self.mode is FlightMode.TAKEOFF:
            self.landed = False
            step = self.gains.takeoff_speed_m_s * dt
            if self.r_d[2] - step > self._takeoff_target_z:
                self.r_d[2] -= step
                self.v_d = np.array([0.0, 0.0, -self.gains.takeoff_speed_m_s])
            else:
                self.r_d[2] = self._takeoff_target_z
                self.v_d = np.zeros(3)
                if abs(est.pos_ned[2] - self._takeoff_target_z) < 0.1:
                    self._set_mode(FlightMode.HOLD, t)
            self.a_d = np.zeros(3)
        elif self.mode is FlightMode.LAND:
            v = self.gains.land_speed_m_s
            # ramp the reference down, but never far below the vehicle (no wind-up into the ground)
            self.r_d[2] = min(self.r_d[2] + v * dt, est.pos_ned[2] + 0.3)
            self.v_d = np.array([0.0, 0.0, v])
            self.a_d = np.zeros(3)
        elif self.mode is FlightMode.MISSION:
            p, vel, acc, yaw = self.trajectory.sample(t)
            self.r_d, self.v_d, self.a_d, self.yaw_d = p, vel, acc, yaw
        elif self.mode is FlightMode.OFFBOARD and self.offboard.kind is SetpointKind.POSITION:
            sp = self.offboard
            if sp.pos_ned is not None:
                self.r_d = sp.pos_ned.copy()
            else:
                self.r_d = est.pos_ned.copy()
            self.v_d = sp.vel_ned.copy() if sp.vel_ned is not None else np.zeros(3)
            self.a_d = sp.acc_ned.copy() if sp.acc_ned is not None else np.zeros(3)
            if sp.pos_ned is None:
                # velocity control: no position error feedback
                self.r_d = est.pos_ned.copy()
            if sp.yaw_rad is not None:
                self.yaw_d = sp.yaw_rad

    def _shaped_takeoff_reference(self, est: EstimatedState, dt: float) -> None:
        prof = self.takeoff_profile
        assert prof is not None
        remaining = self.r_d[2] - self._takeoff_target_z  # metres still to climb (NED: target above)
        v_want = prof.climb_speed(remaining)
        dv = prof.accel_m_s2 * dt
        v = min(max(v_want, self._takeoff_v_m_s - dv), self._takeoff_v_m_s + dv)
        a_up = (v - self._takeoff_v_m_s) / dt if dt > 0 else 0.0
        self._takeoff_v_m_s = v
        self.r_d[2] = max(self.r_d[2] - v * dt, self._takeoff_target_z)
        self.v_d = np.array([0.0, 0.0, -v])
        self.a_d = np.array([0.0, 0.0, -a_up])
        if abs(est.pos_ned[2] - self._takeoff_target_z) < 0.1:
            self.r_d[2] = self._takeoff_target_z
            self.v_d = np.zeros(3)
            self.a_d = np.zeros(3)
            self._set_mode(FlightMode.HOLD, est.t_s)

    def _position_control(self, est: EstimatedState) -> None:
        """Paper (5) and the attitude/thrust extraction (compiled: ``sim.kernel.autopilot.position_control``, which
        the kernel's own ticks run too, ``position_tick``)."""
        T = position_control(self.vehicle.mass_kg, G_M_S2, self.kp, self.kd, self.tilt_max_rad, self.yaw_d,
                               self.r_d, self.v_d, self.a_d, est.pos_ned, est.vel_ned, est.q_ned_b, self._q_d)
        self._thrust_n = 0.0 if self.mode is FlightMode.LAND and self.landed else clamp_thrust(T, self._thrust_max_n)
        if self.landed and self.mode is not FlightMode.LAND and self._thrust_n > LIFTOFF_THRUST_FRAC * self._weight_n:
            self.landed = False

    def _update_land_detector(self, est: EstimatedState, dt: float) -> None:
        """PX4-like: slow vertical speed, low rotation and low thrust for 1 s -> landed."""
        if not self.armed or self.landed:
            return
        near_ground = est.pos_ned[2] > self.ground_z_ned - LAND_DETECT_HEIGHT_M
        if not near_ground:
            self._land_timer_s = 0.0
            return
        w = est.rates_b
        still = abs(est.vel_ned[2]) < 0.25 and math.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2) < math.radians(20)
        low_thrust = self._thrust_n < LAND_DETECT_THRUST_FRAC * self._weight_n or self.mode is FlightMode.LAND
        if near_ground and still and low_thrust and self.mode in (FlightMode.LAND, FlightMode.HOLD,
                                                                   FlightMode.POSITION, FlightMode.OFFBOARD):
            # in LAND the controller keeps pushing down: require the reference to be below the vehicle
            if self.mode is not FlightMode.LAND or self.r_d[2] > est.pos_ned[2] + 0.1:
                self._land_timer_s += dt
        else:
            self._land_timer_s = 0.0
        if self._land_timer_s >= 1.0:
            self.landed = True
            self._land_timer_s = 0.0
            log.info("t=%.3f autopilot land detector: landed", est.t_s)
            if self.mode is FlightMode.LAND:
                self.disarm(est.t_s)

    # ------------------------------------------------ ArduPilot GUIDED (additions)
    # Used only by the MAVLink endpoint's ArduPilot personality; nothing above calls them.
    def engage_guided(self, t_s: float) -> CommandResult:
        """ArduPilot GUIDED / GUIDED_NOGPS: a setpoint takes effect at once (no PX4 prior-stream rule)."""
        if not self.armed or self.offboard.kind is SetpointKind.NONE:
            return CommandResult.DENIED
        self._set_mode(FlightMode.OFFBOARD, t_s)
        return CommandResult.ACCEPTED

    def _climb_rate_thrust(self, est: EstimatedState, dt: float, climb_rate_m_s: float) -> float:
        """Collective thrust (N) that tracks a climb rate, as ArduPilot's z controller does: the
        climb rate moves an altitude target (so 0 holds altitude); PD on it with the z gains of (5)."""
        z, vz = float(est.pos_ned[2]), float(est.vel_ned[2])
        if self._climb_last_t < 0.0 or est.t_s - self._climb_last_t > CLIMB_RESTART_GAP_S:
            self._climb_z_d = z  # (re)start: hold the altitude we are at
        self._climb_last_t = est.t_s
        vz_d = -climb_rate_m_s  # NED: down positive
        # bound the target to 0.5 m from the vehicle (no wind-up against the ground or a ceiling)
        self._climb_z_d = min(max(self._climb_z_d + vz_d * dt, z - 0.5), z + 0.5)
        a_z = self.kp[2] * (self._climb_z_d - z) + self.kd[2] * (vz_d - vz)
        _, qx, qy, _ = est.q_ned_b
        r22 = max(1.0 - 2.0 * (qx * qx + qy * qy), 0.5)  # body z along NED z; tilt compensation up to 60 deg
        return self.vehicle.mass_kg * (G_M_S2 - a_z) / r22
