"""companion.io.encode over arbitrary SetpointCommands (NaN, Inf, huge tilt, huge rates): the encoder
either returns a message inside the envelope, which the simulator's own validator accepts, or raises
UnsafeSetpoint; never anything else."""

from __future__ import annotations

import math
import struct
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.control.command import SetpointCommand
from companion.io.encode import TYPE_MASK_ATTITUDE, TYPE_MASK_RATES, SetpointEncoder, UnsafeSetpoint
from companion.link._mav import mav
from companion.link.modes import AutopilotKind
from sim.mavlink.setpoints import decode_attitude_target

anyfloat = st.floats(allow_nan=True, allow_infinity=True)
near = st.floats(-1.5, 1.5)
value = st.one_of(*[near] * 6, st.sampled_from([math.nan, math.inf, -math.inf]), anyfloat, st.floats(-1e6, 1e6))
TX = mav.MAVLink(None, 245, 191)


@st.composite
def quats(draw: Any) -> tuple[float, float, float, float]:
    q = [draw(value) for _ in range(4)]
    if draw(st.integers(0, 2)) > 0 and all(math.isfinite(c) for c in q):
        n = math.sqrt(sum(c * c for c in q))
        if 1e-6 < n < 1e150:
            q = [c / n for c in q]  # unit, any tilt: many of them beyond the envelope
    return (q[0], q[1], q[2], q[3])


@st.composite
def commands(draw: Any) -> SetpointCommand:
    rates = draw(st.one_of(st.none(), st.tuples(value, value, value), st.tuples(st.floats(-12, 12),
                                                                                   st.floats(-12, 12),
                                                                                   st.floats(-12, 12))))
    return SetpointCommand(t_s=draw(value), q_ned_b=draw(quats()), thrust_n=draw(value),
                           thrust_norm=draw(st.one_of(st.floats(0, 1), value)), climb_rate_m_s=draw(value),
                           rates_b=rates, engaged=draw(st.booleans()))


@st.composite
def encoders(draw: Any) -> SetpointEncoder:
    climb = draw(st.booleans())
    return SetpointEncoder(autopilot=AutopilotKind.ARDUPILOT if climb or draw(st.booleans()) else AutopilotKind.PX4,
                           target_system=1, target_component=1, tilt_max_deg=draw(st.floats(1.0, 90.0)),
                           thrust_is_climb_rate=climb, climb_up_m_s=draw(st.floats(0.1, 10.0)),
                           climb_down_m_s=draw(st.floats(0.1, 10.0)), max_rate_rad_s=draw(st.floats(0.1, 35.0)))


@settings(max_examples=500)
@given(enc=encoders(), cmd=commands(), t_ms=st.integers(0, (1 << 32) - 1))
def test_encoder_returns_a_safe_message_or_raises_unsafe(enc: SetpointEncoder, cmd: SetpointCommand,
                                                        t_ms: int) -> None:
    try:
        msg = enc.encode(TX, cmd, t_ms)
    except UnsafeSetpoint:
        return
    # parsed as the autopilot receives it (float32 on the wire)
    m = mav.MAVLink(None).parse_char(bytearray(msg.pack(TX)))
    assert m is not None
    numbers = [*m.q, m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust]
    assert all(math.isfinite(x) for x in numbers)
    assert 0.0 <= m.thrust <= 1.0
    # the simulator's own validator takes it (independent check of the field rules)
    target = decode_attitude_target(m.type_mask, m.q, m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust)
    if m.type_mask == TYPE_MASK_RATES:
        assert cmd.rates_b is not None
        assert target.rates_b is not None
        assert all(abs(r) <= enc.max_rate_rad_s * (1 + 1e-6) for r in target.rates_b)
    else:
        assert m.type_mask == TYPE_MASK_ATTITUDE and cmd.rates_b is None
        assert target.q_ned_b is not None
        w, x, y, z = target.q_ned_b
        assert w >= 0.0
        tilt_deg = math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y)))))
        assert tilt_deg <= enc.tilt_max_deg + 1e-3  # float32 rounding of q
    # every number of the command was finite, or it would not have been sent
    assert all(math.isfinite(v) for v in (cmd.t_s, cmd.thrust_n, cmd.thrust_norm, cmd.climb_rate_m_s, *cmd.q_ned_b))
    if not enc.thrust_is_climb_rate:
        assert m.thrust == struct.unpack("<f", struct.pack("<f", cmd.thrust_norm))[0]  # sent as given, not clamped
