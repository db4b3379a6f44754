"""Properties of the MAVLink simulator's pure parts: setpoint validation never lets a
non-finite or out-of-range value through, parameter wire encodings round-trip.
(Link URLs: tests/unit/test_link_urls.py.)"""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from sim.mavlink.params import ParamDef, ParamEncoding, ParamStore, ParamType
from sim.mavlink.setpoints import (
    MAX_ACC_M_S2,
    MAX_POS_M,
    MAX_RATE_RAD_S,
    MAX_VEL_M_S,
    SetpointRejected,
    decode_attitude_target,
    decode_position_target,
)

anyfloat = st.floats(allow_nan=True, allow_infinity=True, width=32)
unitish = st.floats(-1.25, 1.25, width=32)


@given(
    mask=st.integers(0, 255),
    q=st.lists(st.one_of(anyfloat, unitish), min_size=4, max_size=4),
    w=st.tuples(anyfloat, anyfloat, anyfloat),
    thrust=st.one_of(anyfloat, st.floats(0, 1)),
)
def test_attitude_target_is_valid_or_rejected(
    mask: int, q: list[float], w: tuple[float, float, float], thrust: float
) -> None:
    try:
        t = decode_attitude_target(mask, q, *w, thrust)
    except SetpointRejected:
        return
    assert (t.q_ned_b is None) != (t.rates_b is None)
    if t.q_ned_b is not None:
        assert math.isclose(math.sqrt(sum(c * c for c in t.q_ned_b)), 1.0, rel_tol=1e-9)
        assert t.q_ned_b[0] >= 0.0
    else:
        assert t.rates_b is not None
        assert all(math.isfinite(x) and abs(x) <= MAX_RATE_RAD_S for x in t.rates_b)
    assert t.thrust is None or 0.0 <= t.thrust <= 1.0


@given(
    mask=st.integers(0, 4095),
    frame=st.sampled_from([1, 8, 7, 12]),
    v=st.lists(st.one_of(anyfloat, st.floats(-20, 20)), min_size=10, max_size=10),
    yaw_now=st.floats(-4, 4),
)
def test_position_target_is_valid_or_rejected(mask: int, frame: int, v: list[float], yaw_now: float) -> None:
    try:
        t = decode_position_target(
            frame, mask, (v[0], v[1], v[2]), (v[3], v[4], v[5]), (v[6], v[7], v[8]), v[9], yaw_now
        )
    except SetpointRejected:
        return
    if t.pos_ned is not None:
        assert all(p is None or (math.isfinite(p) and abs(p) <= MAX_POS_M) for p in t.pos_ned)
    for vec, lim in ((t.vel_ned, MAX_VEL_M_S), (t.acc_ned, MAX_ACC_M_S2)):
        if vec is not None:
            assert all(math.isfinite(x) and abs(x) <= lim * math.sqrt(2) for x in vec)
    assert t.yaw_rad is None or abs(t.yaw_rad) <= math.pi + 1e-12


def test_mavsdk_attitude_rate_setpoint_with_zero_quaternion() -> None:
    t = decode_attitude_target(0b1000_0000, [0.0, 0.0, 0.0, 0.0], 0.1, -0.2, 0.3, 0.4)
    assert t.q_ned_b is None and t.rates_b == pytest.approx((0.1, -0.2, 0.3)) and t.thrust == pytest.approx(0.4)


def _snan_bits(v: int) -> bool:
    """int32 values whose bits are a signalling NaN: a float field cannot carry them through Python floats."""
    b = v & 0xFFFFFFFF
    return (b & 0x7F800000) == 0x7F800000 and (b & 0x007FFFFF) != 0 and not b & 0x00400000


@given(v=st.integers(-(2**31), 2**31 - 1))
def test_bytewise_int_round_trip(v: int) -> None:
    assume(not _snan_bits(v))  # documented limitation (docs/MAVLINK_SIM.md, parameters)
    ps = ParamStore([ParamDef("X", ParamType.INT32, 0, -(2**31), 2**31 - 1)], ParamEncoding.BYTEWISE)
    ps.force("X", v)
    wire = ps.wire_value("X")
    # the float on the wire carries the int's bits (what PX4 sends)
    assert struct.pack("<f", wire) == struct.pack("<i", v)
    assert ps.from_wire("X", wire, int(ParamType.INT32)) == v


@given(v=st.integers(-1000, 1000))
def test_c_cast_int_round_trip(v: int) -> None:
    ps = ParamStore([ParamDef("X", ParamType.INT16, 0, -1000, 1000)], ParamEncoding.C_CAST)
    assert ps.set("X", ps.from_wire("X", float(v), int(ParamType.REAL32))) == v
    assert ps.wire_value("X") == float(v)


def test_param_set_checks_range_type_and_read_only() -> None:
    ps = ParamStore(
        [
            ParamDef("A", ParamType.REAL32, 1.0, 0.0, 2.0),
            ParamDef("B", ParamType.INT32, 0, 0, 9),
            ParamDef("C", ParamType.REAL32, 0.5, 0.0, 1.0, readonly=True),
        ],
        ParamEncoding.BYTEWISE,
    )
    for name, value, wtype in (("A", 3.0, 9), ("A", math.nan, 9), ("B", 1.0, 9), ("C", 0.7, 9)):
        with pytest.raises(ValueError):
            ps.set(name, ps.from_wire(name, value, wtype))
    assert ps.get("A") == 1.0 and ps.get("C") == 0.5
