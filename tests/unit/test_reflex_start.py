"""A reflex's start does not depend on the phase of the monitor stream before it, nor on the link's delay in a
comparison run (companion/core/driver.py, companion/core/control/envelope.py,
companion/evaluate/closed_loop.py's LinkModel)."""

from __future__ import annotations

import math

import pytest

from companion.config.vehicle import load_vehicle
from companion.core.control.controller import ControllerParams, ReactionKind
from companion.core.control.envelope import Envelope, EnvelopeClip
from companion.core.driver import PRESTREAM_MAX_GAP_S, Driver, DriverParams
from companion.core.supervision.supervisor import Detection
from tests.unit.test_driver import output, run

F_X_N = -3.0


@pytest.fixture(scope="module")
def vehicle():  # type: ignore[no-untyped-def]
    return load_vehicle("paper-quad")


@pytest.mark.parametrize("reaction", [ReactionKind.IMPEDANCE, ReactionKind.STOP])
def test_the_reflex_setpoints_do_not_depend_on_the_monitor_streams_phase(vehicle, reaction: ReactionKind
                                                                         ) -> None:  # type: ignore[no-untyped-def]
    # GIVEN two drivers whose hold-here schedules are 4 ms apart, and the same collision at 2.0 s
    det = Detection(2.0, (1.0, 0.0, 0.0), (-0.27, 0.0, -1.0), (-0.27, 0.0, 0.0))
    reflexes = []
    for start in (0.0, 0.004):
        d = Driver(vehicle, ControllerParams(reaction=reaction))
        run(d, start, 2.0)  # estimates up to 1.996 s; the schedule's phase is set by its first tick
        cmds = []
        for k in range(40):
            t = 2.0 + 0.004 * k
            tk = d.on_output(output(t, f=(F_X_N, 0.0, 0.0), vel=(-0.8, 0.0, 0.0), detections=[det] if k == 0 else []))
            if tk is not None:
                cmds.append((round(t, 6), tk.command.q_ned_b, tk.command.thrust_n, tk.output.setpoint.clipped))
        reflexes.append(cmds)
    # THEN the reflex's ticks and setpoints are the same: its schedule starts at the collision's tick, and its
    # first setpoint's rate limits count one period from the unflown hold-here setpoint, however recent
    a, b = reflexes
    assert [(c[0], c[3]) for c in a] == [(c[0], c[3]) for c in b]
    assert [(*c[1], c[2]) for c in a] == [pytest.approx((*c[1], c[2]), rel=1e-12, abs=1e-12) for c in b]
    assert any(EnvelopeClip.TILT_RATE in c[3] for c in reflexes[0])  # (the rate limit is what is compared)


def test_an_unflown_setpoint_gives_the_next_one_period_of_rate_limits(vehicle) -> None:  # type: ignore[no-untyped-def]
    env = Envelope(vehicle)
    hover = (0.0, 0.0, -vehicle.weight_n)
    push = (-0.5 * vehicle.weight_n, 0.0, -vehicle.weight_n)  # 27 degrees of tilt asked for
    a = env.apply(1.000, hover, 0.0, None)
    b = env.apply(1.001, push, 0.0, None)  # 1 ms later: 0.4 degrees at 400 deg/s
    env.reset()
    env.apply(1.000, hover, 0.0, None)
    env.not_flown(0.01)
    c = env.apply(1.001, push, 0.0, None)  # as if 10 ms later: 4 degrees
    env.not_flown(0.01)
    d = env.apply(2.0, push, 0.0, None)  # a long gap counts one period too (it was not flown either)

    def tilt_deg(q) -> float:  # type: ignore[no-untyped-def]
        return math.degrees(math.acos(1 - 2 * (q[1] ** 2 + q[2] ** 2)))

    assert tilt_deg(b.q_ned_b) == pytest.approx(0.4, abs=1e-6)
    assert tilt_deg(c.q_ned_b) == pytest.approx(4.0, abs=1e-6)
    assert tilt_deg(d.q_ned_b) - tilt_deg(c.q_ned_b) == pytest.approx(4.0, abs=1e-6)
    assert not env.contains(c, a) and env.contains(c, a, min_dt_s=0.01)
    env.apply(2.001, push, 0.0, None)  # and only the next one: then the time between them counts again
    with pytest.raises(ValueError, match="period_s"):
        env.not_flown(math.nan)


def test_a_gap_in_the_stream_restarts_the_prestream(vehicle) -> None:  # type: ignore[no-untyped-def]
    # GIVEN a PX4 prestream, 2 s of stream, then no ticks for longer than PX4 tolerates (the daemon's input was
    # inhibited), then a collision 0.3 s after the stream resumed
    d = Driver(vehicle, ControllerParams(reaction=ReactionKind.STOP), DriverParams(prestream_s=1.1))
    run(d, 0.0, 2.0)
    t1 = 2.0 + PRESTREAM_MAX_GAP_S + 0.1
    run(d, t1, t1 + 0.3)
    det = Detection(t1 + 0.3, (-1.0, 0.0, 0.0), None, (0.27, 0.0, 0.0))
    tk = d.on_output(output(t1 + 0.3, detections=[det]))
    # THEN the reflex flies, but control is asked for only once the new stream is 1.1 s old
    assert tk is not None and tk.command.engaged and not tk.want_control
    ticks = run(d, t1 + 0.304, t1 + 1.3)
    first = next(t.command.t_s for t in ticks if t.want_control)
    assert first == pytest.approx(t1 + 1.1, abs=0.011)


def test_the_link_model_delays_the_takeover() -> None:
    # GIVEN the wall flown in process with the stop reflex, the OFFBOARD switch reaching the autopilot at once,
    # 1 ms after the reflex's tick (as a tlog's float stamps give it) and 15 ms after
    from companion.evaluate.closed_loop import ClosedLoop, LinkModel
    from companion.evaluate.run import controller_params, pipeline_config
    from sim.autopilot import FlightMode
    from sim.scenario import load_scenario

    sc = load_scenario("wall")
    switched = []
    for delay in (0.0, 0.0010001, 0.015):
        cl = ClosedLoop(sc, pipeline_config(sc), controller_params("stop", None, 100.0),
                        link=LinkModel(takeover_delay_s=delay))
        seen: list[float] = []
        cl.sim.autopilot.mode_listeners.append(
            lambda mode, armed, cl=cl, seen=seen: seen.append(cl.sim.t_s) if mode is FlightMode.OFFBOARD else None)
        r = cl.run(3.5)
        reflex_t = next(x.t_s for x in r.transitions if x.new.value == "reflex")
        switched.append(seen[0] - reflex_t)
    # THEN the autopilot switched in the step after the tick, 1 ms and 15 ms later (1 ms steps)
    assert switched == pytest.approx([0.0, 0.001, 0.015], abs=1e-6)
    with pytest.raises(ValueError, match="takeover_delay_s"):
        LinkModel(takeover_delay_s=-0.001)
