"""Thresholds that follow the vehicle (weight floors, measured noise) and the take-off found by height."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.supervision.events import SupervisorSettings
from companion.core.supervision.phase import TAKEOFF_CERTAIN_CLIMB_M, FlightPhase, PhaseTracker
from companion.core.supervision.supervisor import Supervisor, SupervisorParams
from companion.core.supervision.thresholds import NoiseTracker, vehicle_thresholds

P = SupervisorParams()


def test_weight_floors_raise_only() -> None:
    # a light vehicle keeps the configured newtons; a 3 kg one gets fractions of its weight
    assert vehicle_thresholds(5.4, (0.6, 0.6, 0.6), 0.4, 0.03, 0.02) == ((0.6, 0.6, 0.6), 0.4)
    fc, fcon = vehicle_thresholds(29.42, (0.6, 0.6, 1.0), 0.4, 0.03, 0.02)
    assert fc == pytest.approx((0.8826, 0.8826, 1.0)) and fcon == pytest.approx(0.5884)
    with pytest.raises(ValueError, match="weight_n"):
        vehicle_thresholds(0.0, (0.6, 0.6, 0.6), 0.4, 0.03, 0.02)


def test_supervisor_uses_the_vehicles_thresholds() -> None:
    heavy = Supervisor(load_vehicle("x500-3kg"))
    assert heavy.settings.f_c_n == pytest.approx((0.03 * heavy.mg,) * 3)
    assert heavy.settings.f_contact_n == pytest.approx(0.02 * heavy.mg)
    light = Supervisor(load_vehicle("paper-quad"))
    assert light.settings.f_c_n == P.f_c_n and light.settings.f_contact_n == P.f_contact_n
    with pytest.raises(ValueError, match="collision_weight_frac"):
        SupervisorParams(collision_weight_frac=1.5)


def test_noise_tracker_follows_the_measured_noise_and_keeps_the_floor() -> None:
    rng = np.random.default_rng(1)
    nt = NoiseTracker((0.6, 0.6, 0.6), 5.0, 2.0)
    # quiet: the floor stands
    for _ in range(5000):
        nt.update(1e-3, tuple(0.01 * rng.standard_normal(3)))
    assert nt.f_c_n == (0.6, 0.6, 0.6)
    assert nt.sigma_ned[0] == pytest.approx(0.01, rel=0.2)
    # a noisier estimate on one axis (0.3 N RMS, above f_c / 5): that axis' threshold rises to ~5 sigma
    for _ in range(20000):
        x = 0.01 * rng.standard_normal(3)
        nt.update(1e-3, (0.3 * rng.standard_normal(), x[1], x[2]))
    assert 1.2 < nt.f_c_n[0] < 1.7 and nt.f_c_n[1:] == (0.6, 0.6)
    # a single large sample (an impact's first one) moves it by its clipped share only
    before = nt.f_c_n[0]
    nt.update(1e-3, (100.0, 0.0, 0.0))
    assert nt.f_c_n[0] < 1.01 * before
    nt.reset()
    assert nt.f_c_n == (0.6, 0.6, 0.6)
    with pytest.raises(ValueError, match="ratio"):
        NoiseTracker((0.6, 0.6, 0.6), 0.0, 1.0)


def _phases(mg: float) -> PhaseTracker:
    s = SupervisorSettings(P.f_c_n, P.k_detect_rad_s, P.k_baseline_rad_s, P.f_contact_n, P.isolation_window_s)
    return PhaseTracker(mg, s, takeoff_load_frac=P.takeoff_load_frac, takeoff_confirm_s=P.takeoff_confirm_s,
                        takeoff_climb_m=P.takeoff_climb_m, landing_load_frac=P.landing_load_frac,
                        landing_confirm_s=P.landing_confirm_s, landing_retouch_s=P.landing_retouch_s,
                        ground_gate_m=P.ground_gate_m, default_ground_z_ned_m=P.default_ground_z_ned_m,
                        landing_max_tilt_deg=P.landing_max_tilt_deg,
                        landing_max_lateral_frac=P.landing_max_lateral_frac)


@pytest.mark.parametrize(("load_frac", "takes_off"), [(0.3, True), (1.0, False)])
def test_a_climb_with_a_standing_upward_force_is_a_takeoff(load_frac: float, takes_off: bool) -> None:
    # GIVEN a vehicle found resting at z = 0 that climbs while the estimate keeps an upward force (a wrong thrust
    # model: 30 % of the weight) -- or a hand carrying it up (all of the weight)
    mg = 10.0
    ph = _phases(mg)
    ph.initial((0.0, 0.0, -mg), (0.0, 0.0, 0.0))
    ev = None
    for k in range(1, 2000):
        z = -1e-3 * k  # 1 m/s
        ev = ph.step_landed(k * 1e-3, 1e-3, (0.0, 0.0, -load_frac * mg), (0.0, 0.0, z))
        if ev is not None:
            break
    # THEN a take-off once it is TAKEOFF_CERTAIN_CLIMB_M up, not while a hand holds its weight
    assert (ev is not None) is takes_off
    if takes_off:
        assert ph.phase is FlightPhase.AIRBORNE and ev.t_detected_s == pytest.approx(TAKEOFF_CERTAIN_CLIMB_M, abs=2e-3)
    else:
        assert ph.phase is FlightPhase.LANDED
