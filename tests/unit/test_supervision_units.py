"""The supervisor's units one by one (filters, detector (18), phase tracker, contacts, impact (19)),
and a golden record of the composed Supervisor on a synthetic flight.

The golden record (tests/data/supervision/synthetic_flight.json) was written by the supervisor as it
was before it was split into these units; regenerate it only for an intended behaviour change:
``.venv/bin/python -m tests.unit.test_supervision_units``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.frames import Vec3
from companion.core.supervision.contacts import ContactTracker
from companion.core.supervision.detection import CollisionDetector, threshold_ratio
from companion.core.supervision.events import Event, EventType, SupervisorSettings, event_to_dict
from companion.core.supervision.filters import WrenchFilters
from companion.core.supervision.impact import ImpactTracker
from companion.core.supervision.phase import GROUND_HEIGHT_TAU_S, FlightPhase, PhaseTracker
from companion.core.supervision.supervisor import Supervisor, SupervisorParams

PAPER = load_vehicle("paper-quad")
P = SupervisorParams()
SETTINGS = SupervisorSettings(P.f_c_n, P.k_detect_rad_s, P.k_baseline_rad_s, P.f_contact_n, P.isolation_window_s)
GOLDEN = Path(__file__).resolve().parents[1] / "data" / "supervision" / "synthetic_flight.json"
Z3: Vec3 = (0.0, 0.0, 0.0)
ID_Q = (1.0, 0.0, 0.0, 0.0)


# -------------------------------------------------------------------- filters
def test_filters_are_exact_first_order_lags_and_the_baseline_freezes() -> None:
    f = WrenchFilters(P.k_detect_rad_s, P.k_baseline_rad_s, P.k_contact_rad_s, freeze_max_s=0.15)
    f.start(Z3, Z3)
    dt = 1e-3
    for k in range(1, 21):  # a 1 N step on x for 20 ms
        band = f.update(k * dt, dt, (1.0, 0.0, 0.0), Z3)
    t = 20 * dt
    assert f.f_det[0] == pytest.approx(1.0 - math.exp(-P.k_detect_rad_s * t), rel=1e-12)
    assert f.f_base[0] == pytest.approx(1.0 - math.exp(-P.k_baseline_rad_s * t), rel=1e-12)
    assert f.f_slow[0] == pytest.approx(1.0 - math.exp(-P.k_contact_rad_s * t), rel=1e-12)
    assert band == f.band_passed_force_ned
    # frozen: the baseline holds for freeze_max_s, then follows again
    f.freeze(t)
    held = f.f_base
    for k in range(21, 169):
        f.update(k * dt, dt, (1.0, 0.0, 0.0), Z3)
    assert f.f_base == held
    f.update(0.172, dt, (1.0, 0.0, 0.0), Z3)
    assert f.frozen_since < 0.0 and f.f_base[0] > held[0]


def test_a_slow_push_passes_below_the_band_pass_threshold() -> None:
    # a ramp of r N/s gives about r / K_base of band-passed force: 5 N/s stays below f_c = 0.6 N
    f = WrenchFilters(P.k_detect_rad_s, P.k_baseline_rad_s, P.k_contact_rad_s, 0.15)
    f.start(Z3, Z3)
    dt = 1e-3
    peak = 0.0
    for k in range(1, 2001):
        band = f.update(k * dt, dt, (5.0 * k * dt, 0.0, 0.0), Z3)
        peak = max(peak, threshold_ratio(band, P.f_c_n))
    assert peak == pytest.approx(5.0 * (1 / P.k_baseline_rad_s - 1 / P.k_detect_rad_s) / 0.6, rel=0.02)
    assert peak < 1.0


# ------------------------------------------------------------------- detector
def test_detector_fires_once_and_rearms_after_quiet() -> None:
    d = CollisionDetector(rearm_s=0.05)
    assert not d.update(0.000, 0.9, busy=False)
    assert d.update(0.001, 1.2, busy=False)  # (18)
    assert not d.armed
    assert not d.update(0.002, 3.0, busy=False)  # the same collision
    for k in range(3, 53):
        assert not d.update(k * 1e-3, 0.1, busy=False)
    assert not d.armed  # 0.049 s of quiet
    d.update(0.0535, 0.1, busy=False)
    assert d.armed
    assert not d.update(0.054, 2.0, busy=True)  # an impact still being measured blocks a new one
    assert d.update(0.055, 2.0, busy=False)


def test_detector_retrigger_on_a_much_stronger_impact() -> None:
    d = CollisionDetector(rearm_s=0.05, retrigger_ratio=5.0)
    assert d.update(0.0, 1.5, busy=False)
    assert not d.update(0.02, 6.0, busy=False)  # strong but too soon
    assert d.update(0.06, 6.0, busy=False)  # strong, rearm_s after the last detection, never quiet


# -------------------------------------------------------------- phase tracker
def _phases() -> PhaseTracker:
    return PhaseTracker(PAPER.weight_n, SETTINGS, takeoff_load_frac=P.takeoff_load_frac,
                        takeoff_confirm_s=P.takeoff_confirm_s, takeoff_climb_m=P.takeoff_climb_m,
                        landing_load_frac=P.landing_load_frac, landing_confirm_s=P.landing_confirm_s,
                        landing_retouch_s=P.landing_retouch_s, ground_gate_m=P.ground_gate_m,
                        default_ground_z_ned_m=P.default_ground_z_ned_m, landing_max_tilt_deg=P.landing_max_tilt_deg,
                        landing_max_lateral_frac=P.landing_max_lateral_frac)


def test_takeoff_needs_the_load_gone_and_a_climb() -> None:
    ph = _phases()
    mg = PAPER.weight_n
    ph.initial((0.0, 0.0, -mg), (0.0, 0.0, 0.0))
    assert ph.phase is FlightPhase.LANDED and ph.z_ground == 0.0
    dt = 1e-3
    assert ph.step_landed(0.0, dt, Z3, (0.0, 0.0, 0.0)) is None  # unloaded, not climbed
    # a climb at 0.5 m/s: confirmed once the low-passed height (GROUND_HEIGHT_TAU_S) is takeoff_climb_m up
    ev = None
    k = 0
    while ev is None and k < 1000:
        k += 1
        ev = ph.step_landed(k * dt, dt, Z3, (0.0, 0.0, -0.5 * k * dt))
    assert ev is not None and ev.type is EventType.TAKEOFF and ev.t_s == 0.0 and ph.phase is FlightPhase.AIRBORNE
    assert ev.t_detected_s >= 0.05  # takeoff_confirm_s
    # (the low-passed height lags a climb at v by v GROUND_HEIGHT_TAU_S)
    z_lp = 0.5 * (ev.t_detected_s - GROUND_HEIGHT_TAU_S * (1.0 - math.exp(-ev.t_detected_s / GROUND_HEIGHT_TAU_S)))
    assert z_lp == pytest.approx(0.03, abs=0.002)


def test_takeoff_is_not_found_in_the_noise_of_the_position_estimate() -> None:
    # GIVEN a vehicle resting with the ground carrying little of its weight (a slow landing, the thrust not cut)
    # and a position estimate jumping by +-4 cm (noisy profile at 100 Hz): no take-off
    ph = _phases()
    mg = PAPER.weight_n
    ph.initial((0.0, 0.0, -mg), (0.0, 0.0, 0.0))
    rng = np.random.default_rng(3)
    dt = 2e-3
    z = 0.0
    for k in range(2000):
        if k % 5 == 0:
            z = float(rng.uniform(-0.04, 0.04))
        assert ph.step_landed(k * dt, dt, (0.0, 0.0, -0.05 * mg), (0.0, 0.0, z)) is None, k
    assert ph.phase is FlightPhase.LANDED


@pytest.mark.parametrize("rate_hz", [1000.0, 250.0])
def test_ground_height_tracks_with_one_time_constant_at_any_imu_rate(rate_hz: float) -> None:
    ph = _phases()
    mg = PAPER.weight_n
    ph.initial((0.0, 0.0, -mg), (0.0, 0.0, 0.0))
    dt = 1.0 / rate_hz
    n = round(GROUND_HEIGHT_TAU_S / dt)
    for k in range(n):  # the resting height steps 10 cm down
        ph.step_landed(k * dt, dt, (0.0, 0.0, -mg), (0.0, 0.0, 0.1))
    assert ph.z_ground == pytest.approx(0.1 * (1.0 - math.exp(-n * dt / GROUND_HEIGHT_TAU_S)), rel=1e-9)
    assert ph.z_ground == pytest.approx(0.1 * (1.0 - math.exp(-1.0)), rel=0.01)


def test_ground_height_at_1khz_is_the_tuned_per_sample_filter() -> None:
    ph = _phases()
    mg = PAPER.weight_n
    ph.initial((0.0, 0.0, -mg), (0.0, 0.0, 0.0))
    z = 0.0
    for k in range(500):
        ph.step_landed(k * 1e-3, 1e-3, (0.0, 0.0, -mg), (0.0, 0.0, 0.2))
        z = 0.99 * z + 0.01 * 0.2
    assert ph.z_ground == pytest.approx(z, rel=1e-13)


def test_touchdown_confirms_a_landing_and_reports_inconsistency() -> None:
    ph = _phases()
    ph.initial(Z3, (0.0, 0.0, -1.0))
    assert ph.phase is FlightPhase.AIRBORNE
    mg = PAPER.weight_n
    assert not ph.ground_reaction((0.0, 0.0, -mg), (0.0, 0.0, -1.0))  # 1 m up: not the ground
    assert not ph.ground_reaction((mg, 0.0, -mg), (0.0, 0.0, 0.0))  # sideways: not a touchdown
    assert ph.ground_reaction((0.0, 0.0, -mg), (0.0, 0.0, 0.0))
    out: list[Event] = []
    assert not ph.touchdown(1.0, None, (0.0, 0.0, -mg), None, ID_Q, (0.0, 0.0, 0.0), out)
    tilted = (math.cos(0.2), math.sin(0.2), 0.0, 0.0)  # 22.9 deg of roll
    assert ph.touchdown(1.1, None, (0.0, 0.0, -mg), None, tilted, (0.0, 0.0, 0.0), out)
    assert [e.type for e in out] == [EventType.LANDING, EventType.FAULT]
    assert out[0].t_s == 1.0 and not out[0].consistent  # type: ignore[attr-defined]
    assert ph.phase is FlightPhase.LANDED


# ------------------------------------------------------------------- contacts
def test_contact_starts_and_ends_with_hysteresis() -> None:
    c = _tracker()
    out: list[Event] = []
    f_push = (-1.0, 0.0, 0.0)
    m_push = tuple(np.cross((0.27, 0.0, 0.0), f_push))
    for k in range(300):
        c.step(1.0 + k * 1e-3, 1e-3, f_push, m_push, ID_Q, Z3, 0.0, Z3, out)  # type: ignore[arg-type]
    assert c.in_contact and [e.type for e in out] == [EventType.CONTACT_START]
    assert out[0].t_s == 1.0
    np.testing.assert_allclose(out[0].contact_point_b, (0.27, 0.0, 0.0), atol=1e-9)  # type: ignore[attr-defined]
    for k in range(300):
        # below f_contact but above half: still on
        c.step(2.0 + k * 1e-3, 1e-3, (-0.3, 0.0, 0.0), Z3, ID_Q, Z3, 0.0, Z3, out)
    assert c.in_contact
    for k in range(300):
        c.step(3.0 + k * 1e-3, 1e-3, Z3, Z3, ID_Q, Z3, 0.0, Z3, out)
    assert not c.in_contact and out[-1].type is EventType.CONTACT_END and out[-1].t_s == 3.0
    c.end(4.0, ID_Q, out)  # idempotent
    assert len(out) == 2


def _tracker(settle_s: float = 0.0) -> ContactTracker:
    # the paper quad: rim radius 0.27 m, half of it the lever of the torque bar (SupervisorParams.contact_lever_frac)
    return ContactTracker(PAPER.hull, SETTINGS, f_contact_n=0.4, contact_on_s=0.25, contact_off_s=0.25,
                          sigma_ratio=5.0, level_tau_s=1.0, lever_m=0.135, settle_s=settle_s)


GUSTY = (0.3, 0.3, 0.3)  # a measured force spread: the bar is 1.5 N per axis


def test_a_push_lost_in_the_gusts_is_found_by_its_twist() -> None:
    """1 N tangential at the rim in a 1.5 N gust bar: the force does not stand out, the yaw torque does (bar
    0.4 N x 0.135 m = 0.054 N m); it ends when the twist goes."""
    c = _tracker(settle_s=0.6)
    out: list[Event] = []
    f_push = (0.0, 1.0, 0.0)
    m_push = tuple(float(x) for x in np.cross((0.27, 0.0, 0.0), f_push))  # 0.27 N m of yaw
    for k in range(1000):
        c.step(1.0 + k * 1e-3, 1e-3, f_push, m_push, ID_Q, GUSTY, 0.0, Z3, out)  # type: ignore[arg-type]
    assert [e.type for e in out] == [EventType.CONTACT_START] and c.open[0].by_torque
    np.testing.assert_allclose(out[0].torque_ned, m_push, atol=1e-12)  # type: ignore[attr-defined]
    for k in range(1000):  # the push ends
        c.step(2.0 + k * 1e-3, 1e-3, Z3, Z3, ID_Q, GUSTY, 0.0, Z3, out)
    assert [e.type for e in out] == [EventType.CONTACT_START, EventType.CONTACT_END] and not c.in_contact
    assert 2.0 <= out[1].t_s < 2.3


def test_roll_and_pitch_torque_is_not_a_twist() -> None:
    """The wind acts about the centre of pressure on the body z axis: its torque (here 0.3 N m of roll and
    pitch, far above the yaw bar) opens no contact."""
    c = _tracker()
    out: list[Event] = []
    for k in range(1000):
        c.step(1.0 + k * 1e-3, 1e-3, (0.5, 0.0, 0.0), (0.3, -0.3, 0.0), ID_Q, GUSTY, 0.0, Z3, out)
    assert out == [] and not c.in_contact


def test_a_twist_that_changes_under_an_open_push_is_no_new_contact() -> None:
    """A vehicle yawing under a push turns the push's lever arm: the twist changes, the force stays; the open
    contact's level changes, no contact starts on top of it, and it ends with the push."""
    c = _tracker()
    out: list[Event] = []
    f_push = (-1.0, 0.0, 0.0)  # radial: stands out by its force (still air), no twist
    for k in range(500):
        c.step(1.0 + k * 1e-3, 1e-3, f_push, Z3, ID_Q, Z3, 0.0, Z3, out)
    assert [e.type for e in out] == [EventType.CONTACT_START]
    for k in range(1000):  # the lever arm turns: 0.2 N m of yaw appears, same force
        c.step(1.5 + k * 1e-3, 1e-3, f_push, (0.0, 0.0, 0.2), ID_Q, Z3, 0.0, Z3, out)
    assert [e.type for e in out] == [EventType.CONTACT_START] and len(c.open) == 1
    assert c.open[0].torque_b[2] == pytest.approx(0.2, abs=0.05)
    for k in range(1000):
        c.step(2.5 + k * 1e-3, 1e-3, Z3, Z3, ID_Q, Z3, 0.0, Z3, out)
    assert [e.type for e in out] == [EventType.CONTACT_START, EventType.CONTACT_END]


