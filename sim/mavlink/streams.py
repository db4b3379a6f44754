"""Telemetry: building each message from the simulator's state, and the stream scheduler.

Every timestamp is the simulator's: ``time_boot_ms`` / ``time_usec`` count simulated
time since the simulation started, HIGHRES_IMU carries the IMU sample's own time.
Streams run on the simulator's clock; an interval set with MAV_CMD_SET_MESSAGE_INTERVAL
is kept on average exactly (next due time += interval), without bursts after a stall.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from companion.core.frames import quat_to_euler, quat_to_rot
from companion.link._mav import MAVLink, Message, mav
from companion.link.msgids import MsgId
from sim.autopilot import FlightMode
from sim.kernel.autopilot import C_MODE, C_QD, C_THRUST, C_WD, MODE_ATTITUDE, MODE_RATES
from sim.mavlink.faults import FaultInjector
from sim.simulator import SimImuSample

if TYPE_CHECKING:
    from sim.mavlink.personalities import Personality
    from sim.simulator import Simulator

EPS_S = 1e-7  # time comparisons on the simulation grid
PWM_DISARMED_US = 1000
STATUSTEXT_LEN = 50
HIGHRES_FIELDS = 0x003F | 0x1000  # accel xyz, gyro xyz, temperature
IMU_TEMPERATURE_C = 25.0

_SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_SENSOR_BATTERY
            | mav.MAV_SYS_STATUS_PREARM_CHECK)
_CONTROL = (mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)

# withheld while the personality has no position fix (Personality.position_ok)
POSITION_MESSAGES = frozenset({MsgId.LOCAL_POSITION_NED, MsgId.GLOBAL_POSITION_INT, MsgId.HOME_POSITION,
                               MsgId.ODOMETRY})
_NOT_READY = mav.MAV_SYS_STATUS_PREARM_CHECK | mav.MAV_SYS_STATUS_SENSOR_GPS  # health bits during the warm-up

# streams that can be set with MAV_CMD_SET_MESSAGE_INTERVAL (HEARTBEAT is fixed at 1 Hz)
STREAMABLE = frozenset({
    MsgId.SYS_STATUS, MsgId.SYSTEM_TIME, MsgId.ATTITUDE, MsgId.ATTITUDE_QUATERNION, MsgId.LOCAL_POSITION_NED,
    MsgId.GLOBAL_POSITION_INT, MsgId.SERVO_OUTPUT_RAW, MsgId.ATTITUDE_TARGET, MsgId.HIGHRES_IMU,
    MsgId.TIMESYNC, MsgId.HOME_POSITION, MsgId.EXTENDED_SYS_STATE, MsgId.ODOMETRY,
    MsgId.ACTUATOR_OUTPUT_STATUS,
})
# one-shot MAV_CMD_REQUEST_MESSAGE: the streams plus these
REQUESTABLE = STREAMABLE | {MsgId.HEARTBEAT, MsgId.AUTOPILOT_VERSION, MsgId.STATUSTEXT}


def _i16(v: float) -> int:
    return int(max(-32768, min(32767, round(v))))


def statustext_messages(m: MAVLink, severity: int, text: str, chunk_id: int) -> list[Message]:
    """One STATUSTEXT, or MAVLink 2 chunks (same ``id``, rising ``chunk_seq``) for long texts."""
    data = text.encode("ascii", errors="replace")
    if len(data) <= STATUSTEXT_LEN:
        return [m.statustext_encode(severity, data)]
    chunks = [data[i : i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append(b"")  # the last chunk must be short (or empty) so the receiver knows it is the end
    return [m.statustext_encode(severity, c, id=chunk_id, chunk_seq=i) for i, c in enumerate(chunks)]


class MessageFactory:
    """Builds each message from the simulator's current state."""

    def __init__(self, sim: Simulator, personality: Personality, packer: MAVLink, boot_unix_us: int,
                 load_fn: Callable[[], float], errors_fn: Callable[[], tuple[int, int, int, int, int, int]]) -> None:
        self.sim = sim
        self.p = personality
        self.m = packer
        self.boot_unix_us = boot_unix_us
        self._load = load_fn
        self._errors = errors_fn
        self.faults = FaultInjector()  # --fault: what the autopilot says goes wrong (sim/mavlink/faults.py)
        self.last_heartbeat_wall = -math.inf
        self.timesync_sent_ns: dict[int, float] = {}  # our TIMESYNC requests, for the round trip
        self._builders: dict[int, Callable[[], Message | None]] = {
            MsgId.HEARTBEAT: self.heartbeat, MsgId.SYS_STATUS: self.sys_status, MsgId.SYSTEM_TIME: self.system_time,
            MsgId.ATTITUDE: self.attitude, MsgId.ATTITUDE_QUATERNION: self.attitude_quaternion,
            MsgId.LOCAL_POSITION_NED: self.local_position_ned, MsgId.GLOBAL_POSITION_INT: self.global_position_int,
            MsgId.SERVO_OUTPUT_RAW: self.servo_output_raw, MsgId.ATTITUDE_TARGET: self.attitude_target,
            MsgId.HIGHRES_IMU: self.highres_imu_latest, MsgId.TIMESYNC: self.timesync_request,
            MsgId.HOME_POSITION: self.home_position, MsgId.EXTENDED_SYS_STATE: self.extended_sys_state,
            MsgId.ODOMETRY: self.odometry, MsgId.ACTUATOR_OUTPUT_STATUS: self.actuator_output_status,
            MsgId.AUTOPILOT_VERSION: self.autopilot_version,
        }

    def build(self, msg_id: int) -> Message | None:
        if msg_id in POSITION_MESSAGES and not self.p.position_ok():
            return None  # no position fix yet (ArduPilot's realistic warm-up)
        b = self._builders.get(msg_id)
        return b() if b is not None else None

    # ------------------------------------------------------------------ clock
    def _t_s(self) -> float:
        t = self.sim.t_s
        return t + self.faults.time_offset_s(t) if self.faults else t

    @property
    def t_boot_ms(self) -> int:
        return round(self._t_s() * 1000.0) & 0xFFFFFFFF

    @property
    def t_usec(self) -> int:
        return round(self._t_s() * 1e6)

    # --------------------------------------------------------------- messages
    def heartbeat(self) -> Message:
        self.last_heartbeat_wall = time.monotonic()
        base, custom = self.p.heartbeat_modes()
        return self.m.heartbeat_encode(self.p.mav_type, self.p.mav_autopilot, base, custom, self.p.system_status(), 3)

    def sys_status(self) -> Message:
        armed = self.sim.autopilot.armed
        present = _SENSORS | _CONTROL
        enabled = _SENSORS | (_CONTROL if armed else 0)
        rx, drops, crc, framing, unknown, rejected = self._errors()
        drop_rate_cpct = min(10000, round(10000.0 * drops / max(1, rx + drops)))
        health = present if self.p.prearm_ok() else present & ~_NOT_READY
        return self.m.sys_status_encode(
            present, enabled, health, min(1000, round(self._load() * 1000.0)), 16200, -1, -1,
            drop_rate_cpct, min(drops, 65535), min(crc, 65535), min(framing, 65535), min(unknown, 65535),
            min(rejected, 65535))

    def system_time(self) -> Message:
        return self.m.system_time_encode(self.boot_unix_us + self.t_usec, self.t_boot_ms)

    def attitude(self) -> Message:
        est = self.sim.est
        r, p, y = quat_to_euler(est.q_ned_b)
        w = est.rates_b
        return self.m.attitude_encode(self.t_boot_ms, r, p, y, w[0], w[1], w[2])

    def attitude_quaternion(self) -> Message:
        est = self.sim.est
        q, w = est.q_ned_b, est.rates_b
        if self.faults:
            q = self.faults.quat(q, self.sim.t_s)
        return self.m.attitude_quaternion_encode(self.t_boot_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2])

    def local_position_ned(self) -> Message:
        est = self.sim.est
        p, v = est.pos_ned, est.vel_ned
        return self.m.local_position_ned_encode(self.t_boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])

    def global_position_int(self) -> Message:
        est = self.sim.est
        lat, lon, alt = self.p.origin.to_global(est.pos_ned)
        rel_mm = (float(self.p.home_ned[2]) - float(est.pos_ned[2])) * 1000.0
        yaw_deg = math.degrees(float(quat_to_euler(est.q_ned_b)[2])) % 360.0
        v = est.vel_ned * 100.0
        return self.m.global_position_int_encode(self.t_boot_ms, round(lat * 1e7), round(lon * 1e7),
                                                 round(alt * 1000.0), round(rel_mm), _i16(v[0]), _i16(v[1]),
                                                 _i16(v[2]), min(35999, round(yaw_deg * 100.0)))

    def odometry(self) -> Message:
        est = self.sim.est
        q = est.q_ned_b
        v_b = quat_to_rot(q).T @ est.vel_ned  # velocity in the child frame (body FRD), as PX4 sends it
        w = est.rates_b
        cov = [math.nan] + [0.0] * 20  # first element NaN: covariance unknown
        p = est.pos_ned
        return self.m.odometry_encode(self.t_usec, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, p[0], p[1], p[2],
                                      [q[0], q[1], q[2], q[3]], v_b[0], v_b[1], v_b[2], w[0], w[1], w[2], cov, cov,
                                      0, mav.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)

    def servo_output_raw(self) -> Message:
        sim = self.sim
        n = min(16, sim.vehicle.n_rotors)
        if sim.autopilot.armed:
            out = sim.motor_outputs()
            pwm = [round(sim.vehicle.pwm_from_output(float(s))) for s in out[:n]]
        else:
            pwm = [PWM_DISARMED_US] * n
        pwm += [0] * (16 - n)
        return self.m.servo_output_raw_encode(self.t_usec & 0xFFFFFFFF, 0, *pwm)

    def actuator_output_status(self) -> Message:
        out = self.sim.motor_outputs()
        n = min(32, len(out))
        act = [float(x) for x in out[:n]] + [0.0] * (32 - n)
        return self.m.actuator_output_status_encode(self.t_usec, n, act)

    def attitude_target(self) -> Message:
        sim = self.sim
        C = sim.C
        mode = int(C[C_MODE])
        ignore_rates = 0b0000_0111
        if mode == MODE_ATTITUDE:
            q = C[C_QD : C_QD + 4]
            mask, rates = ignore_rates, (0.0, 0.0, 0.0)
        elif mode == MODE_RATES:
            q = np.array([1.0, 0.0, 0.0, 0.0])
            w = C[C_WD : C_WD + 3]
            mask, rates = 0b1000_0000, (float(w[0]), float(w[1]), float(w[2]))
        else:  # off / idle on the ground: no attitude demand
            q = sim.est.q_ned_b
            mask, rates = ignore_rates, (0.0, 0.0, 0.0)
        thrust_n = float(C[C_THRUST]) if mode in (MODE_ATTITUDE, MODE_RATES) else 0.0
        thrust = sim.vehicle.thrust_norm_from_n(thrust_n)
        return self.m.attitude_target_encode(self.t_boot_ms, mask, [q[0], q[1], q[2], q[3]], *rates, thrust)

    def highres_imu(self, s: SimImuSample) -> Message:
        a, g = s.accel_b, s.gyro_b
        t = s.t_s + self.faults.time_offset_s(s.t_s) if self.faults else s.t_s
        return self.m.highres_imu_encode(round(t * 1e6), a[0], a[1], a[2], g[0], g[1], g[2], 0.0, 0.0, 0.0,
                                         0.0, 0.0, 0.0, IMU_TEMPERATURE_C, HIGHRES_FIELDS, 0)

    def highres_imu_latest(self) -> Message | None:
        s = self.sim.last_imu
        return self.highres_imu(s) if s is not None else None

    def timesync_request(self) -> Message:
        ns = round(self.sim.t_s * 1e9)
        self.timesync_sent_ns[ns] = self.sim.t_s
        if len(self.timesync_sent_ns) > 64:
            self.timesync_sent_ns.pop(next(iter(self.timesync_sent_ns)))
        return self.m.timesync_encode(0, ns)

    def home_position(self) -> Message:
        h = self.p.home_ned
        lat, lon, alt = self.p.origin.to_global(h)
        return self.m.home_position_encode(round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), h[0], h[1], h[2],
                                           [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.t_usec)

    def extended_sys_state(self) -> Message:
        ap = self.sim.autopilot
        if ap.landed:
            landed = mav.MAV_LANDED_STATE_ON_GROUND
        elif ap.mode is FlightMode.TAKEOFF:
            landed = mav.MAV_LANDED_STATE_TAKEOFF
        elif ap.mode is FlightMode.LAND:
            landed = mav.MAV_LANDED_STATE_LANDING
        else:
            landed = mav.MAV_LANDED_STATE_IN_AIR
        return self.m.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, landed)

    def autopilot_version(self) -> Message:
        custom = list(b"simquad0")
        return self.m.autopilot_version_encode(self.p.capabilities, self.p.flight_sw_version, 0, 0, 0, custom,
                                               [0] * 8, [0] * 8, 0, 0, 0x51_4D_00_00_00_00_00_01)


