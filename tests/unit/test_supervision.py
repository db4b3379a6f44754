"""Collision supervisor: isolation maths, classification, contact map, events, and closed-loop scenarios."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.supervision.classify import alpha_from_restitution, hc_restitution
from companion.core.supervision.contact_map import ContactMap
from companion.core.supervision.events import (
    CollisionEvent,
    ContactEvent,
    EventType,
    LandingEvent,
    SurfaceClass,
    TakeoffEvent,
    event_to_dict,
)
from companion.core.supervision.isolation import isolate
from companion.core.supervision.supervisor import Supervisor, SupervisorParams
from companion.evaluate.fig7 import run_one
from companion.evaluate.run import evaluate
from companion.evaluate.scenarios import long_flight
from sim.scenario import load_scenario

PAPER = load_vehicle("paper-quad")


# ------------------------------------------------------------------ isolation


@pytest.mark.parametrize(
    ("point", "force"),
    [
        ((0.27, 0.0, 0.0), (-5.0, 0.0, 0.0)),  # front tip, straight on
        ((0.0, -0.27, 0.0), (0.0, 3.0, -1.0)),  # left tip, pushed right and up
        ((0.135, 0.135, 0.0), (-1.0, -1.0, 0.0)),  # an edge between two tips
        ((0.0, 0.0, 0.12), (0.0, 0.0, -10.0)),  # the bottom apex, from below
    ],
)
def test_isolation_finds_a_point_on_the_hull(point: tuple, force: tuple) -> None:
    # GIVEN a single force at a point of the hull's surface (pointing into the body)
    r = np.array(point)
    f = np.array(force)
    m = np.cross(r, f)
    # WHEN the line of action is intersected with the hull
    iso = isolate(f, m, PAPER.hull)
    # THEN the entry point is that point
    assert iso is not None and iso.miss_m == 0.0
    np.testing.assert_allclose(iso.contact_point_b, point, atol=1e-9)


def test_isolation_reports_a_miss_and_zero_force() -> None:
    assert isolate((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), PAPER.hull) is None
    # a pure torque-like wrench whose line passes far outside the hull
    f = np.array([1.0, 0.0, 0.0])
    m = np.cross(np.array([0.0, 0.0, -2.0]), f)
    iso = isolate(f, m, PAPER.hull)
    assert iso is not None and iso.miss_m > 1.0


def test_restitution_and_alpha_are_inverse() -> None:
    for a in (0.1, 0.3, 0.9, 1.5):
        for v in (0.3, 1.0, 2.0):
            e = hc_restitution(a, v)
            assert 0.0 < e < 1.0
            assert alpha_from_restitution(e, v) == pytest.approx(a, rel=1e-6)


# ---------------------------------------------------------------- contact map


def test_contact_map_merges_hits_on_one_surface_and_round_trips(tmp_path: Path) -> None:
    cm = ContactMap()
    cm.add(1.0, (1.0, 0.0, -1.0), (-1.0, 0.0, 0.0), "rigid")
    cm.add(2.0, (1.01, 0.3, -1.2), (-0.999, 0.02, 0.0), "rigid")  # same wall
    cm.add(3.0, (0.0, 2.0, -1.0), (0.0, -1.0, 0.0), "compliant")  # another one
    assert len(cm.surfaces) == 2
    assert cm.surfaces[0].hits == 2
    near = cm.nearest((0.5, 0.0, -1.0))
    assert near is not None and near[0].id == 0 and near[1] == pytest.approx(0.5, abs=0.01)
    assert [s.id for s in cm.within((0.0, 1.9, -1.0), 0.5)] == [1]
    cm.save(tmp_path / "map.json")
    back = ContactMap.load(tmp_path / "map.json")
    assert [(s.id, s.hits, s.surface_class) for s in back.surfaces] == [(0, 2, "rigid"), (1, 1, "compliant")]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"v": 99, "surfaces": []}))
    with pytest.raises(ValueError, match="version"):
        ContactMap.load(bad)


# ------------------------------------------------------------ params, inputs


def test_bad_supervisor_params_name_the_field() -> None:
    with pytest.raises(ValueError, match="k_detect_rad_s"):
        SupervisorParams(k_detect_rad_s=float("nan"))
    with pytest.raises(ValueError, match="f_c_n"):
        SupervisorParams(f_c_n=(0.6, -1.0, 0.6))
    with pytest.raises(ValueError, match="k_baseline_rad_s"):
        SupervisorParams(k_detect_rad_s=10.0, k_baseline_rad_s=20.0)


def _hover(sup: Supervisor, n: int, t0: float = 0.0) -> list:
    q = (1.0, 0.0, 0.0, 0.0)
    evs: list = []
    for k in range(n):
        evs += sup.step(t0 + 0.004 * (k + 1), 0.004, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), q, (0.0, 0.0, -1.0),
                        (0.0, 0.0, 0.0))
    return evs


def _impact(sup: Supervisor, t0: float) -> tuple[list, list]:
    """Two samples of 5 N into the front tip (body x = 0.27 m) pushing back and sideways, then quiet."""
    q = (1.0, 0.0, 0.0, 0.0)
    f = (-5.0, 2.0, 0.0)
    r = (0.27, 0.0, 0.0)
    m = (r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0])
    evs: list = []
    dets: list = []
    for k in range(150):
        on = k < 2
        evs += sup.step(t0 + 0.004 * (k + 1), 0.004, f if on else (0.0, 0.0, 0.0), m if on else (0.0, 0.0, 0.0), q,
                        (0.0, 0.0, -1.0), (0.0, 0.0, 0.0))
        dets += sup.drain_detections()
    return evs, dets


@pytest.mark.parametrize("poison", ["force", "torque", "quaternion", "dt_zero", "dt_nan", "time_inf"])
def test_non_finite_input_is_a_counted_fault_and_changes_nothing(poison: str) -> None:
    # GIVEN two supervisors in the same hover, one of them given a bad sample
    clean, hit = Supervisor(PAPER), Supervisor(PAPER)
    _hover(clean, 100)
    _hover(hit, 100)
    nan = math.nan
    args = {"force": (0.404, 0.004, (nan, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
            "torque": (0.404, 0.004, (0.0, 0.0, 0.0), (0.0, math.inf, 0.0), (1.0, 0.0, 0.0, 0.0)),
            "quaternion": (0.404, 0.004, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (nan, 0.0, 0.0, 0.0)),
            "dt_zero": (0.404, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
            "dt_nan": (0.404, nan, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
            "time_inf": (math.inf, 0.004, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))}[poison]
    evs = hit.step(*args)
    # THEN it is one counted fault event, serialisable (a non-finite time becomes null) ...
    assert [e.type for e in evs] == [EventType.FAULT]
    assert hit.counters[EventType.FAULT] == 1
    json.dumps(event_to_dict(evs[0]), allow_nan=False)
    # ... and nothing else changed: a quiet sample is quiet, and a real impact afterwards is detected by both,
    # identically (a supervisor the bad sample had poisoned would detect nothing, and also return no events)
    assert hit.step(0.408, 0.004, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)) == []
    assert clean.step(0.408, 0.004, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)) == []
    evs_c, dets_c = _impact(clean, 0.408)
    evs_h, dets_h = _impact(hit, 0.408)
    assert len(dets_h) == 1 and dets_h == dets_c
    n = dets_h[0].plane_normal_ned
    assert np.dot(n, np.array([-5.0, 2.0, 0.0]) / math.hypot(5.0, 2.0)) > 0.95
    assert dets_h[0].contact_point_b == pytest.approx((0.27, 0.0, 0.0), abs=0.02)
    collisions = [e for e in evs_h if e.type is EventType.COLLISION]
    assert len(collisions) == 1
    assert [event_to_dict(e) for e in evs_h] == [event_to_dict(e) for e in evs_c]


def test_event_serialisation_is_versioned_and_json_safe() -> None:
    ev = TakeoffEvent(1.25, 1.30, Supervisor(PAPER).settings)
    d = event_to_dict(ev)
    assert d["v"] == 1 and d["type"] == "takeoff" and d["t_s"] == 1.25
    json.dumps(d, allow_nan=False)


def test_non_finite_event_fields_become_null_and_finite_ones_stay() -> None:
    # GIVEN a collision event with what a real one carries when something was not measured: nan stiffness,
    # restitution and speed without a velocity, an infinite signal, a plane point unknown (nan)
    nan, inf = math.nan, math.inf
    st = Supervisor(PAPER).settings
    ev = CollisionEvent(t_s=2.5, t_onset_s=2.496, force_ned=(-5.0, nan, 0.25), torque_ned=(0.0, 0.0, inf),
                        impulse_ned=(-0.02, 0.0, -inf), contact_point_b=(0.27, 0.0, 0.0),
                        plane_point_ned=(nan, nan, nan), plane_normal_ned=(-1.0, 0.0, 0.0), confidence=0.9,
                        surface_class=SurfaceClass.RIGID, surface_stiffness_n_m15=nan, restitution=nan,
                        approach_speed_m_s=nan, pulse_duration_s=0.012, hull_miss_m=0.0,
                        detection_signal_n=1.0 / 3.0, settings=st)
    d = event_to_dict(ev)
    # THEN the JSON is strict (no NaN / Infinity tokens), every non-finite number is null, nested ones too
    text = json.dumps(d, allow_nan=False)
    assert "NaN" not in text and "Infinity" not in text
    assert d["force_ned"] == [-5.0, None, 0.25] and d["torque_ned"] == [0.0, 0.0, None]
    assert d["impulse_ned"] == [-0.02, 0.0, None] and d["plane_point_ned"] == [None, None, None]
    assert d["surface_stiffness_n_m15"] is None and d["restitution"] is None and d["approach_speed_m_s"] is None
    # ... finite ones keep their value (9 significant digits), enums their value, settings are a dict
    assert d["t_s"] == 2.5 and d["detection_signal_n"] == pytest.approx(1.0 / 3.0, rel=1e-9)
    assert d["surface_class"] == "rigid" and d["type"] == "collision" and d["v"] == 1
    assert d["settings"]["f_c_n"] == list(st.f_c_n) and d["settings"]["k_detect_rad_s"] == st.k_detect_rad_s
    assert json.loads(text) == d
    # a landing with a nan tilt and a contact event with no contact point
    ld = event_to_dict(LandingEvent(3.0, 3.1, True, (0.0, 0.0, -5.0), nan, st))
    assert ld["tilt_deg"] is None and ld["consistent"] is True
    cd = event_to_dict(ContactEvent(4.0, (inf, 0.0, 0.0), (0.0, 0.0, 0.0), None, 0.0, st))
    assert cd["contact_point_b"] is None and cd["force_ned"] == [None, 0.0, 0.0]
    json.dumps([ld, cd], allow_nan=False)


# ------------------------------------------------------- closed-loop scenarios


@pytest.mark.parametrize("name", ["wall", "wall-noisy"])
def test_wall_first_impact_detected_within_three_imu_periods(name: str) -> None:
    # GIVEN the paper's wall, flown by the autopilot alone (it keeps pushing after the impact)
    res, m = evaluate(load_scenario(name), duration_s=4.0)
    c = m["collisions"]
    # THEN every impact >= 0.3 m/s in the truth is one collision event, none extra
    assert c["truth_impacts"] >= 2
    assert c["missed"] == 0 and c["extra"] == 0
    first = c["matches"][0]
    assert first["delay_imu_periods"] <= 3.0
    assert first["normal_error_deg"] < 3.0  # rigid wall with friction
    assert abs(first["plane_distance_error_m"]) < 0.03
    assert first["surface_class"] == "rigid"
    evs = [e for e in res.events if isinstance(e, CollisionEvent)]
    assert evs[0].confidence > 0.9


def test_push_is_a_contact_not_a_collision() -> None:
    res, m = evaluate(load_scenario("push"))
    assert m["events"].get("collision", 0) == 0
    starts = [e for e in res.events if isinstance(e, ContactEvent) and e.type is EventType.CONTACT_START]
    ends = [e for e in res.events if isinstance(e, ContactEvent) and e.type is EventType.CONTACT_END]
    assert len(starts) == 1 and len(ends) == 1
    assert 2.0 <= starts[0].t_s < 2.5 and 4.0 <= ends[0].t_s < 4.6
    # the push acts on the rear arm tip along +x: the contact's line of action enters at the rear
    assert starts[0].contact_point_b is not None and starts[0].contact_point_b[0] < -0.2


def test_takeoff_and_landing_events_within_150_ms() -> None:
    res, m = evaluate(load_scenario("takeoff-land"))
    g = m["ground"]
    assert g["takeoff_events"] == g["truth_takeoffs"] == 1
    assert g["landing_events"] == g["truth_landings"] == 1
    assert g["takeoff_max_error_s"] <= 0.15 and g["landing_max_error_s"] <= 0.15
    assert g["landings_consistent"] == [True]
    assert m["events"].get("collision", 0) == 0
    land = next(e for e in res.events if isinstance(e, LandingEvent))
    # detected well before an autopilot's ~1 s land detector
    assert land.t_detected_s - land.t_s < 0.5


@pytest.mark.parametrize(("config", "speed"), [("straight", 0.5), ("straight", 2.0), ("45deg-horizontal", 1.0),
                                               ("45deg-vertical", 1.5)])
def test_fig7_isolation_with_an_ideal_imu(config: str, speed: float) -> None:
    r = run_one(config, speed, seed=3)
    assert r.detected
    assert r.normal_error_deg < 0.05
    assert abs(r.distance_error_m) < 0.01


@pytest.mark.parametrize(("material", "expected"), [("polycarbonate", SurfaceClass.RIGID), ("wood", SurfaceClass.RIGID),
                                                    ("foam", SurfaceClass.COMPLIANT), ("human", SurfaceClass.SOFT)])
@pytest.mark.parametrize(("imu", "rate"), [("ideal", 1000.0), ("icm42688", 250.0)])
def test_surface_classification(material: str, expected: SurfaceClass, imu: str, rate: float) -> None:
    r = run_one("straight", 1.0, seed=5, imu=imu, imu_rate_hz=rate, material=material, friction=None)
    assert r.surface_class == expected.value


@pytest.mark.slow
def test_no_false_collision_in_ten_minutes_of_flight() -> None:
    # GIVEN 20 take-off / manoeuvre / landing cycles (~10 min) in 3 m/s wind with gusts, ICM-42688 at 250 Hz
    sc = long_flight(seed=7, cycles=20)
    assert sc.duration_s >= 600.0
    res, m = evaluate(sc)
    # THEN no collision (there is none in the truth), every take-off and landing found within 150 ms
    assert m["collisions"]["truth_impacts"] == 0
    assert m["events"].get("collision", 0) == 0
    g = m["ground"]
    assert g["truth_takeoffs"] >= 20 and g["truth_landings"] >= 20
    assert g["takeoff_events"] == g["truth_takeoffs"] and g["landing_events"] == g["truth_landings"]
    assert g["takeoff_max_error_s"] <= 0.15 and g["landing_max_error_s"] <= 0.15
    assert all(g["landings_consistent"])
    assert not any(isinstance(e, TakeoffEvent) and e.t_s < 0.5 for e in res.events)


@pytest.mark.parametrize("name", ["wall", "wall-noisy", "wall-foam"])
def test_wall_with_a_reflex_every_impact_is_one_event(name: str) -> None:
    # GIVEN the whole wall scenario with the companion's stop reflex (it no longer tips over)
    from companion.core.control.controller import ControllerParams, ReactionKind

    _, m = evaluate(load_scenario(name), control=ControllerParams(reaction=ReactionKind.STOP))
    c = m["collisions"]
    # THEN one collision event per truth impact >= 0.3 m/s, none extra, the first within 3 IMU periods
    assert c["truth_impacts"] >= 1
    assert c["missed"] == 0 and c["extra"] == 0  # (a later gentle touch of the foam is a real contact)
    assert c["matches"][0]["delay_imu_periods"] <= 3.0


def test_a_nan_position_does_not_blind_the_take_off_detector() -> None:
    sup = Supervisor(PAPER)
    q = (1.0, 0.0, 0.0, 0.0)
    w = PAPER.weight_n
    t = 0.0
    for _ in range(125):  # 0.5 s landed
        t += 0.004
        sup.step(t, 0.004, (0.0, 0.0, -w), (0.0, 0.0, 0.0), q, (0.0, 0.0, -0.085), (0.0, 0.0, 0.0), t)
    sup.step(t + 0.004, 0.004, (0.0, 0.0, -w), (0.0, 0.0, 0.0), q, (math.nan, 0.0, math.nan), (0.0, 0.0, 0.0), t)
    t += 0.004
    events = []
    for k in range(250):  # lift-off and climb
        t += 0.004
        z = -0.085 - 0.5 * k * 0.004
        events += sup.step(t, 0.004, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), q, (0.0, 0.0, z), (0.0, 0.0, -0.5), t)
    assert any(isinstance(e, TakeoffEvent) for e in events)


def test_an_impact_without_rebound_is_compliant_not_unknown() -> None:
    from companion.core.supervision.classify import classify, pulse_features

    f = pulse_features([20.0, 0.0], 0.004, 0.5, 1.0)
    assert f.restitution == 0.0 and f.alpha_s_m >= 1.0
    assert classify(f, 0.004) is SurfaceClass.COMPLIANT
