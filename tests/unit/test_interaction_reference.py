"""The commanded interaction reference (``cmd/reference``'s core): where admittance and impedance fly around,
moved by a glide at a bounded speed, refused with a reason outside interaction, when non-finite, too far or
too low."""

from __future__ import annotations

import itertools
import math
import re

import pytest

from companion.config.vehicle import load_vehicle
from companion.core.control.controller import (
    REFERENCE_SPEED_M_S,
    Collision,
    ControllerParams,
    ControlState,
    InteractionController,
    InteractionMode,
    ReactionKind,
    ReferenceRefused,
    VehicleState,
)
from companion.core.control.laws import Reference
from companion.core.driver import Driver, DriverParams
from tests.unit.test_driver import run

V = load_vehicle("paper-quad")
LEVEL = (1.0, 0.0, 0.0, 0.0)
DT = 0.01


def at(t: float, pos: tuple[float, float, float] = (0.0, 0.0, -1.0), vel=(0.0, 0.0, 0.0)) -> VehicleState:  # type: ignore[no-untyped-def]
    return VehicleState(t, pos, vel, LEVEL, 0.0)


def fly(c: InteractionController, t0: float, seconds: float, f_hat=(0.0, 0.0, 0.0),  # type: ignore[no-untyped-def]
        pos=(0.0, 0.0, -1.0)) -> tuple[float, tuple[float, float, float], list[Reference]]:
    """Ticks at 100 Hz with a vehicle that tracks the reference perfectly (it is where the last one said)."""
    refs: list[Reference] = []
    t = t0
    for _ in range(round(seconds / DT)):
        t += DT
        vel = refs[-1].vel_ned if refs else (0.0, 0.0, 0.0)
        out = c.step(at(t, pos, vel), f_hat, 0.0, None, DT)
        refs.append(out.reference)
        pos = out.reference.pos_ned
    return t, pos, refs


@pytest.mark.parametrize("mode", [InteractionMode.ADMITTANCE, InteractionMode.IMPEDANCE])
def test_the_reference_moves_to_the_commanded_point_at_the_glide_speed(mode: InteractionMode) -> None:
    # GIVEN interaction mode, hovering at (0, 0, -1)
    c = InteractionController(V, ControllerParams())
    c.set_interaction(mode, at(0.0))
    t, pos, _ = fly(c, 0.0, 0.5)
    # WHEN a reference 1.2 m away (and a yaw) is commanded
    tgt = c.set_interaction_reference((1.0, -0.6, -1.3), 0.4, at(t, pos), max_step_m=2.0)
    assert tgt.pos_ned == (1.0, -0.6, -1.3) and tgt.yaw_rad == pytest.approx(0.4)
    t, pos, refs = fly(c, t, 4.0, pos=pos)
    # THEN it is reached, without a step: no faster than the glide speed (+ the virtual system's own motion)
    assert pos == pytest.approx((1.0, -0.6, -1.3), abs=0.01)
    assert refs[-1].yaw_rad == pytest.approx(0.4, abs=0.01)
    steps = [math.dist(a.pos_ned, b.pos_ned) for a, b in itertools.pairwise(refs)]
    assert max(steps) <= REFERENCE_SPEED_M_S * DT * 1.05
    assert c.interaction_target is None and c.interaction_reference is not None
    assert c.interaction_reference.pos_ned == pytest.approx((1.0, -0.6, -1.3), abs=1e-9)
    assert c.state is ControlState.INTERACTION


def test_admittance_rests_at_the_reference_even_after_a_push() -> None:
    # GIVEN admittance, pushed 1 N along x for 1 s (no horizontal stiffness: it stays where it was pushed)
    c = InteractionController(V, ControllerParams())
    c.set_interaction(InteractionMode.ADMITTANCE, at(0.0))
    t, pos, _ = fly(c, 0.0, 1.0, f_hat=(1.0, 0.0, 0.0))
    t, pos, _ = fly(c, t, 1.0, pos=pos)
    assert pos[0] > 0.3
    # WHEN a reference is commanded THEN the vehicle comes to rest there, not there plus the push
    c.set_interaction_reference((0.0, 0.5, -1.0), None, at(t, pos), max_step_m=2.0)
    t, pos, _ = fly(c, t, 4.0, pos=pos)
    assert pos == pytest.approx((0.0, 0.5, -1.0), abs=0.01)
    # and it is still an admittance: a push moves it off the reference again
    t, pos2, _ = fly(c, t, 0.5, f_hat=(0.0, 1.0, 0.0), pos=pos)
    assert pos2[1] > pos[1] + 0.1


