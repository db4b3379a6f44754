"""Property: no setpoint, for any input, leaves the envelope (tilt, thrust and their rate limits) or
is non-finite; at any attitude of the vehicle, not only level."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config.vehicle import load_vehicle
from companion.core.control.controller import (
    Collision,
    ControllerParams,
    InteractionController,
    InteractionMode,
    ReactionKind,
    Reference,
    VehicleState,
)
from companion.core.control.envelope import Envelope

V = load_vehicle("paper-quad")
anyf = st.floats(allow_nan=True, allow_infinity=True, width=64)
big = st.floats(min_value=-1e6, max_value=1e6)
vec = st.tuples(anyf, anyf, anyf)
quat = st.tuples(anyf, anyf, anyf, anyf)


@st.composite
def attitude(draw: st.DrawFn) -> tuple[float, float, float, float]:
    """A unit quaternion: any axis, any angle (upside down included), and its yaw."""
    ax = draw(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)))
    n = math.sqrt(sum(a * a for a in ax))
    if n < 1e-6:
        return (1.0, 0.0, 0.0, 0.0)
    ang = draw(st.floats(0.0, math.pi))
    s_ = math.sin(ang / 2) / n
    return (math.cos(ang / 2), ax[0] * s_, ax[1] * s_, ax[2] * s_)


def yaw_of(q: tuple[float, float, float, float]) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@settings(max_examples=400, deadline=None)
@given(f=vec, yaw=anyf, q=st.one_of(st.none(), quat), t=st.floats(0, 1e4))
def test_envelope_output_is_always_inside(f, yaw, q, t) -> None:  # type: ignore[no-untyped-def]
    env = Envelope(V)
    sp = env.apply(t, f, yaw, q)
    assert env.contains(sp)
    sp2 = env.apply(t + 0.01, (f[2], f[0], f[1]), yaw, q)
    assert env.contains(sp2, sp)


@settings(max_examples=300, deadline=None)
@given(steps=st.lists(st.tuples(st.tuples(big, big, big), anyf, attitude(), st.floats(1e-4, 0.05),
                                st.booleans()), min_size=2, max_size=15))
def test_envelope_rate_limits_hold_over_a_sequence(steps) -> None:  # type: ignore[no-untyped-def]
    """Consecutive setpoints turn the thrust axis and change the thrust no faster than the limits,
    whatever the force asked for, the vehicle's attitude, the step and a non-finite input now and then."""
    env = Envelope(V)
    t = 0.0
    prev = None
    for f, yaw, q, dt, poison in steps:
        t += dt
        fin = (math.nan, f[1], f[2]) if poison else f
        sp = env.apply(t, fin, yaw, q)
        assert env.contains(sp, prev), (prev, sp)
        prev = sp


@settings(max_examples=200, deadline=None)
@given(
    reaction=st.sampled_from(list(ReactionKind)),
    mode=st.sampled_from(list(InteractionMode)),
    steps=st.lists(st.tuples(st.tuples(big, big, big), st.tuples(big, big, big), st.tuples(anyf, anyf, anyf),
                             anyf, st.booleans(), st.tuples(big, big, big), attitude()), min_size=1, max_size=12),
)
def test_controller_setpoints_are_always_inside_the_envelope(reaction, mode, steps) -> None:  # type: ignore[no-untyped-def]
    c = InteractionController(V, ControllerParams(reaction=reaction, interaction=mode))
    env = Envelope(V)
    t = 0.0
    prev = None
    for pos, vel, f_hat, mz, hit, normal, q in steps:
        t += 0.01
        s = VehicleState(t, pos, vel, q, yaw_of(q))
        if hit:
            c.collide(Collision(t, normal), s)
        out = c.step(s, f_hat, mz, Reference(pos), 0.01, f_hat, normal)
        assert env.contains(out.setpoint, prev)
        prev = out.setpoint
        if out.rates_b is not None:
            assert all(abs(w) <= c.p.max_rate_rad_s for w in out.rates_b)