def test_contact_tracker_rejects_a_bad_lever() -> None:
    with pytest.raises(ValueError, match="lever_m"):
        ContactTracker(PAPER.hull, SETTINGS, f_contact_n=0.4, contact_on_s=0.25, contact_off_s=0.25,
                       sigma_ratio=5.0, level_tau_s=1.0, lever_m=0.0)


# --------------------------------------------------------------------- impact
def test_impact_isolates_a_tip_hit_and_classifies_it() -> None:
    tr = ImpactTracker(PAPER, P.f_c_n, P.isolation_window_s, P.pulse_window_max_s, SETTINGS)
    f = WrenchFilters(P.k_detect_rad_s, P.k_baseline_rad_s, P.k_contact_rad_s, P.freeze_max_s)
    f.start(Z3, Z3)
    r = np.array((0.27, 0.0, 0.0))
    f_hit = np.array((-20.0, 0.0, 0.0))
    m_hit = tuple(np.cross(r, f_hit))
    out: list[Event] = []
    dt = 1e-3
    tr.start(1.0, dt, ID_Q, (0.0, 0.0, -1.0), (1.0, 0.0, 0.0), 10.0, (0.999, Z3, Z3, ID_Q), f)
    assert f.frozen_since == 1.0
    tr.measure(1.0, dt, tuple(f_hit), m_hit, ID_Q, ID_Q, out)  # type: ignore[arg-type]
    assert tr.drain_detections() == []  # the isolation window closes with the next sample
    tr.measure(1.0 + dt, dt, Z3, Z3, ID_Q, ID_Q, out)
    det = tr.drain_detections()
    assert len(det) == 1
    np.testing.assert_allclose(det[0].contact_point_b, r, atol=1e-9)
    np.testing.assert_allclose(det[0].plane_normal_ned, (-1.0, 0.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(det[0].plane_point_ned, (0.27, 0.0, -1.0), atol=1e-9)
    ev = None
    for k in range(2, 10):
        ev = tr.measure(1.0 + k * dt, dt, Z3, Z3, ID_Q, ID_Q, out)
        if ev is not None:
            break
    assert ev is not None and ev.type is EventType.COLLISION and tr.impact is None
    assert ev.approach_speed_m_s == pytest.approx(1.0)


# ------------------------------------------------------- golden: the composed supervisor
def synthetic_flight(seed: int = 3) -> list[tuple[Any, ...]]:
    """Supervisor inputs of a synthetic flight at 1 kHz: landed, take-off, a tip impact, a push, landing."""
    rng = np.random.default_rng(seed)
    mg = PAPER.weight_n
    dt = 1e-3
    rows = []
    for k in range(1, 11001):
        t = k * dt
        z = 0.0 if t < 1.0 or t >= 9.0 else -min(1.0, (t - 1.0))
        vz = -1.0 if 1.0 <= t < 2.0 else 0.0
        f = np.array([0.0, 0.0, -mg if (t < 1.0 or t >= 9.0) else 0.0])
        m = np.zeros(3)
        if 3.0 <= t < 3.002:  # a 2 ms, 15 N knock on the front tip
            fk = np.array([-15.0, 0.0, 0.0])
            f += fk
            m += np.cross((0.27, 0.0, 0.0), fk)
        if 5.0 <= t < 7.0:  # a 1 N push on the right tip, 0.2 s ramps
            a = min(1.0, (t - 5.0) / 0.2, (7.0 - t) / 0.2)
            fp = np.array([0.0, -1.0, 0.0]) * a
            f += fp
            m += np.cross((0.0, 0.27, 0.0), fp)
        f += rng.normal(0.0, 0.05, 3)
        m += rng.normal(0.0, 0.002, 3)
        q = (math.cos(0.01 * math.sin(t)), math.sin(0.01 * math.sin(t)), 0.0, 0.0)
        rows.append((t, dt, tuple(float(x) for x in f), tuple(float(x) for x in m), q, (0.0, 0.0, z),
                     (0.0, 0.0, vz), t))
    return rows


def run_synthetic(sup: Any) -> dict[str, Any]:
    events: list[dict[str, Any]] = []
    dets: list[dict[str, Any]] = []
    for row in synthetic_flight():
        events.extend(event_to_dict(e) for e in sup.step(*row))
        dets.extend({"t_s": d.t_s, "plane_normal_ned": list(d.plane_normal_ned),
                     "plane_point_ned": list(d.plane_point_ned) if d.plane_point_ned else None,
                     "contact_point_b": list(d.contact_point_b)} for d in sup.drain_detections())
    return {"events": events, "detections": dets}


def _close(a: Any, b: Any, path: str = "") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list | tuple):
        assert isinstance(b, list | tuple) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), path
    else:
        assert a == b, path


def test_supervisor_matches_its_golden_record() -> None:
    # GIVEN the synthetic flight WHEN the composed supervisor runs it THEN every event and detection is the record's
    got = run_synthetic(Supervisor(PAPER))
    want = json.loads(GOLDEN.read_text())
    types = [e["type"] for e in want["events"]]
    assert types.count("collision") == 1 and "takeoff" in types and "landing" in types and "contact" in types
    _close(json.loads(json.dumps(got)), want)


if __name__ == "__main__":  # regenerate the golden record (an intended behaviour change only)
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN.write_text(json.dumps(run_synthetic(Supervisor(PAPER)), indent=1) + "\n")