def test_refused_with_a_reason() -> None:
    c = InteractionController(V, ControllerParams())
    # not in interaction mode
    with pytest.raises(ReferenceRefused, match="not in interaction mode"):
        c.set_interaction_reference((0.5, 0.0, -1.0), None, at(0.0), max_step_m=2.0)
    c.set_interaction(InteractionMode.IMPEDANCE, at(0.0))
    fly(c, 0.0, 0.1)
    s = at(0.1)
    for bad, why in [((math.nan, 0.0, -1.0), "finite"), ((0.0, math.inf, -1.0), "finite"),
                     ((0.0, 0.0), "three finite"), ((2.5, 0.0, -1.0), "more than the limit of 2 m"),
                     ((0.0, 0.0, -0.2), "lower than 0.3 m above the ground"), ((0.0, 0.0, 0.5), "lower than")]:
        with pytest.raises(ReferenceRefused, match=re.escape(why)):
            c.set_interaction_reference(bad, None, s, max_step_m=2.0)  # type: ignore[arg-type]
    with pytest.raises(ReferenceRefused, match="yaw_rad must be finite"):
        c.set_interaction_reference((0.5, 0.0, -1.0), math.nan, s, max_step_m=2.0)
    # the limit is the configured one; the ground is the controller's
    with pytest.raises(ReferenceRefused, match=re.escape("limit of 0.25 m")):
        c.set_interaction_reference((0.5, 0.0, -1.0), None, s, max_step_m=0.25)
    hi = InteractionController(V, ControllerParams(ground_z_ned_m=-2.0))
    hi.set_interaction(InteractionMode.IMPEDANCE, at(0.0, (0.0, 0.0, -3.0)))
    with pytest.raises(ReferenceRefused, match=re.escape("z <= -2.30")):
        hi.set_interaction_reference((0.0, 0.0, -2.2), None, at(0.0, (0.0, 0.0, -3.0)), max_step_m=2.0)
    # nothing refused changed the reference
    assert c.interaction_target is None
    assert c.interaction_reference is not None and c.interaction_reference.pos_ned == (0.0, 0.0, -1.0)


def test_a_reflex_or_interaction_off_drops_the_commanded_reference() -> None:
    c = InteractionController(V, ControllerParams(reaction=ReactionKind.STOP))
    c.set_interaction(InteractionMode.ADMITTANCE, at(0.0))
    t, pos, _ = fly(c, 0.0, 0.1)
    c.set_interaction_reference((1.0, 0.0, -1.0), None, at(t, pos), max_step_m=2.0)
    c.collide(Collision(t, (-1.0, 0.0, 0.0)), at(t, pos))
    assert c.interaction_target is None and c.state is ControlState.REFLEX
    with pytest.raises(ReferenceRefused, match="control state reflex"):
        c.set_interaction_reference((1.0, 0.0, -1.0), None, at(t, pos), max_step_m=2.0)
    c2 = InteractionController(V, ControllerParams())
    c2.set_interaction(InteractionMode.IMPEDANCE, at(0.0))
    c2.set_interaction_reference((1.0, 0.0, -1.0), None, at(0.0), max_step_m=2.0)
    c2.set_interaction(InteractionMode.OFF, at(0.1))
    assert c2.interaction_target is None and c2.state is ControlState.HOLD


def test_driver_checks_its_state_and_its_own_reference_source() -> None:
    d = Driver(V, ControllerParams(interaction=InteractionMode.ADMITTANCE))
    with pytest.raises(ReferenceRefused, match="no vehicle state"):
        d.set_interaction_reference((0.5, 0.0, -1.0), None, 0.0, max_step_m=2.0)
    run(d, 0.0, 0.5)
    r = d.set_interaction_reference((0.5, 0.0, -1.0), None, 0.5, max_step_m=2.0)
    assert r.pos_ned == (0.5, 0.0, -1.0)
    ticks = run(d, 0.5, 4.0, pos=(0.5, 0.0, -1.0))
    assert ticks[-1].output.reference.pos_ned == pytest.approx((0.5, 0.0, -1.0), abs=0.02)
    # flying a mission reference: that reference is the home, a command would be ignored, so it is refused
    m = Driver(V, ControllerParams(interaction=InteractionMode.IMPEDANCE), DriverParams(fly_reference=True),
               reference=lambda t: Reference((0.0, 0.0, -1.0)))
    run(m, 0.0, 0.5)
    with pytest.raises(ReferenceRefused, match="fly_reference"):
        m.set_interaction_reference((0.5, 0.0, -1.0), None, 0.5, max_step_m=2.0)
