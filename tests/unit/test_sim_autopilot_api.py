"""The simulated autopilot's public API: its state is per instance, and the simulator learns when it
must run again from ``next_event_t_s`` (not from its private tick counter)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from sim.autopilot import (
    OFFBOARD_CHECK_PERIOD_S,
    Autopilot,
    EstimatedState,
    FlightMode,
    OffboardSetpoint,
    SetpointKind,
)
from sim.kernel.autopilot import C_LEN
from sim.scenario import AutopilotGains
from sim.trajectory import WaypointTrajectory

VEH = load_vehicle("paper-quad")


def _autopilot() -> Autopilot:
    return Autopilot(VEH, AutopilotGains(), WaypointTrajectory([], 0.0))


def _est(t_s: float) -> EstimatedState:
    return EstimatedState(t_s, np.array([0.0, 0.0, -1.0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))


def _hovering() -> Autopilot:
    ap = _autopilot()
    ap.set_hover_state(_est(0.0))
    return ap


def test_setpoint_streams_are_per_instance() -> None:
    # GIVEN two autopilots, one fed an attitude setpoint stream for 1.5 s at 50 Hz
    a, b = _hovering(), _hovering()
    for k in range(76):
        a.set_offboard(OffboardSetpoint(SetpointKind.ATTITUDE, t_s=0.02 * k, q_ned_b=np.array([1.0, 0, 0, 0]),
                                        thrust_n=VEH.weight_n))
    # THEN the fed one may enter OFFBOARD, the other has seen no stream at all
    assert a.offboard_stream_ok(1.5)
    assert not b.offboard_stream_ok(1.5)
    b.set_offboard(OffboardSetpoint(SetpointKind.ATTITUDE, t_s=1.5, q_ned_b=np.array([1.0, 0, 0, 0]),
                                    thrust_n=VEH.weight_n))
    assert not b.offboard_stream_ok(1.5)  # its stream has just begun
    assert a.offboard_stream_ok(1.5)


def test_the_class_holds_no_mutable_state() -> None:
    # every value an autopilot changes lives on the instance; the class has only methods and properties
    data = [k for k, v in vars(Autopilot).items()
            if not k.startswith("__") and not callable(v) and not isinstance(v, property | staticmethod)]
    assert data == []


def test_next_event_is_the_next_position_tick() -> None:
    ap = _hovering()
    C = np.zeros(C_LEN)
    period = ap.pos_period_s
    # before the first update the loop is due at once, then one period later
    assert ap.next_event_t_s(0.0) == pytest.approx(period)
    ap.update(_est(0.0), C)
    assert ap.next_event_t_s(0.0) == pytest.approx(period)
    # between ticks the next event does not move; after the tick it is the one after
    assert ap.next_event_t_s(0.001) == pytest.approx(period)
    ap.update(_est(period), C)
    assert ap.next_event_t_s(period) == pytest.approx(2 * period)


def test_in_offboard_the_next_event_is_the_loss_check() -> None:
    # GIVEN an autopilot in OFFBOARD with a slow position loop
    ap = Autopilot(VEH, AutopilotGains(position_rate_hz=10.0), WaypointTrajectory([], 0.0))
    ap.set_hover_state(_est(0.0))
    for k in range(60):
        ap.set_offboard(OffboardSetpoint(SetpointKind.ATTITUDE, t_s=0.02 * k, q_ned_b=np.array([1.0, 0, 0, 0]),
                                         thrust_n=VEH.weight_n))
    assert ap.set_mode(FlightMode.OFFBOARD, 1.18, _est(1.18)).name == "ACCEPTED"
    # THEN the simulator is told to come back within the loss check's period, not the loop's 0.1 s
    assert ap.next_event_t_s(1.18) == pytest.approx(1.18 + OFFBOARD_CHECK_PERIOD_S)


def test_updates_are_held_only_where_they_would_change_nothing() -> None:
    C = np.zeros(C_LEN)
    # disarmed on the ground: for ever
    assert _autopilot().held_until_s(_est(0.0)) == float("inf")
    # hovering in HOLD at 1 m: until the next position-loop tick
    ap = _hovering()
    ap.update(_est(0.0), C)
    assert ap.held_until_s(_est(0.0)) == pytest.approx(ap.pos_period_s)
    # landing: held high above the ground, not where the land detector counts
    low = EstimatedState(0.0, np.array([0.0, 0.0, -0.3]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
    assert ap.land(0.0, _est(0.0)).name == "ACCEPTED"
    assert ap.held_until_s(_est(0.0)) == pytest.approx(ap.pos_period_s)
    assert ap.held_until_s(low) == float("-inf")
    # in OFFBOARD never (its setpoint-loss timer, climb-rate control)
    ap.mode = FlightMode.OFFBOARD
    assert ap.held_until_s(_est(0.0)) == float("-inf")
