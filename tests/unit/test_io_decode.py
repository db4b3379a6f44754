"""companion.io.decode: the simulator's own messages (its MessageFactory, packed and parsed
as on the wire) decode to the simulator's state; time, sources and bad input are handled."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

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
from companion.io.decode import DecoderConfig, MavlinkDecoder, OutputStream, RejectReason
from companion.link._mav import MAVLink, Message, mav
from companion.link.modes import AutopilotKind, Px4MainMode, px4_custom_mode
from sim.mavlink.personalities import make_personality
from sim.mavlink.streams import PWM_DISARMED_US, MessageFactory
from sim.scenario import load_scenario
from sim.simulator import Simulator
from tests.simtools import motors_off

F32 = dict(rtol=1e-6, atol=1e-6)  # float32 on the wire
PX4, AP = AutopilotKind.PX4, AutopilotKind.ARDUPILOT
NAN, INF = math.nan, math.inf
U32 = 1 << 32


@dataclass
class Rig:
    sim: Simulator
    f: MessageFactory
    tx: MAVLink
    dec: MavlinkDecoder

    def wire(self, msg: Message, src: tuple[int, int] = (1, 1)) -> Message:
        """``msg`` as the daemon receives it: packed by ``src`` and parsed."""
        self.tx.srcSystem, self.tx.srcComponent = src
        out = mav.MAVLink(None).parse_char(bytearray(msg.pack(self.tx)))
        assert out is not None
        return out

    def feed(self, msg: Message, src: tuple[int, int] = (1, 1)) -> object:
        return self.dec.decode(self.wire(msg, src))

    def steps(self, n: int) -> None:
        for _ in range(n):
            self.sim.step()


def make_rig(kind: AutopilotKind, heartbeat: bool = True, **cfg: object) -> Rig:
    sim = Simulator(load_scenario("hover"), seed=3, record_truth=False)
    p = make_personality(kind, sim, lambda sev, text: None)
    tx = mav.MAVLink(None, 1, 1)
    f = MessageFactory(sim, p, tx, 0, lambda: 0.0, lambda: (0, 0, 0, 0, 0, 0))
    rig = Rig(sim, f, tx, MavlinkDecoder(DecoderConfig(vehicle=sim.vehicle, **cfg)))  # type: ignore[arg-type]
    rig.steps(40)
    if heartbeat:
        assert isinstance(rig.feed(f.heartbeat()), AutopilotStateSample)
    return rig


@pytest.fixture(params=[PX4, AP], ids=["px4", "ardupilot"])
def rig(request: pytest.FixtureRequest) -> Rig:
    return make_rig(request.param)


# ------------------------------------------------------------------ values
def test_highres_imu_is_the_simulated_sample(rig: Rig) -> None:
    s = rig.sim.last_imu
    assert s is not None
    out = rig.feed(rig.f.highres_imu(s))
    assert isinstance(out, ImuSample)
    assert out.t_s == pytest.approx(round(s.t_s * 1e6) * 1e-6, abs=1e-12)
    np.testing.assert_allclose(out.accel_b, s.accel_b, **F32)
    np.testing.assert_allclose(out.gyro_b, s.gyro_b, **F32)
    assert rig.dec.imu_stream.message == "HIGHRES_IMU"
    assert rig.dec.imu_stream.is_interval_mean is (rig.dec.autopilot is PX4)


def test_attitude_quaternion_and_local_position_are_the_estimate(rig: Rig) -> None:
    est = rig.sim.est
    att = rig.feed(rig.f.attitude_quaternion())
    assert isinstance(att, AttitudeSample)
    assert att.t_s == pytest.approx(round(rig.sim.t_s * 1e3) * 1e-3)
    np.testing.assert_allclose(att.q_ned_b, est.q_ned_b, **F32)
    assert att.rates_b is not None
    np.testing.assert_allclose(att.rates_b, est.rates_b, **F32)
    pos = rig.feed(rig.f.local_position_ned())
    assert isinstance(pos, LocalPosition)
    np.testing.assert_allclose(pos.pos_ned, est.pos_ned, **F32)
    np.testing.assert_allclose(pos.vel_ned, est.vel_ned, **F32)


def test_attitude_euler_is_the_fallback_until_the_quaternion_arrives() -> None:
    rig = make_rig(PX4)
    est = rig.sim.est
    att = rig.feed(rig.f.attitude())
    assert isinstance(att, AttitudeSample)
    q = np.array(att.q_ned_b)
    q_true = np.array(est.q_ned_b) * (1.0 if est.q_ned_b[0] >= 0 else -1.0)
    np.testing.assert_allclose(q, q_true, atol=1e-6)
    rig.steps(5)
    assert isinstance(rig.feed(rig.f.attitude_quaternion()), AttitudeSample)
    rig.steps(5)
    assert rig.feed(rig.f.attitude()) is None
    assert rig.dec.counters.superseded == {"ATTITUDE": 1}


def test_actuator_output_status_is_the_motor_outputs() -> None:
    rig = make_rig(PX4)
    out = rig.feed(rig.f.actuator_output_status())
    assert isinstance(out, MotorOutputs)
    assert len(out.outputs) == rig.sim.vehicle.n_rotors
    np.testing.assert_allclose(out.outputs, rig.sim.motor_outputs(), **F32)
    assert out.t_s == pytest.approx(rig.sim.t_s, abs=1e-6)


def test_servo_output_raw_round_trips_through_the_pwm_map() -> None:
    rig = make_rig(AP)
    v = rig.sim.vehicle
    out = rig.feed(rig.f.servo_output_raw())
    assert isinstance(out, MotorOutputs)
    # the simulator rounds to whole microseconds: half a microsecond of the PWM span
    np.testing.assert_allclose(out.outputs, rig.sim.motor_outputs(), atol=0.5 / (v.pwm_max_us - v.pwm_min_us) + 1e-12)
    pwm = [v.pwm_from_output(s) for s in out.outputs]
    assert pwm == [float(getattr(rig.wire(rig.f.servo_output_raw()), f"servo{i + 1}_raw")) for i in range(4)]


def test_disarmed_outputs_are_stopped_motors() -> None:
    rig = make_rig(AP)
    motors_off(rig.sim)
    rig.steps(3)
    out = rig.feed(rig.f.servo_output_raw())
    assert isinstance(out, MotorOutputs) and out.outputs == (0.0,) * 4
    # a PWM below the vehicle's minimum (900 us disarmed on many ESCs) or 0 (channel off)
    rig.steps(1)
    msg = rig.tx.servo_output_raw_encode(rig.f.t_usec & 0xFFFFFFFF, 0, 900, 0, PWM_DISARMED_US, 950, *[0] * 12)
    out = rig.feed(msg)
    assert isinstance(out, MotorOutputs) and out.outputs == (0.0,) * 4
    # PX4's conventions: NaN (disarmed), -1 (reversible motor disarmed), 0
    px = make_rig(PX4)
    msg = px.tx.actuator_output_status_encode(px.f.t_usec, 4, [NAN, -1.0, 0.0, 0.5] + [0.0] * 28)
    out = px.feed(msg)
    assert isinstance(out, MotorOutputs) and out.outputs == (0.0, 0.0, 0.0, 0.5)


def test_extended_sys_state_and_heartbeat_take_the_latest_vehicle_time(rig: Rig) -> None:
    assert rig.dec.t_latest_s == 0.0  # nothing timestamped yet
    rig.feed(rig.f.attitude_quaternion())
    t = rig.dec.t_latest_s
    assert t == pytest.approx(rig.sim.t_s, abs=1e-3)
    ls = rig.feed(rig.f.extended_sys_state())
    assert isinstance(ls, LandedStateSample) and ls.t_s == t and ls.state is LandedState.IN_AIR
    hb = rig.feed(rig.f.heartbeat())
    assert isinstance(hb, AutopilotStateSample) and hb.t_s == t
    assert hb.armed
    assert hb.mode is AutopilotMode.HOLD  # hover scenario: PX4 AUTO.LOITER, ArduPilot LOITER
    assert hb.custom_mode == rig.f.p.heartbeat_modes()[1]


def test_heartbeat_disarmed_and_offboard_modes() -> None:
    rig = make_rig(PX4)
    off = px4_custom_mode(Px4MainMode.OFFBOARD)
    hb = rig.feed(rig.tx.heartbeat_encode(2, 12, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, off, 3, 3))
    assert isinstance(hb, AutopilotStateSample)
    assert not hb.armed and hb.mode is AutopilotMode.OFFBOARD and hb.custom_mode == off
    # without the custom-mode flag custom_mode means nothing
    hb = rig.feed(rig.tx.heartbeat_encode(2, 12, mav.MAV_MODE_FLAG_SAFETY_ARMED, off, 3, 3))
    assert isinstance(hb, AutopilotStateSample) and hb.armed and hb.mode is AutopilotMode.OTHER


# --------------------------------------------------------------- preference
def test_highres_imu_supersedes_scaled_and_raw_imu() -> None:
    rig = make_rig(AP)
    t_ms = 1000
    # ArduPilot's units: mG and mrad/s (RAW_IMU filled like SCALED_IMU)
    s = rig.feed(rig.tx.raw_imu_encode(t_ms * 1000, 10, -20, -1000, 100, -200, 300, 0, 0, 0))
    assert isinstance(s, ImuSample)
    np.testing.assert_allclose(s.accel_b, (0.0980665, -0.196133, -9.80665), rtol=1e-9)
    np.testing.assert_allclose(s.gyro_b, (0.1, -0.2, 0.3), rtol=1e-9)
    s = rig.feed(rig.tx.scaled_imu_encode(t_ms + 4, 0, 0, -1000, 0, 0, 0, 0, 0, 0))
    assert isinstance(s, ImuSample) and s.t_s == pytest.approx(1.004)
    assert rig.feed(rig.tx.raw_imu_encode((t_ms + 8) * 1000, 0, 0, -1000, 0, 0, 0, 0, 0, 0)) is None
    s = rig.feed(rig.tx.highres_imu_encode((t_ms + 12) * 1000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 25, 0x3F))
    assert isinstance(s, ImuSample) and rig.dec.imu_stream.message == "HIGHRES_IMU"
    assert rig.feed(rig.tx.scaled_imu_encode(t_ms + 16, 0, 0, -1000, 0, 0, 0, 0, 0, 0)) is None
    assert rig.dec.counters.superseded == {"RAW_IMU": 1, "SCALED_IMU": 1}
    assert rig.dec.counters.decoded["HIGHRES_IMU"] == 1


def test_only_the_configured_imu_is_used() -> None:
    rig = make_rig(PX4)
    second = rig.tx.highres_imu_encode(T_US, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 25, 0x3F, 1)
    assert rig.feed(second) is None
    first = rig.tx.highres_imu_encode(T_US, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 25, 0x3F, 0)
    assert isinstance(rig.feed(first), ImuSample)
    assert rig.dec.counters.superseded == {"HIGHRES_IMU": 1}


def test_px4_raw_imu_is_raw_counts_and_ignored() -> None:
    rig = make_rig(PX4)
    assert rig.feed(rig.tx.raw_imu_encode(10_000, 10, -20, -1000, 100, -200, 300, 0, 0, 0)) is None
    assert "decoded.RAW_IMU" not in rig.dec.counters.as_dict()


@pytest.mark.parametrize(("kind", "preferred", "other"), [
    (PX4, "ACTUATOR_OUTPUT_STATUS", "SERVO_OUTPUT_RAW"), (AP, "SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS")])
def test_one_output_stream_is_used(kind: AutopilotKind, preferred: str, other: str) -> None:
    rig = make_rig(kind)
    build = {"ACTUATOR_OUTPUT_STATUS": rig.f.actuator_output_status, "SERVO_OUTPUT_RAW": rig.f.servo_output_raw}
    for _ in range(3):
        rig.steps(2)
        assert isinstance(rig.feed(build[preferred]()), MotorOutputs)
        assert rig.feed(build[other]()) is None
    assert rig.dec.counters.decoded[preferred] == 3
    assert rig.dec.counters.superseded == {other: 3}


def test_configured_output_stream_wins() -> None:
    rig = make_rig(PX4, output_stream=OutputStream.SERVO_OUTPUT_RAW)
    assert isinstance(rig.feed(rig.f.servo_output_raw()), MotorOutputs)
    rig.steps(1)
    assert rig.feed(rig.f.actuator_output_status()) is None


# ------------------------------------------------------------------- time
def test_servo_output_raw_time_is_unwrapped() -> None:
    rig = make_rig(AP)
    pwm = [1500] * 4 + [0] * 12
    t_full_us = 3 * U32 + U32 - 2000  # 2 ms before the 4th wrap (~4.8 h after boot)
    rig.feed(rig.tx.highres_imu_encode(t_full_us, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 25, 0x3F))
    before = rig.feed(rig.tx.servo_output_raw_encode((t_full_us + 1000) & 0xFFFFFFFF, 0, *pwm))
    after = rig.feed(rig.tx.servo_output_raw_encode((t_full_us + 3000) & 0xFFFFFFFF, 0, *pwm))
    assert isinstance(before, MotorOutputs) and isinstance(after, MotorOutputs)
    assert before.t_s == pytest.approx((t_full_us + 1000) * 1e-6, abs=1e-9)
    assert after.t_s == pytest.approx((t_full_us + 3000) * 1e-6, abs=1e-9)
    assert rig.dec.counters.time_wraps == 1
    assert rig.dec.counters.reboots == 0


def test_servo_output_raw_alone_keeps_counting_across_the_wrap() -> None:
    rig = make_rig(AP)
    pwm = [1500] * 4 + [0] * 12
    ts = [U32 - 3000 + 2500 * i for i in range(4)]
    out = [rig.feed(rig.tx.servo_output_raw_encode(t & 0xFFFFFFFF, 0, *pwm)) for t in ts]
    assert [o.t_s for o in out] == pytest.approx([t * 1e-6 for t in ts], abs=1e-9)  # type: ignore[union-attr]


def test_reboot_is_detected_once_and_streams_restart() -> None:
    rig = make_rig(PX4)
    q = (1.0, 0.0, 0.0, 0.0)
    assert isinstance(rig.feed(rig.tx.attitude_quaternion_encode(100_000, *q, 0, 0, 0)), AttitudeSample)
    # a small step back (another stream's older stamp) is no reboot, but a repeat of this stream is stale
    assert isinstance(rig.feed(rig.tx.local_position_ned_encode(99_800, 0, 0, -1, 0, 0, 0)), LocalPosition)
    assert rig.feed(rig.tx.attitude_quaternion_encode(99_900, *q, 0, 0, 0)) is None
    assert rig.dec.counters.rejected == {("ATTITUDE_QUATERNION", RejectReason.STALE): 1}
    assert not rig.dec.take_reboot()
    # one stray frame with an old stamp is refused, not a reboot
    assert rig.feed(rig.tx.attitude_quaternion_encode(50, *q, 0, 0, 0)) is None
    assert isinstance(rig.feed(rig.tx.attitude_quaternion_encode(100_010, *q, 0, 0, 0)), AttitudeSample)
    assert rig.dec.counters.reboots == 0 and not rig.dec.take_reboot()
    # the autopilot restarts: its clock begins again (confirmed on the third sample of the new clock)
    assert rig.feed(rig.tx.attitude_quaternion_encode(330, *q, 0, 0, 0)) is None
    assert rig.feed(rig.tx.local_position_ned_encode(340, 0, 0, -1, 0, 0, 0)) is None
    assert rig.dec.counters.reboots == 0
    s = rig.feed(rig.tx.attitude_quaternion_encode(350, *q, 0, 0, 0))
    assert isinstance(s, AttitudeSample) and s.t_s == pytest.approx(0.35)
    assert rig.dec.counters.reboots == 1
    assert rig.dec.take_reboot()
    assert not rig.dec.take_reboot()
    assert isinstance(rig.feed(rig.tx.local_position_ned_encode(360, 0, 0, -1, 0, 0, 0)), LocalPosition)
    assert rig.dec.t_latest_s == pytest.approx(0.36)


# ------------------------------------------------------------------ sources
def test_only_the_autopilot_is_followed() -> None:
    rig = make_rig(PX4, heartbeat=False)
    f, tx = rig.f, rig.tx
    # before any heartbeat nothing is known to be the autopilot
    assert rig.feed(f.attitude_quaternion()) is None
    assert rig.dec.counters.awaiting_autopilot == 1
    # a GCS, an onboard controller (component 191) and a generic component are not followed
    assert rig.feed(tx.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3), (255, 190)) is None
    assert rig.feed(tx.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, 12, 0, 0, 0, 3), (1, 191)) is None
    assert rig.feed(tx.heartbeat_encode(2, mav.MAV_AUTOPILOT_GENERIC, 0, 0, 0, 3), (3, 1)) is None
    assert rig.dec.source is None
    # the first real autopilot at component 1 is
    assert isinstance(rig.feed(f.heartbeat(), (2, 1)), AutopilotStateSample)
    assert rig.dec.source == (2, 1) and rig.dec.autopilot is PX4
    rig.steps(2)
    assert isinstance(rig.feed(f.attitude_quaternion(), (2, 1)), AttitudeSample)
    rig.steps(2)
    assert rig.feed(f.attitude_quaternion(), (1, 1)) is None  # another vehicle
    assert rig.feed(f.heartbeat(), (1, 1)) is None
    assert rig.feed(f.local_position_ned(), (2, 191)) is None  # the companion's own echo
    assert rig.dec.counters.other_system == 3 + 3


def test_configured_sysid_and_autopilot_need_no_heartbeat() -> None:
    rig = make_rig(AP, heartbeat=False, sysid=7, autopilot=AP)
    assert isinstance(rig.feed(rig.f.attitude_quaternion(), (7, 1)), AttitudeSample)
    assert rig.feed(rig.f.heartbeat(), (1, 1)) is None
    assert rig.dec.imu_stream.is_interval_mean is False  # ArduPilot: low-passed


# ---------------------------------------------------------------- bad input
Builder = Callable[[MAVLink, float], Message]
T_US = 20_000_000


def _vals(n: int, i: int, bad: float, good: float = 0.1) -> list[float]:
    return [bad if k == i else good for k in range(n)]


def _highres(i: int) -> Builder:
    def b(tx: MAVLink, bad: float) -> Message:
        v = _vals(6, i, bad)
        return tx.highres_imu_encode(T_US, *v, 0, 0, 0, 0, 0, 0, 25, 0x3F)
    return b


def _att_q(i: int) -> Builder:
    def b(tx: MAVLink, bad: float) -> Message:
        v = [1.0, 0.0, 0.0, 0.0, 0.1, 0.1, 0.1]
        v[i] = bad
        return tx.attitude_quaternion_encode(T_US // 1000, *v)
    return b


def _att(i: int) -> Builder:
    return lambda tx, bad: tx.attitude_encode(T_US // 1000, *_vals(6, i, bad))


def _lpos(i: int) -> Builder:
    return lambda tx, bad: tx.local_position_ned_encode(T_US // 1000, *_vals(6, i, bad))


def _aos(i: int) -> Builder:
    return lambda tx, bad: tx.actuator_output_status_encode(T_US, 4, _vals(4, i, bad, 0.4) + [0.0] * 28)


FLOAT_FIELDS = (
    [(f"HIGHRES_IMU.{n}", _highres(i)) for i, n in enumerate(["xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro"])]
    + [(f"ATTITUDE_QUATERNION.{n}", _att_q(i))
       for i, n in enumerate(["q1", "q2", "q3", "q4", "rollspeed", "pitchspeed", "yawspeed"])]
    + [(f"ATTITUDE.{n}", _att(i))
       for i, n in enumerate(["roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"])]
    + [(f"LOCAL_POSITION_NED.{n}", _lpos(i)) for i, n in enumerate(["x", "y", "z", "vx", "vy", "vz"])]
    + [(f"ACTUATOR_OUTPUT_STATUS.actuator[{i}]", _aos(i)) for i in range(4)]
)


@pytest.mark.parametrize("bad", [NAN, INF, -INF], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize(("field", "build"), FLOAT_FIELDS, ids=[f for f, _ in FLOAT_FIELDS])
def test_non_finite_fields_are_rejected_and_counted(field: str, build: Builder, bad: float) -> None:
    rig = make_rig(PX4)
    out = rig.feed(build(rig.tx, bad))
    msg_type = field.split(".")[0]
    if msg_type == "ACTUATOR_OUTPUT_STATUS" and math.isnan(bad):
        # PX4's disarmed convention, not an error: a stopped motor
        assert isinstance(out, MotorOutputs) and 0.0 in out.outputs
        return
    assert out is None
    assert rig.dec.counters.rejected == {(msg_type, RejectReason.NON_FINITE): 1}
    assert rig.dec.counters.as_dict()[f"rejected.{msg_type}.non_finite"] == 1
    # the good message after it decodes: one bad frame does not poison the stream
    assert rig.feed(build(rig.tx, 0.2)) is not None or msg_type == "ATTITUDE_QUATERNION"


def test_fields_the_decoder_does_not_use_may_be_nan() -> None:
    rig = make_rig(PX4)
    msg = rig.tx.highres_imu_encode(T_US, 0, 0, -9.8, 0, 0, 0, NAN, NAN, NAN, NAN, NAN, NAN, NAN, 0x3F)
    assert isinstance(rig.feed(msg), ImuSample)


@pytest.mark.parametrize(("name", "build", "reason"), [
    ("HIGHRES_IMU", lambda tx: tx.highres_imu_encode(T_US, 0, 0, 1e5, 0, 0, 0, 0, 0, 0, 0, 0, 0, 25, 0x3F),
     RejectReason.OUT_OF_RANGE),
    ("HIGHRES_IMU", lambda tx: tx.highres_imu_encode(T_US, 0, 0, -9.8, 0, 0, 100.0, 0, 0, 0, 0, 0, 0, 25, 0x3F),
     RejectReason.OUT_OF_RANGE),
    ("HIGHRES_IMU", lambda tx: tx.highres_imu_encode(T_US, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 25, 0x1C0),
     RejectReason.NOT_UPDATED),
    ("ATTITUDE_QUATERNION", lambda tx: tx.attitude_quaternion_encode(T_US // 1000, 0.9, 0, 0, 0, 0, 0, 0),
     RejectReason.NOT_UNIT_QUATERNION),
    ("ATTITUDE_QUATERNION", lambda tx: tx.attitude_quaternion_encode(T_US // 1000, 0, 0, 0, 0, 0, 0, 0),
     RejectReason.NOT_UNIT_QUATERNION),
    ("LOCAL_POSITION_NED", lambda tx: tx.local_position_ned_encode(T_US // 1000, 0, 0, 0, 0, 0, 1e5),
     RejectReason.OUT_OF_RANGE),
    ("ACTUATOR_OUTPUT_STATUS", lambda tx: tx.actuator_output_status_encode(T_US, 4, [0.5, 1.5, 0, 0] + [0.0] * 28),
     RejectReason.OUT_OF_RANGE),
    ("ACTUATOR_OUTPUT_STATUS", lambda tx: tx.actuator_output_status_encode(T_US, 3, [0.5] * 32),
     RejectReason.TOO_FEW_OUTPUTS),
    ("EXTENDED_SYS_STATE", lambda tx: tx.extended_sys_state_encode(0, 9), RejectReason.OUT_OF_RANGE),
])
def test_implausible_values_are_rejected(name: str, build: Callable[[MAVLink], Message],
                                         reason: RejectReason) -> None:
    rig = make_rig(PX4)
    assert rig.feed(build(rig.tx)) is None
    assert rig.dec.counters.rejected == {(name, reason): 1}


def test_servo_pwm_out_of_range_is_rejected() -> None:
    rig = make_rig(AP)
    assert rig.feed(rig.tx.servo_output_raw_encode(1000, 0, 1500, 1500, 1500, 60000, *[0] * 12)) is None
    assert rig.feed(rig.tx.servo_output_raw_encode(2000, 1, *[1500] * 16)) is None  # port 1: outputs 17..32
    assert rig.dec.counters.rejected == {("SERVO_OUTPUT_RAW", RejectReason.OUT_OF_RANGE): 1,
                                         ("SERVO_OUTPUT_RAW", RejectReason.TOO_FEW_OUTPUTS): 1}


def test_uninteresting_and_broken_messages_are_ignored() -> None:
    rig = make_rig(PX4)
    assert rig.feed(rig.tx.system_time_encode(0, 1000)) is None
    assert rig.dec.decode(object()) is None
    bad = mav.MAVLink_bad_data(bytearray(b"\xfd\x00"), "junk")
    assert rig.dec.decode(bad) is None
    assert rig.dec.counters.ignored == 3
    assert rig.dec.counters.rejected_total == 0


def test_counters_as_dict_is_flat() -> None:
    rig = make_rig(PX4)
    rig.feed(rig.f.attitude_quaternion())
    d = rig.dec.counters.as_dict()
    assert d["decoded.HEARTBEAT"] == 1 and d["decoded.ATTITUDE_QUATERNION"] == 1
    assert {"other_system", "awaiting_autopilot", "ignored", "reboots", "time_wraps"} <= d.keys()
    assert all(isinstance(v, int) for v in d.values())


def test_reset_forgets_times_and_stream_choices() -> None:
    rig = make_rig(AP)
    assert isinstance(rig.feed(rig.tx.highres_imu_encode(T_US, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 25, 0x3F)),
                      ImuSample)
    assert rig.feed(rig.tx.scaled_imu_encode(T_US // 1000 + 1, 0, 0, -1000, 0, 0, 0, 0, 0, 0)) is None
    rig.dec.reset()
    rig.dec.reset()  # idempotent
    assert rig.dec.t_latest_s == 0.0 and not rig.dec.take_reboot()
    assert isinstance(rig.feed(rig.tx.scaled_imu_encode(5, 0, 0, -1000, 0, 0, 0, 0, 0, 0)), ImuSample)
    assert rig.dec.source == (1, 1)  # still following the same autopilot


def test_a_configured_autopilot_kind_must_match_the_heartbeat() -> None:
    rig = make_rig(PX4, heartbeat=False, autopilot=AP)
    assert rig.feed(rig.f.heartbeat()) is None  # a PX4 heartbeat, but ArduPilot was asked for
    assert rig.dec.source is None and rig.dec.counters.other_system == 1
