"""The one MAVLink decoder: pymavlink messages in, typed samples (``companion.core.samples``) out.

The live daemon and the log replay feed it the same way, one message at a time:
``decoder.decode(msg)`` returns a sample or ``None`` and never raises. Every sample is
stamped with the *vehicle's* clock (the message's ``time_usec`` / ``time_boot_ms``, both
time since the autopilot booted); messages without a timestamp (HEARTBEAT,
EXTENDED_SYS_STATE) get the latest vehicle time seen.

What is read, per quantity (one stream per quantity reaches the pipeline; a less
preferred stream is used only until the preferred one appears, then counted as
``superseded``):

* IMU (the one with ``id`` ``imu_id``): HIGHRES_IMU > SCALED_IMU > RAW_IMU. RAW_IMU is read only
  from ArduPilot, which fills it exactly like SCALED_IMU (mG and mrad/s from its filtered
  ``ins.get_accel()`` / ``get_gyro()``; the MAVLink definition says so: "On ArduPilot platforms,
  this message is identical to SCALED_IMU"); from PX4 and others it carries raw sensor counts
  and is ignored.
* Attitude: ATTITUDE_QUATERNION > ATTITUDE (Euler angles).
* Motor outputs (the vehicle's rotor count, or up to its highest ``motor_order`` index, in
  autopilot output order): PX4 prefers ACTUATOR_OUTPUT_STATUS (normalised, or PWM with
  ``actuator_output_status_is_pwm``), ArduPilot SERVO_OUTPUT_RAW (PWM, through the vehicle's
  output map; at or below ``pwm_min_us`` a motor is stopped). SERVO_OUTPUT_RAW's ``time_usec``
  is a uint32 that wraps every 71.6 min: it is unwrapped against the latest full vehicle time.
* LOCAL_POSITION_NED, EXTENDED_SYS_STATE (landed state), HEARTBEAT (armed, mode).

What the IMU numbers mean (the estimator must model the same thing, so the decoder
exposes the facts in :class:`ImuStreamInfo` without acting on them):

* PX4 sends ``sensor_combined``: accel and gyro are the *mean over the sensor's
  integration interval* (delta velocity / delta angle over its dt: IMU_INTEG_RATE, 200 Hz
  by default). At a MAVLink rate below that (250/100/50 Hz) each message is one such
  sample, the latest, *not* the mean over the message interval: the samples in between
  are not seen.
* ArduPilot sends its filtered ``ins.get_accel()`` / ``get_gyro()``: low-passed at
  INS_ACCEL_FILTER / INS_GYRO_FILTER (20 Hz on Copter by default, plus any harmonic
  notch), sampled at the message time.

Source filtering: the decoder follows one autopilot, (sysid, compid) from the config or
the first HEARTBEAT from component ``compid`` whose ``autopilot`` field is PX4 (12) or
ArduPilot (3) and whose type is not a GCS or an onboard controller. Everything from
any other system or component is counted as ``other_system``.

Reboot: vehicle times going backwards by more than ``reboot_tolerance_s``, on REBOOT_CONFIRM samples
in a row (one stray old-stamped frame is refused as stale, not taken for a reboot), mean the
autopilot restarted; it is counted and :meth:`MavlinkDecoder.take_reboot` returns True once, so the
daemon can reset its pipeline before feeding the next sample.

Bad input (non-finite or implausible fields, non-unit quaternions, stale timestamps)
is rejected and counted per message type and :class:`RejectReason`; only the fields the
decoder reads are checked (a NaN magnetometer does not cost an IMU sample). The one exception
is PX4's disarmed-output convention: NaN (and values <= 0, e.g. -1 of a reversible
motor) in ACTUATOR_OUTPUT_STATUS is a stopped motor, 0.0.

Cost: this runs per message at up to 1 kHz, so it is plain floats and tuples, one dict
look-up by message id, no numpy.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from companion.core.frames import G_M_S2, Quat
from companion.core.pipeline import IMPACT_ACCEL_LIMIT_M_S2
from companion.core.samples import (
    AttitudeSample,
    AutopilotMode,
    AutopilotStateSample,
    ImuSample,
    LandedState,
    LandedStateSample,
    LocalPosition,
    MotorOutputs,
)
from companion.core.vehicle import VehicleParams
from companion.link._mav import mav
from companion.link.modes import FLAG_ARMED, FLAG_CUSTOM, AutopilotKind, copter_mode_of, px4_mode_of

log = logging.getLogger(__name__)

Sample = ImuSample | AttitudeSample | MotorOutputs | LocalPosition | LandedStateSample | AutopilotStateSample

_U32 = 1 << 32
_U32_HALF = 1 << 31
_MG_TO_M_S2 = G_M_S2 / 1000.0  # SCALED_IMU / ArduPilot RAW_IMU accel unit: milli-g
_MRAD_TO_RAD = 1e-3  # their gyro unit: mrad/s
_HIGHRES_ACCEL_GYRO = 0x3F  # HIGHRES_IMU fields_updated bits 0..5: x/y/z acc, x/y/z gyro
_AUTOPILOT_OF_FIELD = {mav.MAV_AUTOPILOT_PX4: AutopilotKind.PX4,
                       mav.MAV_AUTOPILOT_ARDUPILOTMEGA: AutopilotKind.ARDUPILOT}
_NOT_AUTOPILOT_TYPES = frozenset({mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER})
_ANGLE_MAX_RAD = 2.0 * math.pi + 1e-3  # Euler angles: some senders use 0..2pi for yaw


REBOOT_CONFIRM = 3  # consecutive samples on a restarted clock before a reboot is declared
REBOOT_SPAN_S = 1.0  # and they lie this close together
REBOOT_LOG_FIRST = 10  # declared reboots logged one by one; after them every REBOOT_LOG_EVERY-th (all are counted)
REBOOT_LOG_EVERY = 1000


class RejectReason(Enum):
    NON_FINITE = "non_finite"  # NaN or Inf where a number is needed
    OUT_OF_RANGE = "out_of_range"  # finite but beyond what a sensor / estimator can report
    NOT_UNIT_QUATERNION = "not_unit_quaternion"
    STALE = "stale"  # time not after the previous sample of the same quantity (repeat, reordering)
    NOT_UPDATED = "not_updated"  # HIGHRES_IMU without fresh accel and gyro (fields_updated)
    TOO_FEW_OUTPUTS = "too_few_outputs"  # fewer outputs than the vehicle has motors (or another port)
    MALFORMED = "malformed"  # a field missing or of the wrong type (another dialect, a broken log)


class Quantity(Enum):
    """What a message measures; one stream per quantity reaches the pipeline."""

    IMU = "imu"
    ATTITUDE = "attitude"
    OUTPUTS = "outputs"


class OutputStream(Enum):
    ACTUATOR_OUTPUT_STATUS = "actuator_output_status"
    SERVO_OUTPUT_RAW = "servo_output_raw"


@dataclass(frozen=True, slots=True)
class DecoderConfig:
    vehicle: VehicleParams  # rotor count, output order and the PWM output map
    sysid: int | None = None  # follow this system; None: the first autopilot HEARTBEAT's
    compid: int = 1  # the autopilot's component (MAV_COMP_ID_AUTOPILOT1)
    autopilot: AutopilotKind | None = None  # None: from the followed HEARTBEAT's ``autopilot`` field
    output_stream: OutputStream | None = None  # preferred motor-output stream; None: by autopilot
    actuator_output_status_is_pwm: bool = False  # True: ACTUATOR_OUTPUT_STATUS carries PWM us (actuator_outputs)
    imu_is_interval_mean: bool | None = None  # None: by autopilot (PX4 True, ArduPilot False: low-passed)
    imu_period_s: float | None = None  # the IMU stream's requested period, s (None: unknown)
    imu_id: int = 0  # HIGHRES_IMU / RAW_IMU ``id`` of the IMU to use (0: the first); others are superseded
    reboot_tolerance_s: float = 0.5  # vehicle time may step back this much (stream reordering) without a reboot
    quat_norm_tol: float = 0.01  # |q| within 1 +- this (float32 on the wire), then normalised
    # the pipeline's own plausibility limit: a rigid impact at 2 m/s averages ~4000 m/s^2 over a 1 ms sample
    max_accel_m_s2: float = IMPACT_ACCEL_LIMIT_M_S2
    max_gyro_rad_s: float = 70.0  # 4000 deg/s, beyond any gyro's full scale
    max_pos_m: float = 100_000.0
    max_vel_m_s: float = 150.0

    def __post_init__(self) -> None:
        if self.sysid is not None and not 1 <= self.sysid <= 255:
            raise ValueError(f"sysid must be 1..255, got {self.sysid}")
        if not 0 <= self.compid <= 255:
            raise ValueError(f"compid must be 0..255, got {self.compid}")
        if not (math.isfinite(self.reboot_tolerance_s) and self.reboot_tolerance_s > 0.0):
            raise ValueError("reboot_tolerance_s must be positive")
        if self.imu_period_s is not None and not (math.isfinite(self.imu_period_s) and self.imu_period_s > 0.0):
            raise ValueError("imu_period_s must be positive")


@dataclass(frozen=True, slots=True)
class ImuStreamInfo:
    """What the IMU samples mean (for the estimator's input model)."""

    message: str | None  # the message type in use (HIGHRES_IMU, SCALED_IMU, RAW_IMU), None before the first
    autopilot: AutopilotKind | None
    is_interval_mean: bool | None  # True: mean over the sensor's integration interval (PX4); False: low-passed
    period_s: float | None  # the configured stream period, s
    measured_period_s: float | None  # running mean of the accepted samples' spacing, s


@dataclass(slots=True)
class DecodeCounters:
    decoded: dict[str, int] = field(default_factory=dict)  # samples produced, per message type
    rejected: dict[tuple[str, RejectReason], int] = field(default_factory=dict)
    superseded: dict[str, int] = field(default_factory=dict)  # a preferred stream of the same quantity is in use
    other_system: int = 0  # from a system / component other than the followed autopilot
    awaiting_autopilot: int = 0  # before the followed autopilot's first HEARTBEAT
    ignored: int = 0  # message types the decoder does not read
    reboots: int = 0
    time_wraps: int = 0  # SERVO_OUTPUT_RAW's uint32 time_usec carried into the next 2^32 us window
    rejected_n: int = 0  # sum of ``rejected``, kept as it grows: read per message by the daemon

    @property
    def rejected_total(self) -> int:
        return self.rejected_n

    def as_dict(self) -> dict[str, int]:
        """Flat ``name -> count`` (``decoded.HIGHRES_IMU``, ``rejected.HIGHRES_IMU.non_finite``, ...)."""
        d: dict[str, int] = {f"decoded.{k}": v for k, v in self.decoded.items()}
        d.update({f"rejected.{k}.{r.value}": v for (k, r), v in self.rejected.items()})
        d.update({f"superseded.{k}": v for k, v in self.superseded.items()})
        d.update(other_system=self.other_system, awaiting_autopilot=self.awaiting_autopilot, ignored=self.ignored,
                 reboots=self.reboots, time_wraps=self.time_wraps)
        return d


class _Reject(Exception):
    """Internal control flow: caught in ``decode`` and counted."""

    __slots__ = ("reason",)

    def __init__(self, reason: RejectReason) -> None:
        self.reason = reason


_NON_FINITE = RejectReason.NON_FINITE
_OUT_OF_RANGE = RejectReason.OUT_OF_RANGE
_NOT_UNIT = RejectReason.NOT_UNIT_QUATERNION
_STALE = RejectReason.STALE
_NOT_UPDATED = RejectReason.NOT_UPDATED
_TOO_FEW = RejectReason.TOO_FEW_OUTPUTS


def _vec3(x: Any, y: Any, z: Any, limit: float) -> tuple[float, float, float]:
    x, y, z = float(x), float(y), float(z)
    # NaN fails every comparison, so the range test alone would let it through: test finiteness first
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise _Reject(_NON_FINITE)
    if abs(x) > limit or abs(y) > limit or abs(z) > limit:
        raise _Reject(_OUT_OF_RANGE)
    return (x, y, z)


def _quat_from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """Body-to-NED quaternion of ZYX Euler angles (yaw, then pitch, then roll), w >= 0."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    w = cr * cp * cy + sr * sp * sy
    x = sr * cp * cy - cr * sp * sy
    y = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    return (w, x, y, z) if w >= 0.0 else (-w, -x, -y, -z)


_NAMES = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: "HEARTBEAT", mav.MAVLINK_MSG_ID_HIGHRES_IMU: "HIGHRES_IMU",
    mav.MAVLINK_MSG_ID_SCALED_IMU: "SCALED_IMU", mav.MAVLINK_MSG_ID_RAW_IMU: "RAW_IMU",
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "ATTITUDE_QUATERNION", mav.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
    mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: "ACTUATOR_OUTPUT_STATUS",
    mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: "SERVO_OUTPUT_RAW",
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "EXTENDED_SYS_STATE",
}
# preference within a quantity: lower rank wins
_IMU_RANK = {mav.MAVLINK_MSG_ID_HIGHRES_IMU: 0, mav.MAVLINK_MSG_ID_SCALED_IMU: 1, mav.MAVLINK_MSG_ID_RAW_IMU: 2}
_ATT_RANK = {mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0, mav.MAVLINK_MSG_ID_ATTITUDE: 1}
_SERVO_FIELDS = tuple(f"servo{i}_raw" for i in range(1, 17))  # SERVO_OUTPUT_RAW outputs 1..16 of port 0


class MavlinkDecoder:
    """Turns the followed autopilot's messages into samples on the vehicle's clock."""

    def __init__(self, cfg: DecoderConfig) -> None:
        self.cfg = cfg
        v = cfg.vehicle
        self._n_out = (max(v.motor_order) + 1) if v.motor_order else v.n_rotors
        self._pwm_min_us = float(v.pwm_min_us)
        self._pwm_span_us = float(v.pwm_max_us - v.pwm_min_us)
        self._pwm_limit_us = 3000.0  # beyond any servo / ESC pulse
        self.counters = DecodeCounters()
        self._handlers: dict[int, Callable[[Any], Sample | None]] = {
            mav.MAVLINK_MSG_ID_HIGHRES_IMU: self._highres_imu,
            mav.MAVLINK_MSG_ID_SCALED_IMU: self._scaled_imu,
            mav.MAVLINK_MSG_ID_RAW_IMU: self._raw_imu,
            mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: self._actuator_output_status,
            mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: self._servo_output_raw,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
        }
        self._src: tuple[int, int] | None = None
        self._kind: AutopilotKind | None = cfg.autopilot
        if cfg.sysid is not None and cfg.autopilot is not None:
            self._src = (cfg.sysid, cfg.compid)
        self._out_rank: dict[int, int] = {}
        self._set_output_ranks()
        self._reboot_pending = False
        self._back: list[float] = []  # vehicle times from before the clock's high-water mark, not yet a reboot
        # best stream rank seen per quantity; kept across a reboot (the same streams come back), cleared by reset()
        self._best: dict[Quantity, int] = {}
        self._clear_time_state()

    # ------------------------------------------------------------------ state
    def _clear_time_state(self) -> None:
        self._t_max_s = -math.inf  # latest (largest) vehicle time seen since boot
        self._t_last: dict[Quantity | int, float] = {}  # per quantity (or message id): last accepted sample time
        self._imu_msg: str | None = None
        self._imu_dt_mean_s: float | None = None
        self._back = []

    def _set_output_ranks(self) -> None:
        pref = self.cfg.output_stream
        if pref is None and self._kind is not None:
            pref = (OutputStream.SERVO_OUTPUT_RAW if self._kind is AutopilotKind.ARDUPILOT
                    else OutputStream.ACTUATOR_OUTPUT_STATUS)
        aos, sor = mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
        self._out_rank = {sor: 0, aos: 1} if pref is OutputStream.SERVO_OUTPUT_RAW else {aos: 0, sor: 1}

    def reset(self) -> None:
        """Forget times and stream choices (keeps the followed autopilot); idempotent."""
        self._clear_time_state()
        self._best.clear()
        self._reboot_pending = False

    def take_reboot(self) -> bool:
        """True once after an autopilot reboot was detected (then reset the pipeline)."""
        r = self._reboot_pending
        self._reboot_pending = False
        return r

    @property
    def source(self) -> tuple[int, int] | None:
        """(sysid, compid) of the followed autopilot, None until it is known."""
        return self._src

    @property
    def autopilot(self) -> AutopilotKind | None:
        return self._kind

    @property
    def t_latest_s(self) -> float:
        """The latest vehicle time seen, s (0.0 before the first timestamped message)."""
        return self._t_max_s if self._t_max_s > -math.inf else 0.0

    @property
    def imu_stream(self) -> ImuStreamInfo:
        mean = self.cfg.imu_is_interval_mean
        if mean is None and self._kind is not None:
            mean = self._kind is AutopilotKind.PX4
        return ImuStreamInfo(message=self._imu_msg, autopilot=self._kind, is_interval_mean=mean,
                             period_s=self.cfg.imu_period_s, measured_period_s=self._imu_dt_mean_s)

    # ----------------------------------------------------------------- decode
    def decode(self, msg: Any) -> Sample | None:
        """The sample this message carries, or None (ignored, filtered or rejected: counted). Never raises."""
        try:
            # not ``msg.id``: HIGHRES_IMU and RAW_IMU have a field ``id`` (the IMU's index) that shadows it
            msg_id = msg.get_msgId()
        except AttributeError:
            self.counters.ignored += 1
            return None
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return self._guard(msg_id, self._heartbeat, msg)
        h = self._handlers.get(msg_id)
        if h is None:
            self.counters.ignored += 1
            return None
        try:
            src = (msg.get_srcSystem(), msg.get_srcComponent())
        except AttributeError:
            self._reject(msg_id, RejectReason.MALFORMED)
            return None
        if src != self._src:
            if self._src is None:
                self.counters.awaiting_autopilot += 1
            else:
                self.counters.other_system += 1
            return None
        return self._guard(msg_id, h, msg)

    def _guard(self, msg_id: int, h: Callable[[Any], Sample | None], msg: Any) -> Sample | None:
        try:
            s = h(msg)
        except _Reject as e:
            self._reject(msg_id, e.reason)
            return None
        except Exception:  # a broken frame or another dialect's message must never stop the daemon
            log.debug("malformed message %s", msg_id, exc_info=True)
            self._reject(msg_id, RejectReason.MALFORMED)
            return None
        if s is not None:
            name = _NAMES[msg_id]
            d = self.counters.decoded
            d[name] = d.get(name, 0) + 1
        return s

    def _reject(self, msg_id: int, reason: RejectReason) -> None:
        key = (_NAMES.get(msg_id, str(msg_id)), reason)
        c = self.counters
        c.rejected[key] = c.rejected.get(key, 0) + 1
        c.rejected_n += 1

    def _supersede(self, msg_id: int) -> None:
        name = _NAMES[msg_id]
        s = self.counters.superseded
        s[name] = s.get(name, 0) + 1

    def _preferred(self, q: Quantity, rank: int, msg_id: int) -> bool:
        """Whether this stream is the one in use for ``q`` (a better one seen supersedes it)."""
        best = self._best.get(q)
        if best is None or rank < best:
            self._best[q] = rank
            return True
        if rank > best:
            self._supersede(msg_id)
            return False
        return True

    def _time(self, t_s: float, key: Quantity | int) -> float:
        """Check a vehicle time against the clock (a reboot restarts it) and this quantity's last sample
        (stale: rejected); advance the clock."""
        if t_s < self._t_max_s - self.cfg.reboot_tolerance_s:
            # a reboot restarts every stream: confirmed by REBOOT_CONFIRM samples in a row, all from the new
            # clock (within REBOOT_SPAN_S of each other); one stray old-stamped frame is refused, not a reboot
            back = self._back
            if back and abs(t_s - back[-1]) > REBOOT_SPAN_S:
                back.clear()
            back.append(t_s)
            if len(back) < REBOOT_CONFIRM:
                raise _Reject(_STALE)
            back.clear()
            self.counters.reboots += 1
            n = self.counters.reboots
            if n <= REBOOT_LOG_FIRST or n % REBOOT_LOG_EVERY == 0:  # a hostile link must not fill the log
                log.warning("autopilot time went back from %.3f s to %.3f s: reboot (%d so far; after %d, "
                            "one in %d is logged)", self._t_max_s, t_s, n, REBOOT_LOG_FIRST, REBOOT_LOG_EVERY)
            self._clear_time_state()
            self._reboot_pending = True
        elif self._back:
            self._back.clear()
        last = self._t_last.get(key)
        if last is not None and t_s <= last:
            raise _Reject(_STALE)
        if t_s > self._t_max_s:
            self._t_max_s = t_s
        return t_s

    def _accept_time(self, key: Quantity | int, t_s: float) -> None:
        self._t_last[key] = t_s

    # ---------------------------------------------------------------- messages
    def _heartbeat(self, msg: Any) -> AutopilotStateSample | None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        kind = _AUTOPILOT_OF_FIELD.get(msg.autopilot)
        if self._src is None:
            c = self.cfg
            if (src[1] != c.compid or (c.sysid is not None and src[0] != c.sysid) or kind is None
                    or (c.autopilot is not None and kind is not c.autopilot) or msg.type in _NOT_AUTOPILOT_TYPES):
                self.counters.other_system += 1
                return None
            self._src = src
            if self._kind is None:
                self._kind = kind
                self._set_output_ranks()
            log.info("following autopilot %s at system %d component %d", kind.name, src[0], src[1])
        elif src != self._src or msg.type in _NOT_AUTOPILOT_TYPES:
            self.counters.other_system += 1
            return None
        base, custom = int(msg.base_mode), int(msg.custom_mode)
        mode = AutopilotMode.OTHER  # custom_mode means nothing without the flag, or from another autopilot
        if base & FLAG_CUSTOM:
            if kind is AutopilotKind.PX4:
                mode = px4_mode_of(custom)
            elif kind is AutopilotKind.ARDUPILOT:
                mode = copter_mode_of(custom)
        return AutopilotStateSample(t_s=self.t_latest_s, armed=bool(base & FLAG_ARMED), mode=mode,
                                    custom_mode=custom)

    def _imu(self, msg_id: int, t_s: float, accel: tuple[Any, Any, Any], gyro: tuple[Any, Any, Any],
             accel_scale: float, gyro_scale: float) -> ImuSample | None:
        if not self._preferred(Quantity.IMU, _IMU_RANK[msg_id], msg_id):
            return None
        c = self.cfg
        a = _vec3(accel[0] * accel_scale, accel[1] * accel_scale, accel[2] * accel_scale, c.max_accel_m_s2)
        g = _vec3(gyro[0] * gyro_scale, gyro[1] * gyro_scale, gyro[2] * gyro_scale, c.max_gyro_rad_s)
        t = self._time(t_s, Quantity.IMU)
        last = self._t_last.get(Quantity.IMU)
        if last is not None:
            dt = t - last
            m = self._imu_dt_mean_s
            self._imu_dt_mean_s = dt if m is None else m + 0.01 * (dt - m)  # ~100-sample running mean
        self._accept_time(Quantity.IMU, t)
        self._imu_msg = _NAMES[msg_id]
        return ImuSample(t_s=t, accel_b=a, gyro_b=g)

    def _highres_imu(self, msg: Any) -> ImuSample | None:
        if msg.id != self.cfg.imu_id:  # the field ``id`` (IMU index), which shadows the class's message id
            self._supersede(mav.MAVLINK_MSG_ID_HIGHRES_IMU)
            return None
        if msg.fields_updated & _HIGHRES_ACCEL_GYRO != _HIGHRES_ACCEL_GYRO:
            raise _Reject(_NOT_UPDATED)
        return self._imu(mav.MAVLINK_MSG_ID_HIGHRES_IMU, msg.time_usec * 1e-6, (msg.xacc, msg.yacc, msg.zacc),
                         (msg.xgyro, msg.ygyro, msg.zgyro), 1.0, 1.0)

    def _scaled_imu(self, msg: Any) -> ImuSample | None:
        return self._imu(mav.MAVLINK_MSG_ID_SCALED_IMU, msg.time_boot_ms * 1e-3, (msg.xacc, msg.yacc, msg.zacc),
                         (msg.xgyro, msg.ygyro, msg.zgyro), _MG_TO_M_S2, _MRAD_TO_RAD)

    def _raw_imu(self, msg: Any) -> ImuSample | None:
        if self._kind is not AutopilotKind.ARDUPILOT:
            self.counters.ignored += 1  # raw sensor counts (PX4 and others): no unit to convert
            return None
        if msg.id != self.cfg.imu_id:
            self._supersede(mav.MAVLINK_MSG_ID_RAW_IMU)
            return None
        return self._imu(mav.MAVLINK_MSG_ID_RAW_IMU, msg.time_usec * 1e-6, (msg.xacc, msg.yacc, msg.zacc),
                         (msg.xgyro, msg.ygyro, msg.zgyro), _MG_TO_M_S2, _MRAD_TO_RAD)

    def _attitude_sample(self, msg_id: int, t_s: float, q: Quat, rates: tuple[Any, Any, Any]) -> AttitudeSample:
        w = _vec3(rates[0], rates[1], rates[2], self.cfg.max_gyro_rad_s)
        t = self._time(t_s, Quantity.ATTITUDE)
        self._accept_time(Quantity.ATTITUDE, t)
        return AttitudeSample(t_s=t, q_ned_b=q, rates_b=w)

    def _attitude_quaternion(self, msg: Any) -> AttitudeSample | None:
        mid = mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
        if not self._preferred(Quantity.ATTITUDE, _ATT_RANK[mid], mid):
            return None
        w, x, y, z = float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4)
        if not (math.isfinite(w) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise _Reject(_NON_FINITE)
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if abs(n - 1.0) > self.cfg.quat_norm_tol:
            raise _Reject(_NOT_UNIT)
        return self._attitude_sample(mid, msg.time_boot_ms * 1e-3, (w / n, x / n, y / n, z / n),
                                     (msg.rollspeed, msg.pitchspeed, msg.yawspeed))

    def _attitude(self, msg: Any) -> AttitudeSample | None:
        mid = mav.MAVLINK_MSG_ID_ATTITUDE
        if not self._preferred(Quantity.ATTITUDE, _ATT_RANK[mid], mid):
            return None
        r, p, y = _vec3(msg.roll, msg.pitch, msg.yaw, _ANGLE_MAX_RAD)
        return self._attitude_sample(mid, msg.time_boot_ms * 1e-3, _quat_from_euler(r, p, y),
                                     (msg.rollspeed, msg.pitchspeed, msg.yawspeed))

    def _local_position_ned(self, msg: Any) -> LocalPosition:
        c = self.cfg
        p = _vec3(msg.x, msg.y, msg.z, c.max_pos_m)
        v = _vec3(msg.vx, msg.vy, msg.vz, c.max_vel_m_s)
        mid = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        t = self._time(msg.time_boot_ms * 1e-3, mid)
        self._accept_time(mid, t)
        return LocalPosition(t_s=t, pos_ned=p, vel_ned=v)

    def _outputs(self, msg_id: int, t_s: float, outputs: tuple[float, ...]) -> MotorOutputs:
        t = self._time(t_s, Quantity.OUTPUTS)
        self._accept_time(Quantity.OUTPUTS, t)
        return MotorOutputs(t_s=t, outputs=outputs)

    def _actuator_output_status(self, msg: Any) -> MotorOutputs | None:
        mid = mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
        if not self._preferred(Quantity.OUTPUTS, self._out_rank[mid], mid):
            return None
        n = self._n_out
        if msg.active < n or len(msg.actuator) < n:
            raise _Reject(_TOO_FEW)
        if self.cfg.actuator_output_status_is_pwm:
            outs = self._from_pwm(msg.actuator[:n])
        else:
            vals: list[float] = []
            for a in msg.actuator[:n]:
                a = float(a)
                if a > 0.0:
                    if a > 1.0:
                        raise _Reject(_NON_FINITE if a == math.inf else _OUT_OF_RANGE)
                    vals.append(a)
                elif a != a or a >= -1.0:  # NaN (PX4: disarmed), 0, or down to -1 (reversible, disarmed): stopped
                    vals.append(0.0)
                else:
                    raise _Reject(_NON_FINITE if a == -math.inf else _OUT_OF_RANGE)
            outs = tuple(vals)
        return self._outputs(mid, msg.time_usec * 1e-6, outs)

    def _from_pwm(self, pwm: Any) -> tuple[float, ...]:
        lo, span, limit = self._pwm_min_us, self._pwm_span_us, self._pwm_limit_us
        vals: list[float] = []
        for p in pwm:
            p = float(p)
            if not math.isfinite(p):
                raise _Reject(_NON_FINITE)
            if p < 0.0 or p > limit:
                raise _Reject(_OUT_OF_RANGE)
            # at or below the minimum (disarmed 900-1000 us, or 0: channel off) the motor is stopped
            s = (p - lo) / span
            vals.append(0.0 if s <= 0.0 else (1.0 if s >= 1.0 else s))
        return tuple(vals)

    def _servo_output_raw(self, msg: Any) -> MotorOutputs | None:
        mid = mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
        if not self._preferred(Quantity.OUTPUTS, self._out_rank[mid], mid):
            return None
        n = self._n_out
        if n > len(_SERVO_FIELDS) or msg.port != 0:
            raise _Reject(_TOO_FEW)
        outs = self._from_pwm([getattr(msg, name) for name in _SERVO_FIELDS[:n]])
        return self._outputs(mid, self._unwrap_us(int(msg.time_usec)) * 1e-6, outs)

    def _unwrap_us(self, raw_us: int) -> int:
        """A uint32 microsecond time, placed in the 2^32 us window nearest to the latest full time."""
        raw_us &= _U32 - 1
        if self._t_max_s == -math.inf:
            return raw_us  # nothing to place it against: the first 71.6 min since boot
        ref = round(self._t_max_s * 1e6)
        c = (ref - ref % _U32) + raw_us
        if c - ref > _U32_HALF:
            c -= _U32
        elif ref - c > _U32_HALF:
            c += _U32
        if c < 0:
            c = raw_us
        if ref - c > self.cfg.reboot_tolerance_s * 1e6:
            return raw_us  # back in time: a reboot (the caller counts it), and the new boot starts at 0
        if c // _U32 > ref // _U32:
            self.counters.time_wraps += 1
        return c

    def _extended_sys_state(self, msg: Any) -> LandedStateSample:
        try:
            state = LandedState(int(msg.landed_state))
        except ValueError:
            raise _Reject(_OUT_OF_RANGE) from None
        return LandedStateSample(t_s=self.t_latest_s, state=state)
