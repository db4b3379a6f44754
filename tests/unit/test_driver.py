"""The one driver loop (companion/core/driver.py), fed synthetic pipeline outputs."""

from __future__ import annotations

import itertools
import math

import pytest

from companion.config.vehicle import load_vehicle
from companion.core.control.controller import ControllerParams, ControlState, InteractionMode, ReactionKind, Reference
from companion.core.driver import Driver, DriverParams
from companion.core.estimation import CalibrationStatus, EstimatorKind, WrenchEstimate
from companion.core.pipeline import PipelineOutput
from companion.core.samples import LocalPosition
from companion.core.supervision.supervisor import Detection

Q0 = (1.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def vehicle():  # type: ignore[no-untyped-def]
    return load_vehicle("paper-quad")


def est(t: float, f=(0.0, 0.0, 0.0), valid: bool = True) -> WrenchEstimate:  # type: ignore[no-untyped-def]
    return WrenchEstimate(t, f, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), f, Q0, 0.004, valid, True, False,
                          CalibrationStatus.UNKNOWN, EstimatorKind.HYBRID)


def output(t: float, *, f=(0.0, 0.0, 0.0), valid: bool = True, pos=(0.0, 0.0, -1.0), vel=(0.0, 0.0, 0.0),
           detections=(), armed: bool | None = True, pos_t: float | None = None) -> PipelineOutput:
    e = est(t, f, valid)
    lp = None if pos is None else LocalPosition(t if pos_t is None else pos_t, pos, vel)
    return PipelineOutput(t, e, e, [], [], list(detections), lp, armed)


def run(d: Driver, t0: float, t1: float, dt: float = 0.004, **kw):  # type: ignore[no-untyped-def]
    ticks = []
    n = round((t1 - t0) / dt)
    for i in range(n):
        tk = d.on_output(output(t0 + i * dt, **kw))
        if tk is not None:
            ticks.append(tk)
    return ticks


def test_ticks_follow_the_vehicle_clock_at_the_control_rate(vehicle) -> None:  # type: ignore[no-untyped-def]
    # GIVEN a 250 Hz IMU and a 100 Hz control rate WHEN 2 s of samples arrive THEN one tick per 10 ms
    d = Driver(vehicle, ControllerParams(rate_hz=100.0))
    ticks = run(d, 0.0, 2.0)
    assert len(ticks) == pytest.approx(2.0 / 0.01, abs=2)  # the mean rate is the control rate
    gaps = [b.command.t_s - a.command.t_s for a, b in itertools.pairwise(ticks)]
    assert min(gaps) >= 0.008 - 1e-9  # on the first IMU sample at or after each 10 ms mark
    assert max(gaps) <= 0.012 + 1e-9


def test_no_tick_without_a_state_or_when_disarmed(vehicle) -> None:  # type: ignore[no-untyped-def]
    d = Driver(vehicle)
    assert run(d, 0.0, 0.2, pos=None) == []
    assert run(d, 0.2, 0.4, armed=False) == []
    assert len(run(d, 0.4, 0.6)) > 0


def test_monitor_streams_hold_here_and_does_not_want_control(vehicle) -> None:  # type: ignore[no-untyped-def]
    d = Driver(vehicle)
    ticks = run(d, 0.0, 1.0, pos=(1.0, 2.0, -3.0))
    assert all(not t.want_control and not t.command.engaged for t in ticks)
    assert ticks[-1].output.state is ControlState.MONITOR
    assert ticks[-1].output.reference.pos_ned == pytest.approx((1.0, 2.0, -3.0))
    # hover thrust, level
    assert ticks[-1].command.thrust_n == pytest.approx(vehicle.weight_n, rel=1e-6)


def test_a_collision_pre_empts_the_schedule_and_engages(vehicle) -> None:  # type: ignore[no-untyped-def]
    # GIVEN a monitoring driver that just ticked WHEN a detection arrives 4 ms later (before the next 10 ms tick)
    d = Driver(vehicle, ControllerParams(reaction=ReactionKind.BOUNCE, bounce_distance_m=0.5))
    run(d, 0.0, 1.5)
    t_last = d.last.command.t_s
    det = Detection(t_last + 0.004, (-1.0, 0.0, 0.0), (1.0, 0.0, -1.0), (0.27, 0.0, 0.0))
    tk = d.on_output(output(t_last + 0.004, detections=[det]))
    # THEN a tick at once, in REFLEX, wanting control, the bounce target 0.5 m along the normal
    assert tk is not None and tk.command.t_s == pytest.approx(t_last + 0.004)
    assert tk.output.state is ControlState.REFLEX and tk.want_control and tk.command.engaged
    assert tk.output.reference.pos_ned == pytest.approx((-0.5, 0.0, -1.0))
    assert [tr.new for tr in tk.transitions] == [ControlState.REFLEX]


