"""companion.io.decode over arbitrary message sequences: it never raises and never yields a
non-finite sample, whatever the fields (NaN, Inf, huge), times (backwards, wrapping) or sources."""

from __future__ import annotations

import math
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config.vehicle import load_vehicle
from companion.core.samples import AttitudeSample, MotorOutputs
from companion.io.decode import DecoderConfig, MavlinkDecoder
from companion.link._mav import MAVLink, Message

VEHICLE = load_vehicle("paper-quad")
f32 = st.floats(allow_nan=True, allow_infinity=True, width=32)
small = st.floats(-2.0, 2.0, width=32)
# mostly plausible, so that samples do come out, with NaN / Inf / huge values among them
num = st.one_of(*[small] * 8, st.sampled_from([math.nan, math.inf, -math.inf]), f32)
u32 = st.one_of(st.integers(0, 0xFFFFFFFF), st.integers(0, 100_000))
u64 = st.one_of(st.integers(0, 1 << 53), st.integers(0, 100_000_000))
i16 = st.integers(-32768, 32767)
u16 = st.integers(0, 0xFFFF)
src = st.sampled_from([(1, 1)] * 8 + [(2, 1), (1, 191), (255, 190)])
fields_updated = st.one_of(st.just(0x3F), st.just(0x103F), u16)


def _quat(draw: Any) -> list[float]:
    q = [draw(num) for _ in range(4)]
    n = math.sqrt(sum(c * c for c in q)) if all(math.isfinite(c) for c in q) else 0.0
    if draw(st.integers(0, 3)) > 0 and 1e-3 < n < 1e18:
        q = [c / n for c in q]
    return q


def _msg(draw: Any) -> Message:
    tx = MAVLink(None)
    kind = draw(st.integers(0, 10))
    if kind == 0:
        return tx.heartbeat_encode(draw(st.sampled_from([2, 6, 18, 13])), draw(st.sampled_from([12, 3, 8, 0])),
                                   draw(st.integers(0, 255)), draw(u32), 4, 3)
    if kind == 1:
        return tx.highres_imu_encode(draw(u64), *[draw(num) for _ in range(13)], draw(fields_updated),
                                     draw(st.integers(0, 255)))
    if kind == 2:
        return tx.scaled_imu_encode(draw(u32), *[draw(i16) for _ in range(9)])
    if kind == 3:
        return tx.raw_imu_encode(draw(u64), *[draw(i16) for _ in range(9)])
    if kind == 4:
        return tx.attitude_quaternion_encode(draw(u32), *_quat(draw), *[draw(num) for _ in range(3)])
    if kind == 5:
        return tx.attitude_encode(draw(u32), *[draw(num) for _ in range(6)])
    if kind == 6:
        return tx.local_position_ned_encode(draw(u32), *[draw(num) for _ in range(6)])
    if kind == 7:
        return tx.actuator_output_status_encode(draw(u64), draw(st.integers(0, 32)),
                                                [draw(st.one_of(num, st.just(math.nan))) for _ in range(32)])
    if kind == 8:
        pwm = st.one_of(st.integers(800, 2200), st.integers(800, 2200), u16)
        port = draw(st.sampled_from([0, 0, 0, 1]))
        return tx.servo_output_raw_encode(draw(u32), port, *[draw(pwm) for _ in range(16)])
    if kind == 9:
        return tx.extended_sys_state_encode(draw(st.integers(0, 5)), draw(st.integers(0, 8)))
    return tx.system_time_encode(draw(u64), draw(u32))


@st.composite
def wire_messages(draw: Any) -> list[Message]:
    out = []
    for _ in range(draw(st.integers(1, 40))):
        m = _msg(draw)
        tx = MAVLink(None, *draw(src))
        parsed = MAVLink(None).parse_char(bytearray(m.pack(tx)))
        assert parsed is not None
        out.append(parsed)
    return out


def _finite(x: Any) -> bool:
    if isinstance(x, float):
        return math.isfinite(x)
    if isinstance(x, tuple):
        return all(_finite(v) for v in x)
    return True


@settings(max_examples=300)
@given(msgs=wire_messages(), follow_ardupilot=st.booleans())
def test_decoder_never_raises_nor_yields_non_finite(msgs: list[Message], follow_ardupilot: bool) -> None:
    cfg = DecoderConfig(vehicle=VEHICLE)
    dec = MavlinkDecoder(cfg)
    # start following system 1 the way the daemon would, so most messages get past source filtering
    hb = MAVLink(None).heartbeat_encode(2, 3 if follow_ardupilot else 12, 0, 0, 4, 3)
    dec.decode(MAVLink(None).parse_char(bytearray(hb.pack(MAVLink(None, 1, 1)))))
    for m in msgs:
        s = dec.decode(m)
        if s is None:
            continue
        for name in s.__slots__:  # type: ignore[union-attr]
            assert _finite(getattr(s, name)), (m, s)
        if isinstance(s, AttitudeSample):
            assert math.isclose(math.sqrt(sum(c * c for c in s.q_ned_b)), 1.0, rel_tol=1e-9)
        if isinstance(s, MotorOutputs):
            assert len(s.outputs) == VEHICLE.n_rotors and all(0.0 <= o <= 1.0 for o in s.outputs)
        dec.take_reboot()
    d = dec.counters.as_dict()
    assert all(isinstance(v, int) and v >= 0 for v in d.values())
