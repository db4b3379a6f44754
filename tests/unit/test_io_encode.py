"""companion.io.encode: SET_ATTITUDE_TARGET round trip through the simulator's own decoder and
the PX4 / ArduPilot personalities; the safety check; the command encoders."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core.control.command import SetpointCommand
from companion.core.frames import euler_to_quat
from companion.io.encode import (
    TYPE_MASK_ATTITUDE,
    TYPE_MASK_RATES,
    SetpointEncoder,
    UnsafeSetpoint,
    encode_param_set,
    encode_set_mode,
    encode_setpoint,
    px4_hold_custom_mode,
    px4_offboard_custom_mode,
    set_message_interval,
)
from companion.link._mav import Message, mav
from companion.link.modes import GUID_OPTIONS_THRUST_AS_THRUST, AutopilotKind, CopterMode, Px4MainMode
from sim.autopilot import SetpointKind
from sim.mavlink.params import ParamDef, ParamEncoding, ParamStore, ParamType
from sim.mavlink.personalities import ArduPilotPersonality, Personality, make_personality
from sim.mavlink.setpoints import decode_attitude_target
from sim.scenario import load_scenario
from sim.simulator import Simulator

PX4, AP = AutopilotKind.PX4, AutopilotKind.ARDUPILOT
TILT_MAX_DEG = 35.0
NAN, INF = math.nan, math.inf
TX = mav.MAVLink(None, 245, 191)


def wire(msg: Message) -> Message:
    out = mav.MAVLink(None).parse_char(bytearray(msg.pack(TX)))
    assert out is not None
    return out


def personality(kind: AutopilotKind, guid_options: int | None = None) -> Personality:
    sim = Simulator(load_scenario("hover"), seed=3, record_truth=False)
    p = make_personality(kind, sim, lambda sev, text: None)
    if isinstance(p, ArduPilotPersonality):
        assert p.set_copter_mode(CopterMode.GUIDED) == mav.MAV_RESULT_ACCEPTED
        if guid_options is not None:
            p.params.set("GUID_OPTIONS", guid_options)
    return p


def command(p: Personality, roll_deg: float = 0.0, pitch_deg: float = 0.0, yaw_deg: float = 0.0,
            thrust_n: float | None = None, climb_m_s: float = 0.0,
            rates_b: tuple[float, float, float] | None = None) -> SetpointCommand:
    v = p.sim.vehicle
    q = euler_to_quat(math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg))
    t = v.weight_n if thrust_n is None else thrust_n
    return SetpointCommand(t_s=1.0, q_ned_b=(float(q[0]), float(q[1]), float(q[2]), float(q[3])), thrust_n=t,
                           thrust_norm=v.thrust_norm_from_n(t), climb_rate_m_s=climb_m_s, rates_b=rates_b)


def fly(p: Personality, enc: SetpointEncoder, cmd: SetpointCommand):  # type: ignore[no-untyped-def]
    """What the simulated autopilot makes of the encoded message."""
    m = wire(enc.encode(TX, cmd, 12_345))
    assert (m.target_system, m.target_component, m.time_boot_ms) == (1, 1, 12_345)
    target = decode_attitude_target(m.type_mask, m.q, m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust)
    sp = p.attitude_setpoint(target)
    assert sp is not None
    return m, sp


ATTITUDES = [(0.0, 0.0, 0.0), (10.0, -5.0, 90.0), (-20.0, 15.0, -170.0), (0.0, 34.9, 45.0), (24.0, -24.0, 180.0)]


@pytest.mark.parametrize(("roll", "pitch", "yaw"), ATTITUDES)
@pytest.mark.parametrize("thrust_w", [0.3, 1.0, 1.6])
@pytest.mark.parametrize("kind", [PX4, AP], ids=["px4", "ardupilot-thrust"])
def test_attitude_and_thrust_round_trip(kind: AutopilotKind, roll: float, pitch: float, yaw: float,
                                        thrust_w: float) -> None:
    p = personality(kind, guid_options=GUID_OPTIONS_THRUST_AS_THRUST)
    enc = SetpointEncoder(autopilot=kind, target_system=1, target_component=1, tilt_max_deg=TILT_MAX_DEG)
    cmd = command(p, roll, pitch, yaw, thrust_n=thrust_w * p.sim.vehicle.weight_n)
    m, sp = fly(p, enc, cmd)
    assert m.type_mask == TYPE_MASK_ATTITUDE
    assert sp.kind is SetpointKind.ATTITUDE
    q_cmd = np.array(cmd.q_ned_b) * np.sign(cmd.q_ned_b[0])
    np.testing.assert_allclose(sp.q_ned_b, q_cmd, atol=1e-6)
    assert sp.thrust_n == pytest.approx(cmd.thrust_n, abs=1e-3)
    assert sp.climb_rate_m_s is None


def test_quaternion_sign_is_canonical() -> None:
    p = personality(PX4)
    enc = SetpointEncoder(autopilot=PX4, target_system=1, target_component=1, tilt_max_deg=TILT_MAX_DEG)
    cmd = command(p, 5.0, 5.0, 120.0)
    neg = replace(cmd, q_ned_b=tuple(-c for c in cmd.q_ned_b))  # type: ignore[arg-type]
    m = wire(enc.encode(TX, neg, 0))
    assert m.q[0] > 0.0
    np.testing.assert_allclose(m.q, cmd.q_ned_b, atol=1e-7)


@pytest.mark.parametrize("climb", [-3.0, -1.5, -0.4, 0.0, 0.7, 2.5, 4.0])
def test_ardupilot_climb_rate_round_trip(climb: float) -> None:
    p = personality(AP, guid_options=0)
    up, down = p.params.get("WPNAV_SPEED_UP") / 100.0, p.params.get("WPNAV_SPEED_DN") / 100.0
    enc = SetpointEncoder(autopilot=AP, target_system=1, target_component=1, tilt_max_deg=TILT_MAX_DEG,
                          thrust_is_climb_rate=True, climb_up_m_s=up, climb_down_m_s=down)
    cmd = command(p, 3.0, -4.0, 30.0, thrust_n=0.2 * p.sim.vehicle.weight_n, climb_m_s=climb)
    m, sp = fly(p, enc, cmd)
    # the autopilot's climb-rate range: beyond it the thrust field saturates, as the autopilot would
    assert sp.climb_rate_m_s == pytest.approx(min(up, max(-down, climb)), abs=1e-5)
    assert m.thrust == pytest.approx(0.5, abs=1e-7) if climb == 0.0 else True
    np.testing.assert_allclose(sp.q_ned_b, cmd.q_ned_b, atol=1e-6)


@pytest.mark.parametrize("kind", [PX4, AP])
def test_body_rates_round_trip(kind: AutopilotKind) -> None:
    p = personality(kind, guid_options=GUID_OPTIONS_THRUST_AS_THRUST)
    enc = SetpointEncoder(autopilot=kind, target_system=1, target_component=1, tilt_max_deg=TILT_MAX_DEG)
    cmd = command(p, 50.0, 0.0, 0.0, rates_b=(0.5, -1.25, 3.0))  # the informational attitude is not checked
    m, sp = fly(p, enc, cmd)
    assert m.type_mask == TYPE_MASK_RATES and list(m.q) == [0.0, 0.0, 0.0, 0.0]
    assert sp.kind is SetpointKind.RATES
    np.testing.assert_allclose(sp.rates_b, cmd.rates_b, rtol=1e-7)
    assert sp.thrust_n == pytest.approx(cmd.thrust_n, abs=1e-3)


def test_encode_setpoint_is_the_encoder() -> None:
    p = personality(PX4)
    cmd = command(p, 1.0, 2.0, 3.0)
    a = encode_setpoint(TX, cmd, autopilot=PX4, time_boot_ms=7, target_system=1, target_component=1,
                        tilt_max_deg=TILT_MAX_DEG)
    enc = SetpointEncoder(autopilot=PX4, target_system=1, target_component=1, tilt_max_deg=TILT_MAX_DEG)
    b = enc.encode(TX, cmd, 7)
    assert a.pack(TX) == b.pack(TX)


# ------------------------------------------------------------------ safety
def _base() -> SetpointCommand:
    q = euler_to_quat(0.1, -0.1, 1.0)
    return SetpointCommand(t_s=2.0, q_ned_b=(float(q[0]), float(q[1]), float(q[2]), float(q[3])), thrust_n=15.0,
                           thrust_norm=0.45, climb_rate_m_s=0.3)


def _pitched(deg: float) -> tuple[float, float, float, float]:
    q = euler_to_quat(0.0, math.radians(deg), 0.0)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


UNSAFE = {
    "q-nan": {"q_ned_b": (NAN, 0.0, 0.0, 0.0)},
    "q-inf": {"q_ned_b": (1.0, INF, 0.0, 0.0)},
    "q-not-unit": {"q_ned_b": (1.1, 0.0, 0.0, 0.0)},
    "q-zero": {"q_ned_b": (0.0, 0.0, 0.0, 0.0)},
    "q-three": {"q_ned_b": (1.0, 0.0, 0.0)},
    "tilt-36": {"q_ned_b": _pitched(36.0)},
    "upside-down": {"q_ned_b": (0.0, 1.0, 0.0, 0.0)},
    "thrust-nan": {"thrust_norm": NAN},
    "thrust-neg": {"thrust_norm": -0.01},
    "thrust-over": {"thrust_norm": 1.01},
    "thrust-n-inf": {"thrust_n": INF},
    "climb-nan": {"climb_rate_m_s": NAN},
    "t-nan": {"t_s": NAN},
    "rates-nan": {"rates_b": (0.0, NAN, 0.0)},
    "rates-fast": {"rates_b": (0.0, 0.0, 10.5)},
    "rates-two": {"rates_b": (0.0, 0.0)},
}


@pytest.mark.parametrize("change", UNSAFE.values(), ids=UNSAFE.keys())
@pytest.mark.parametrize("climb_mode", [False, True], ids=["thrust", "climb"])
def test_unsafe_setpoints_raise(change: dict[str, object], climb_mode: bool) -> None:
    enc = SetpointEncoder(autopilot=AP, target_system=1, target_component=1, tilt_max_deg=TILT_MAX_DEG,
                          thrust_is_climb_rate=climb_mode)
    cmd = replace(_base(), **change)  # type: ignore[arg-type]
    if climb_mode and change.keys() == {"thrust_norm"} and math.isfinite(change["thrust_norm"]):  # type: ignore[arg-type]
        enc.encode(TX, cmd, 0)  # the climb-rate form does not send thrust_norm: only its finiteness matters
        return
    with pytest.raises(UnsafeSetpoint):
        enc.encode(TX, cmd, 0)


def test_just_inside_the_envelope_is_sent() -> None:
    enc = SetpointEncoder(autopilot=PX4, target_system=1, target_component=1, tilt_max_deg=TILT_MAX_DEG)
    m = wire(enc.encode(TX, replace(_base(), q_ned_b=_pitched(34.99), thrust_norm=1.0), 0))
    assert m.thrust == 1.0
    m = wire(enc.encode(TX, replace(_base(), rates_b=(10.0, -10.0, 0.0), thrust_norm=0.0), 0))
    assert m.type_mask == TYPE_MASK_RATES


def test_bad_time_raises_unsafe() -> None:
    enc = SetpointEncoder(autopilot=PX4, target_system=1, target_component=1, tilt_max_deg=TILT_MAX_DEG)
    with pytest.raises(UnsafeSetpoint):
        enc.encode(TX, _base(), -1)
    assert wire(enc.encode(TX, _base(), (1 << 32) + 5)).time_boot_ms == 5  # the uint32 field wraps


@pytest.mark.parametrize("kw", [
    {"autopilot": PX4, "thrust_is_climb_rate": True},  # PX4 never reads a climb rate
    {"tilt_max_deg": 0.0}, {"tilt_max_deg": 95.0}, {"tilt_max_deg": NAN},
    {"climb_up_m_s": 0.0}, {"climb_down_m_s": -1.0}, {"max_rate_rad_s": INF},
    {"target_system": 256},
])
def test_bad_encoder_parameters(kw: dict[str, object]) -> None:
    args: dict[str, object] = {"autopilot": AP, "target_system": 1, "target_component": 1,
                               "tilt_max_deg": TILT_MAX_DEG}
    args.update(kw)
    with pytest.raises(ValueError):
        SetpointEncoder(**args)  # type: ignore[arg-type]


# ---------------------------------------------------------------- commands
def test_set_mode_px4() -> None:
    m = wire(encode_set_mode(TX, PX4, px4_offboard_custom_mode(), target_system=1, target_component=1))
    assert m.command == mav.MAV_CMD_DO_SET_MODE
    assert (m.param1, m.param2, m.param3) == (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Px4MainMode.OFFBOARD, 0.0)
    p = personality(PX4)
    m = wire(encode_set_mode(TX, PX4, px4_hold_custom_mode(), target_system=1, target_component=1))
    assert (m.param2, m.param3) == (4.0, 3.0)
    assert p.do_set_mode(m.param1, m.param2, m.param3) == mav.MAV_RESULT_ACCEPTED


def test_set_mode_ardupilot() -> None:
    sim = Simulator(load_scenario("hover"), seed=3, record_truth=False)
    p = make_personality(AP, sim, lambda sev, text: None)
    m = wire(encode_set_mode(TX, AP, int(CopterMode.GUIDED), target_system=1, target_component=1))
    assert (m.param1, m.param2) == (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4.0)
    assert p.do_set_mode(m.param1, m.param2, m.param3) == mav.MAV_RESULT_ACCEPTED
    assert isinstance(p, ArduPilotPersonality) and p.mode is CopterMode.GUIDED
    with pytest.raises(ValueError):
        encode_set_mode(TX, AP, 99, target_system=1, target_component=1)


def test_param_set_encodings() -> None:
    # PX4 reads an integer's bits in the float field, ArduPilot the converted value
    px4 = ParamStore([ParamDef("COM_OBL_RC_ACT", ParamType.INT32, 0, 0, 10)], ParamEncoding.BYTEWISE)
    m = wire(encode_param_set(TX, autopilot=PX4, target_system=1, target_component=1, name="COM_OBL_RC_ACT",
                              value=3, param_type=mav.MAV_PARAM_TYPE_INT32))
    assert m.param_id == "COM_OBL_RC_ACT" and m.param_type == mav.MAV_PARAM_TYPE_INT32
    assert px4.from_wire("COM_OBL_RC_ACT", m.param_value, m.param_type) == 3.0
    assert m.param_value != 3.0
    ap = personality(AP).params
    m = wire(encode_param_set(TX, autopilot=AP, target_system=1, target_component=1, name="GUID_OPTIONS",
                              value=8, param_type=mav.MAV_PARAM_TYPE_INT32))
    assert m.param_value == 8.0 and ap.from_wire("GUID_OPTIONS", m.param_value, m.param_type) == 8.0
    m = wire(encode_param_set(TX, autopilot=PX4, target_system=1, target_component=1, name="COM_OF_LOSS_T",
                              value=0.5, param_type=mav.MAV_PARAM_TYPE_REAL32))
    assert m.param_value == 0.5


@pytest.mark.parametrize(("name", "value", "ptype"), [
    ("A_NAME_LONGER_THAN_16", 1.0, mav.MAV_PARAM_TYPE_REAL32), ("", 1.0, mav.MAV_PARAM_TYPE_REAL32),
    ("X", NAN, mav.MAV_PARAM_TYPE_REAL32), ("X", 2.5, mav.MAV_PARAM_TYPE_INT32),
    ("X", 300, mav.MAV_PARAM_TYPE_UINT8), ("X", 1.0, 99),
])
def test_param_set_rejects_bad_input(name: str, value: float, ptype: int) -> None:
    with pytest.raises(ValueError):
        encode_param_set(TX, autopilot=PX4, target_system=1, target_component=1, name=name, value=value,
                         param_type=ptype)


def test_set_message_interval() -> None:
    hi = mav.MAVLINK_MSG_ID_HIGHRES_IMU
    m = wire(set_message_interval(TX, hi, 250.0, target_system=1, target_component=1))
    assert (m.command, m.param1, m.param2) == (mav.MAV_CMD_SET_MESSAGE_INTERVAL, float(hi), 4000.0)
    assert wire(set_message_interval(TX, hi, None, target_system=1, target_component=1)).param2 == 0.0  # default
    assert wire(set_message_interval(TX, hi, 0.0, target_system=1, target_component=1)).param2 == -1.0  # off
    for bad in (-1.0, NAN, INF):
        with pytest.raises(ValueError):
            set_message_interval(TX, hi, bad, target_system=1, target_component=1)
