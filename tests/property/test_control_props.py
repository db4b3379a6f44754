"""Property: no setpoint, for any input, leaves the envelope or is non-finite."""

from __future__ import annotations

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


@settings(max_examples=400, deadline=None)
@given(f=vec, yaw=anyf, q=st.one_of(st.none(), quat), t=st.floats(0, 1e4))
def test_envelope_output_is_always_inside(f, yaw, q, t) -> None:  # type: ignore[no-untyped-def]
    env = Envelope(V)
    sp = env.apply(t, f, yaw, q)
    assert env.contains(sp)
    sp2 = env.apply(t + 0.01, (f[2], f[0], f[1]), yaw, q)
    assert env.contains(sp2)


@settings(max_examples=200, deadline=None)
@given(
    reaction=st.sampled_from(list(ReactionKind)),
    mode=st.sampled_from(list(InteractionMode)),
    steps=st.lists(st.tuples(st.tuples(big, big, big), st.tuples(big, big, big), st.tuples(anyf, anyf, anyf),
                             anyf, st.booleans(), st.tuples(big, big, big)), min_size=1, max_size=12),
)
def test_controller_setpoints_are_always_inside_the_envelope(reaction, mode, steps) -> None:  # type: ignore[no-untyped-def]
    c = InteractionController(V, ControllerParams(reaction=reaction, interaction=mode))
    env = Envelope(V)
    t = 0.0
    for pos, vel, f_hat, mz, hit, normal in steps:
        t += 0.01
        s = VehicleState(t, pos, vel, (1.0, 0.0, 0.0, 0.0), 0.0)
        if hit:
            c.collide(Collision(t, normal), s)
        out = c.step(s, f_hat, mz, Reference(pos), 0.01, f_hat, normal)
        assert env.contains(out.setpoint)
        if out.rates_b is not None:
            assert all(abs(w) <= c.p.max_rate_rad_s for w in out.rates_b)