def test_the_reflex_is_started_from_the_position_extrapolated_to_the_tick(vehicle) -> None:  # type: ignore[no-untyped-def]
    d = Driver(vehicle, ControllerParams(reaction=ReactionKind.STOP))
    run(d, 0.0, 0.3, pos=(0.0, 0.0, -1.0), vel=(1.0, 0.0, 0.0), pos_t=0.0)
    s = d.state(0.3)
    assert s is not None and s.pos_ned == pytest.approx((0.3, 0.0, -1.0))
    assert d.state(10.0).pos_ned == pytest.approx((0.0, 0.0, -1.0))  # a stalled stream is not extrapolated


def test_fly_reference_wants_control_only_after_the_prestream(vehicle) -> None:  # type: ignore[no-untyped-def]
    ref = Reference((0.0, 0.0, -1.0))
    d = Driver(vehicle, ControllerParams(), DriverParams(fly_reference=True, prestream_s=1.1), reference=lambda t: ref)
    ticks = run(d, 0.0, 2.0)
    first_want = next(t.command.t_s for t in ticks if t.want_control)
    assert first_want == pytest.approx(1.1, abs=0.011)
    assert all(t.output.state is ControlState.NORMAL for t in ticks)


def test_an_invalid_estimate_keeps_the_last_valid_one(vehicle) -> None:  # type: ignore[no-untyped-def]
    # GIVEN admittance interaction pushed with +1 N along x
    p = ControllerParams(interaction=InteractionMode.ADMITTANCE)
    d = Driver(vehicle, p)
    run(d, 0.0, 0.5, f=(1.0, 0.0, 0.0))
    v1 = d.last.output.reference.vel_ned[0]
    # WHEN the estimates turn invalid, carrying a large opposite force
    run(d, 0.5, 1.0, f=(-50.0, 0.0, 0.0), valid=False)
    # THEN the virtual system keeps being driven by the latched +1 N
    assert v1 > 0.0 and d.last.output.reference.vel_ned[0] > v1


def test_hand_back_returns_to_monitor_and_forgets(vehicle) -> None:  # type: ignore[no-untyped-def]
    d = Driver(vehicle, ControllerParams(reaction=ReactionKind.STOP), DriverParams(prestream_s=0.0))
    run(d, 0.0, 0.2)
    det = Detection(0.2, (-1.0, 0.0, 0.0), None, (0.27, 0.0, 0.0))
    assert d.on_output(output(0.2, detections=[det])).want_control
    d.hand_back()
    assert d.controller.state is ControlState.MONITOR and d.hand_backs == 1 and not d.ready
    tk = d.on_output(output(0.3))
    assert tk is not None and not tk.want_control


def test_a_reflex_before_the_prestream_waits_for_it(vehicle) -> None:  # type: ignore[no-untyped-def]
    # GIVEN a PX4-style prestream of 1.1 s and a collision 0.3 s into the stream
    d = Driver(vehicle, ControllerParams(reaction=ReactionKind.STOP), DriverParams(prestream_s=1.1))
    run(d, 0.0, 0.3)
    det = Detection(0.3, (-1.0, 0.0, 0.0), None, (0.27, 0.0, 0.0))
    tk = d.on_output(output(0.3, detections=[det]))
    # THEN the reflex runs (engaged setpoints) but control is asked for only once the stream is 1.1 s old
    assert tk.command.engaged and not tk.want_control
    ticks = run(d, 0.304, 1.3)
    first = next(t.command.t_s for t in ticks if t.want_control)
    assert first == pytest.approx(1.1, abs=0.011)


def test_commands_are_finite_and_climb_rate_tracks_the_reference(vehicle) -> None:  # type: ignore[no-untyped-def]
    d = Driver(vehicle, ControllerParams(reaction=ReactionKind.STOP))
    run(d, 0.0, 0.1, pos=(0.0, 0.0, -1.0))
    tk = d.on_output(output(0.2, pos=(0.0, 0.0, -0.5)))  # 0.5 m below the hold-here reference? (monitor tracks)
    c = tk.command
    assert all(math.isfinite(x) for x in (*c.q_ned_b, c.thrust_n, c.thrust_norm, c.climb_rate_m_s))
    assert c.climb_rate_m_s == pytest.approx(0.0, abs=1e-9)  # MONITOR: the reference is where the vehicle is
