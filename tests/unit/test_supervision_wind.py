"""Wind is not touch, and contacts that overlap: the aerodynamic estimate and the contact stack on synthetic
data, then short simulated flights in gusty wind with and without a push (docs/SUPERVISION.md)."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.frames import Vec3, cross_f, euler_to_quat, mat_t_vec_f, mat_vec_f, rot_f
from companion.core.supervision.aero import AeroEstimator
from companion.core.supervision.events import ContactEvent, Event, EventType
from companion.core.supervision.supervisor import Supervisor, SupervisorParams
from companion.evaluate.wind_touch import run_cell

HEXA = load_vehicle("hexa-x")  # the draggiest shipped airframe: the wind's force is the largest
DT = 0.004  # 250 Hz
TIP_RIGHT: Vec3 = (0.0, 0.38, 0.0)  # the hexa's right arm tip (a hull vertex's edge)
TIP_FRONT: Vec3 = (0.33, 0.19, 0.0)  # its front-right arm tip


def _drag() -> Vec3:
    d = HEXA.drag_lin_b
    return (float(d[0]), float(d[1]), float(d[2]))


def gusts(seconds: float, mean_ned: Vec3, sigma_m_s: float, seed: int, length_m: float = 50.0) -> np.ndarray:
    """A wind with Ornstein-Uhlenbeck gusts of the Dryden scale (rate V/L, std sigma), one row per sample."""
    rng = np.random.default_rng(seed)
    n = round(seconds / DT)
    lam = max(1.0, float(np.linalg.norm(mean_ned))) / length_m
    a = math.exp(-lam * DT)
    g = np.zeros(3)
    out = np.empty((n, 3))
    for i in range(n):
        g = a * g + sigma_m_s * math.sqrt(1.0 - a * a) * rng.standard_normal(3)
        out[i] = np.asarray(mean_ned) + g
    return out


def fly(wind: np.ndarray, pushes: list[tuple[float, float, Vec3, Vec3]], seed: int = 1,
        params: SupervisorParams | None = None) -> list[Event]:
    """A hovering vehicle (level, still, 1.5 m up) whose per-sample force is the drag of ``wind`` plus the
    pushes (t_on, t_off, force NED, body point; 0.2 s ramps) plus estimate noise."""
    rng = np.random.default_rng(seed)
    sup = Supervisor(HEXA, params)
    d = _drag()
    q = (1.0, 0.0, 0.0, 0.0)
    events: list[Event] = []
    for i, w in enumerate(wind):
        t = (i + 1) * DT
        f = [d[0] * w[0], d[1] * w[1], d[2] * w[2]]  # level and still: D (w - 0)
        m = [0.0, 0.0, 0.0]
        for t_on, t_off, fp, rb in pushes:
            a = min(1.0, max(0.0, (t - t_on) / 0.2), max(0.0, (t_off - t) / 0.2))
            if a > 0.0:
                fa: Vec3 = (fp[0] * a, fp[1] * a, fp[2] * a)
                mp = cross_f(rb, fa)
                for k in range(3):
                    f[k] += fa[k]
                    m[k] += mp[k]
        f = [x + float(rng.normal(0.0, 0.3)) for x in f]
        m = [x + float(rng.normal(0.0, 0.01)) for x in m]
        events += sup.step(t, DT, (f[0], f[1], f[2]), (m[0], m[1], m[2]), q, (0.0, 0.0, -1.5), (0.0, 0.0, 0.0), t)
    return events


def contacts(events: list[Event], kind: EventType) -> list[ContactEvent]:
    return [e for e in events if isinstance(e, ContactEvent) and e.type is kind]


# ------------------------------------------------------------------------------- the aerodynamic estimate
def test_wind_estimate_recovers_the_wind_from_drag_while_the_vehicle_moves_and_turns() -> None:
    # GIVEN the drag force of a 6 m/s wind on a vehicle flying a circle at 1.5 m/s, yawing with it
    d = _drag()
    aero = AeroEstimator(d, k_slow_rad_s=5.0, track_tau_s=0.5, spread_tau_s=30.0, max_wind_m_s=25.0, lag_s=0.5)
    w = (4.0, -4.0, 0.5)
    for i in range(round(20.0 / DT)):
        t = i * DT
        yaw = 0.3 * t
        v = (1.5 * math.cos(yaw), 1.5 * math.sin(yaw), 0.0)
        qa = euler_to_quat(0.05, -0.08, yaw)
        q = (float(qa[0]), float(qa[1]), float(qa[2]), float(qa[3]))
        # the body-frame drag of the air-relative velocity, rotated to NED
        R = rot_f(q)
        vb = mat_t_vec_f(R, (v[0] - w[0], v[1] - w[1], v[2] - w[2]))
        f = mat_vec_f(R, (-d[0] * vb[0], -d[1] * vb[1], -d[2] * vb[2]))
        r = aero.residual(t, DT, f, q, v)
        aero.learn(t, f, q, r, (0.08, 0.08, 0.08))
    # THEN the wind is the truth's, the aerodynamic force explains the force, the residual's spread is small
    assert math.dist(aero.wind_ned, w) < 0.1
    assert math.dist(aero.aero_force_ned, f) < 0.02
    assert max(aero.spread_ned) < 0.05  # (the start's convergence included)


def test_aero_estimator_rejects_bad_settings() -> None:
    with pytest.raises(ValueError, match="track_tau_s"):
        AeroEstimator(_drag(), k_slow_rad_s=5.0, track_tau_s=0.0, spread_tau_s=30.0, max_wind_m_s=25.0, lag_s=0.5)
    with pytest.raises(ValueError, match="drag"):
        AeroEstimator((0.1, -0.1, 0.1), k_slow_rad_s=5.0, track_tau_s=0.5, spread_tau_s=30.0, max_wind_m_s=25.0,
                      lag_s=0.5)
    with pytest.raises(ValueError, match="wind_lag_s"):
        SupervisorParams(wind_lag_s=math.nan)


# ------------------------------------------------------------------------ wind vs touch (synthetic data)
def test_gusty_wind_is_no_contact_but_a_push_in_it_is() -> None:
    # GIVEN 8 m/s of wind with 2 m/s gusts on the hexa (its drag: ~1 N of wind force, gusts of +-0.5 N)
    wind = gusts(90.0, (-6.0, 5.3, 0.0), 2.0, seed=4)
    assert float(np.median(np.hypot(wind[:, 0], wind[:, 1]))) * _drag()[0] > 0.8  # a fixed 0.4 N bar: a contact
    # WHEN it hovers through it: no contact (the fixed 0.4 N bar on the slow force would see one)
    quiet = fly(wind, [])
    assert contacts(quiet, EventType.CONTACT_START) == []
    # WHEN a 1 N push on the right tip comes at 60 s for 3 s, across the wind
    pushed = fly(wind, [(60.0, 63.2, (0.0, -1.0, 0.0), TIP_RIGHT)])
    starts, ends = contacts(pushed, EventType.CONTACT_START), contacts(pushed, EventType.CONTACT_END)
    # THEN one contact, within 0.5 s, with the push's force apart from the wind's and its point on that tip
    assert len(starts) == 1
    s = starts[0]
    assert 60.0 <= s.t_s <= 60.5
    assert s.force_ned[1] == pytest.approx(-1.0, abs=0.3) and abs(s.force_ned[0]) < 0.3
    assert math.hypot(*s.aero_force_ned[:2]) > 0.5  # the wind's force is reported apart
    assert s.contact_point_b is not None and math.dist(s.contact_point_b, TIP_RIGHT) < 0.05
    # (its end: the gust under the held wind estimate fell by ~0.45 N during the push, which the supervisor
    # cannot tell from a lighter push; the end comes when the wind is back or the remainder falls below the bar)
    assert len(ends) <= 1 and all(e.contact_id == s.contact_id and e.t_s >= 63.0 for e in ends)


def test_a_push_in_moderate_gusts_ends_with_its_release() -> None:
    wind = gusts(40.0, (4.0, 3.0, 0.0), 1.0, seed=5)
    ev = fly(wind, [(20.0, 23.2, (0.0, -1.0, 0.0), TIP_RIGHT)])
    starts, ends = contacts(ev, EventType.CONTACT_START), contacts(ev, EventType.CONTACT_END)
    assert len(starts) == 1 and 20.0 <= starts[0].t_s <= 20.5
    assert len(ends) == 1 and 23.0 <= ends[0].t_s <= 24.0 and ends[0].contact_id == starts[0].contact_id


def test_a_contact_on_top_of_a_sustained_one_is_its_own_event() -> None:
    # GIVEN a hover in light wind, a 1 N push on the right tip from 10 to 20 s and a second one, on the front
    # tip, from 14 to 17 s
    wind = gusts(25.0, (2.0, 0.0, 0.0), 0.5, seed=2)
    ev = fly(wind, [(10.0, 20.0, (0.0, -1.0, 0.0), TIP_RIGHT), (14.0, 17.0, (-1.0, 0.0, 0.0), TIP_FRONT)])
    starts, ends = contacts(ev, EventType.CONTACT_START), contacts(ev, EventType.CONTACT_END)
    # THEN two starts: the second while the first is open, with its own force and contact point
    assert [s.contact_id for s in starts] == [1, 2]
    assert [s.open_contacts for s in starts] == [1, 2]
    first, second = starts
    assert 10.0 <= first.t_s <= 10.5 and 14.0 <= second.t_s <= 14.5
    assert second.force_ned[0] == pytest.approx(-1.0, abs=0.3) and abs(second.force_ned[1]) < 0.3
    assert second.contact_point_b is not None and math.dist(second.contact_point_b, TIP_FRONT) < 0.06
    # AND each ends with its own push: the second at ~17 s (the first still open), the first at ~20 s
    assert [e.contact_id for e in ends] == [2, 1]
    assert 16.8 <= ends[0].t_s <= 17.6 and ends[0].open_contacts == 1
    assert 19.8 <= ends[1].t_s <= 20.6 and ends[1].open_contacts == 0


# ------------------------------------------------------------------------------ simulated flights in wind
def test_simulated_flight_in_gusty_wind_has_no_contact_and_a_push_in_it_is_one() -> None:
    # GIVEN the hexa, ICM-42688 at 250 Hz, 8 m/s of wind with 2 m/s Dryden gusts, slow legs
    quiet = run_cell("hexa-x", 8.0, 2.0, 20.0, seed=3)
    assert quiet.collisions == 0 and quiet.contacts == 0
    # WHEN a 1 N push comes at 7.5 s in the same wind
    # THEN it is a contact, within 0.6 s
    pushed = run_cell("hexa-x", 8.0, 2.0, 20.0, seed=3, pushes=True)
    assert pushed.pushes_total == 1 and pushed.pushes_detected == 1 and pushed.false_contacts == 0
    assert pushed.collisions == 0 and pushed.delays_s[0] < 0.6


def test_a_push_lost_in_strong_gusts_on_a_heavy_draggy_airframe_is_found_by_its_twist() -> None:
    # GIVEN the x500-3kg (drag 0.25 N/(m/s), its drag acting 6 cm above the centre of mass), 8 m/s of wind with
    # 2 m/s gusts: their force wanders by more than 1 N, so a 1 N push on its rear rim is not separable by force
    # alone (the twist test switched off: its bar raised out of reach)
    no_twist = SupervisorParams(contact_lever_frac=1e6)
    blind = run_cell("x500-3kg", 8.0, 2.0, 40.0, seed=5, pushes=True, supervisor=no_twist)
    assert blind.pushes_total == 2 and blind.pushes_detected == 0
    # WHEN the supervisor also sizes the yaw torque residual (the default)
    pushed = run_cell("x500-3kg", 8.0, 2.0, 40.0, seed=5, pushes=True)
    # THEN both pushes are contacts within 0.5 s, and nothing else is
    assert pushed.pushes_detected == 2 and pushed.false_contacts == 0 and pushed.collisions == 0
    assert max(pushed.delays_s) < 0.5


@pytest.mark.skipif(os.environ.get("COMPANION_SOAK", "") in ("", "0"), reason="soak: COMPANION_SOAK=1")
@pytest.mark.parametrize("vehicle", ["paper-quad", "hummingbird", "hexa-x"])
def test_ten_minutes_in_gusty_wind_without_contact(vehicle: str) -> None:
    r = run_cell(vehicle, 8.0, 2.0, 600.0, seed=1)
    assert r.collisions == 0 and r.contacts == 0