@dataclass(slots=True)
class Stream:
    msg_id: int
    interval_s: float
    next_t_s: float


SendFn = Callable[[Message], None]


class StreamScheduler:
    """Which messages stream, how often, and when each is next due (simulator clock)."""

    def __init__(self, factory: MessageFactory, personality: Personality, physics_dt_s: float, imu_rate_hz: float,
                 now_s: float) -> None:
        self.f = factory
        self.p = personality
        self.physics_dt_s = physics_dt_s
        self.imu_rate_hz = imu_rate_hz
        self.defaults_hz = dict(personality.default_rates_hz())
        self.streams: dict[int, Stream] = {MsgId.HEARTBEAT: Stream(MsgId.HEARTBEAT, 1.0, now_s)}
        self.imu: Stream | None = None
        self._imu_sum = [0.0] * 7  # samples, accel sum (3), gyro sum (3) since the last HIGHRES_IMU
        self.next_due_s = now_s
        for mid, hz in self.defaults_hz.items():
            self._start(mid, 1.0 / hz, now_s)
        self.next_due_s = self._min_due()

    # --------------------------------------------------------------- control
    def _start(self, msg_id: int, interval_s: float, now_s: float) -> None:
        s = Stream(msg_id, interval_s, now_s)
        if msg_id == MsgId.HIGHRES_IMU:
            self.imu = s
        else:
            self.streams[msg_id] = s
            self.next_due_s = min(self.next_due_s, now_s)

    def _stop(self, msg_id: int) -> None:
        if msg_id == MsgId.HIGHRES_IMU:
            self.imu = None
        else:
            self.streams.pop(msg_id, None)
        self.next_due_s = self._min_due()

    def _min_due(self) -> float:
        return min((s.next_t_s for s in self.streams.values()), default=math.inf)

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: -1 off, 0 default, > 0 interval in microseconds."""
        if msg_id not in STREAMABLE or not math.isfinite(interval_us):
            return mav.MAV_RESULT_DENIED
        if interval_us == -1:
            self._stop(msg_id)
            return mav.MAV_RESULT_ACCEPTED
        if interval_us == 0:
            hz = self.defaults_hz.get(msg_id)
            if hz is None:
                self._stop(msg_id)
            else:
                self._start(msg_id, 1.0 / hz, now_s)
            return mav.MAV_RESULT_ACCEPTED
        if interval_us < 0:
            return mav.MAV_RESULT_DENIED
        q = self.p.quantise_interval_us(interval_us)
        if q is None:
            return self.p.rejected_result
        self._start(msg_id, q / 1e6, now_s)
        return mav.MAV_RESULT_ACCEPTED

    def interval_us(self, msg_id: int) -> int:
        """For MESSAGE_INTERVAL: -1 off, 0 not available, else the effective interval."""
        if msg_id == MsgId.HIGHRES_IMU:
            s = self.imu
            if s is None:
                return -1
            return round(max(s.interval_s, 1.0 / self.imu_rate_hz) * 1e6)
        if msg_id not in STREAMABLE and msg_id != MsgId.HEARTBEAT:
            return 0
        st = self.streams.get(msg_id)
        if st is None:
            return -1
        return round(max(st.interval_s, self.physics_dt_s) * 1e6)

    # ------------------------------------------------------------------ tick
    def emit_due(self, t_s: float, send: SendFn) -> None:
        """Send every stream due at ``t_s`` (called after a physics step when ``t_s >= next_due_s``)."""
        for s in self.streams.values():
            if t_s + EPS_S >= s.next_t_s:
                msg = self.f.build(s.msg_id)
                if msg is not None:
                    send(msg)
                s.next_t_s += s.interval_s
                if s.next_t_s <= t_s + EPS_S:  # interval below the step, or we stalled: no burst
                    s.next_t_s = t_s + s.interval_s
        self.next_due_s = self._min_due()

    def on_imu(self, sample: SimImuSample, send: SendFn) -> None:
        s = self.imu
        if self.p.imu_interval_mean:
            # PX4 streams sensor_combined: the mean over its integration interval, here the whole time
            # since the previous HIGHRES_IMU (delta velocity and delta angle over dt), not one sample of it
            acc = self._imu_sum
            a, g = sample.accel_b, sample.gyro_b
            acc[0] += 1.0
            for i in range(3):
                acc[1 + i] += float(a[i])
                acc[4 + i] += float(g[i])
        if s is None or sample.t_s + EPS_S < s.next_t_s:
            return
        if self.p.imu_interval_mean:
            acc = self._imu_sum
            n = acc[0]
            sample = SimImuSample(sample.t_s, np.array(acc[1:4]) / n, np.array(acc[4:7]) / n)
            self._imu_sum = [0.0] * 7
        for out in self.f.faults.imu(sample):
            send(self.f.highres_imu(out))
        s.next_t_s += s.interval_s
        if s.next_t_s <= sample.t_s + EPS_S:
            s.next_t_s = sample.t_s + s.interval_s
