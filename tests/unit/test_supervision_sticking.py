"""Issue 13 (impacts): the sticking reading of the normal, the pre-impact state, grazing isolation, the truth's
centre of pressure."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.frames import euler_to_quat, quat_to_rot
from companion.core.supervision.friction_normal import FrictionRegime, collision_matrix_ned, estimate_normal
from companion.core.supervision.impact import fitted_body_rate
from companion.core.supervision.isolation import isolate
from companion.core.supervision.supervisor import Supervisor
from companion.evaluate.sweep_impacts import centre_of_pressure_b
from sim.truth import TRUTH_COLUMNS

IDENTITY = (1.0, 0.0, 0.0, 0.0)
POINT_MASS_INV_I = np.eye(3) / 1e9  # no rotation: K = I/m


def _deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, float(a @ b) / float(np.linalg.norm(a) * np.linalg.norm(b))))))


def _impact(n: np.ndarray, v: np.ndarray, m: float, e: float, sticking: bool) -> np.ndarray:
    """Impulse of a point-mass impact on the plane of normal ``n``: sticking (the tangential motion stopped)
    or frictionless (kept)."""
    vn = float(v @ n)
    v_after = -e * vn * n + (0.0 if sticking else 1.0) * (v - vn * n)
    return m * (v_after - v)


def test_a_sticking_impact_gives_the_normal_a_frictionless_one_the_impulse() -> None:
    m, e = 0.5, 0.8
    n = np.array([-1.0, 0.0, 0.0])
    v = 0.6 * np.array([math.cos(math.radians(25.0)), math.sin(math.radians(25.0)), 0.0])
    # GIVEN a sticking impact 25 deg off the normal: the impulse is tilted by the friction that stopped the slip
    J = _impact(n, v, m, e, sticking=True)
    assert _deg(J, n) > 10.0
    ne = estimate_normal(tuple(J), (0.0, 0.0, 0.0), IDENTITY, tuple(v), (0.0, 0.0, 0.0), m, POINT_MASS_INV_I, 0.6)
    # THEN the normal is the contact point's departure direction, and the stated bound covers it
    assert ne.regime is FrictionRegime.STICKING
    assert _deg(np.asarray(ne.normal_ned), n) < 1e-6
    assert ne.friction_angle_deg == pytest.approx(_deg(J, n), abs=1e-6)
    assert ne.uncertainty_deg >= 1.0
    # GIVEN the same approach on a frictionless plane: the point keeps its tangential speed, so the departure
    # would read as a restitution above 1 on a plane tilted toward it: the impulse direction stays
    J0 = _impact(n, v, m, e, sticking=False)
    ne0 = estimate_normal(tuple(J0), (0.0, 0.0, 0.0), IDENTITY, tuple(v), (0.0, 0.0, 0.0), m, POINT_MASS_INV_I, 0.6)
    assert ne0.regime is FrictionRegime.BOUNDED
    assert _deg(np.asarray(ne0.normal_ned), n) < 1e-6
    # a plastic impact (no rebound) says nothing by its departure
    Jp = _impact(n, v, m, 0.0, sticking=True)
    nep = estimate_normal(tuple(Jp), (0.0, 0.0, 0.0), IDENTITY, tuple(v), (0.0, 0.0, 0.0), m, POINT_MASS_INV_I, 0.6)
    assert nep.regime is FrictionRegime.BOUNDED
    assert _deg(np.asarray(nep.normal_ned), n) <= nep.uncertainty_deg


def test_the_fitted_body_rate_and_its_noise() -> None:
    # GIVEN attitudes turning at a constant rate (yaw then about a tilted axis), 4 ms apart
    w = np.array([0.3, -0.2, 0.5])
    dt = 0.004
    samples = []
    for k in range(13):
        a = w * k * dt
        ang = float(np.linalg.norm(a))
        ax = a / ang if ang > 0 else np.array([1.0, 0.0, 0.0])
        samples.append((k * dt, (math.cos(ang / 2), *(math.sin(ang / 2) * ax))))
    # THEN the fit returns the rate
    np.testing.assert_allclose(fitted_body_rate(samples), w, atol=1e-4)
    # AND with 0.05 deg of white attitude noise it is ~10x closer than the last two samples' difference
    rng = np.random.default_rng(1)
    fit_err, pair_err = [], []
    for _ in range(200):
        noisy = []
        for t, q in samples:
            dq = euler_to_quat(*(rng.normal(0.0, math.radians(0.05), 3)))
            qa = np.asarray(q)
            qb = np.asarray(dq)
            w0, x0, y0, z0 = qa
            w1, x1, y1, z1 = qb
            noisy.append((t, (w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1, w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
                              w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1, w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1)))
        fit_err.append(float(np.linalg.norm(np.asarray(fitted_body_rate(noisy)) - w)))
        pair_err.append(float(np.linalg.norm(np.asarray(fitted_body_rate(noisy[-2:])) - w)))
    assert np.median(fit_err) < 0.15 * np.median(pair_err)
    with pytest.raises(ValueError, match="distinct"):
        fitted_body_rate([(0.0, IDENTITY), (0.0, IDENTITY)])


def test_the_state_after_an_impact_is_its_momentum_jump() -> None:
    tracker = Supervisor(load_vehicle("paper-quad")).impacts
    # GIVEN velocities at 50 Hz (about 1 m/s north) and level attitudes at 250 Hz before t = 0.1 s
    for k in range(25):
        t = 0.004 * (k + 1)
        tv = 0.02 * math.floor(t / 0.02 + 1e-9)
        v = (1.0 + 0.02 * math.sin(17.0 * tv), 0.0, 0.0)
        tracker.note(t, IDENTITY, v, tv)
    vel, omega = tracker._pre_impact_state(0.1)
    assert vel is not None and omega is not None
    assert vel[0] == pytest.approx(1.0, abs=0.02) and np.allclose(omega, 0.0, atol=1e-9)
    # GIVEN an impact just measured (its pulse ended at 0.101 s) with no sample since: its momentum jump
    tracker._after = (0.101, (-0.5, 0.0, 0.0), (0.0, 0.0, 2.0))
    vel, omega = tracker._pre_impact_state(0.102)
    assert vel == (-0.5, 0.0, 0.0) and omega == (0.0, 0.0, 2.0)
    # GIVEN velocities measured after it, the vehicle accelerating at 5 m/s^2: the line through the state and them
    tracker.note(0.104, IDENTITY, (-0.5 + 5.0 * 0.019, 0.0, 0.0), 0.12)
    tracker.note(0.124, IDENTITY, (-0.5 + 5.0 * 0.039, 0.0, 0.0), 0.14)
    vel, _ = tracker._pre_impact_state(0.15)
    assert vel is not None and vel[0] == pytest.approx(-0.5 + 5.0 * 0.049, abs=1e-6)


def test_a_rim_hit_grazing_the_flat_top_is_located_at_the_rim() -> None:
    # GIVEN the heavy quad hit sideways at a propeller-rim point of its flat top (z = -0.03), the torque putting
    # the line of action 1 mm above the point (it crosses the top face's plane 17 cm further in)
    veh = load_vehicle("x500-3kg")
    r = np.array([0.26658, 0.26658, -0.03])
    f = np.array([-1.755, -1.265, 0.013])
    m = np.cross(r + np.array([0.0, 0.0, -0.001]), f)
    # WHEN the line of action (it runs along the top face's plane) is intersected with the hull
    iso = isolate(f, m, veh.hull)
    # THEN the entry is through the faces the force loads, at the rim point, not centimetres along the top
    assert iso is not None
    assert float(np.linalg.norm(np.asarray(iso.contact_point_b) - r)) < 0.005
    # a line 1 cm above the point (a tumbling vehicle's noisier torque): still located at the rim, on the hull
    iso_far = isolate(f, np.cross(r + np.array([0.0, 0.0, -0.01]), f), veh.hull)
    assert iso_far is not None and veh.hull.contains(np.asarray(iso_far.contact_point_b))
    assert float(np.linalg.norm(np.asarray(iso_far.contact_point_b) - r)) < 0.02
    # a ceiling push on the top face itself is still entered through the top
    fc = np.array([0.0, 0.0, 3.0])
    iso_c = isolate(fc, np.cross(np.array([0.1, 0.05, -0.03]), fc), veh.hull)
    assert iso_c is not None
    np.testing.assert_allclose(iso_c.contact_point_b, (0.1, 0.05, -0.03), atol=1e-9)


def test_the_truths_centre_of_pressure_of_two_points() -> None:
    # GIVEN the truth's rows during a contact of two top points at once (0.3, +-0.18, -0.03), 2 N and 1 N
    c = {k: i for i, k in enumerate(TRUTH_COLUMNS)}
    rows = np.zeros((6, len(TRUTH_COLUMNS)))
    rows[:, c["t_s"]] = 0.001 * np.arange(1, 7)
    rows[:, c["q_w"]] = 1.0
    p1, p2 = np.array([0.3, 0.18, -0.03]), np.array([0.3, -0.18, -0.03])
    f1, f2 = np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 1.0])
    rows[:, c["force_ext_ned_x"]:c["force_ext_ned_x"] + 3] = f1 + f2
    rows[:, c["torque_ext_b_x"]:c["torque_ext_b_x"] + 3] = np.cross(p1, f1) + np.cross(p2, f2)
    # WHEN its centre of pressure on the surface through the first point is found
    cop = centre_of_pressure_b(rows, 0.002, 0.002, p1, np.array([0.0, 0.0, 1.0]))
    # THEN it is the force-weighted mean of the two points
    assert cop is not None
    np.testing.assert_allclose(cop, (2 * p1 + p2) / 3, atol=1e-12)


def test_a_straight_frictionless_tip_hit_that_turns_the_body_keeps_the_impulse() -> None:
    # GIVEN the paper quad, pitched 0.3 deg, flying straight into a frictionless wall with its front tip: the
    # impulse along the approach turns the body, so the tip leaves with a vertical speed (the Fig. 7 case)
    veh = load_vehicle("paper-quad")
    q = tuple(float(x) for x in euler_to_quat(0.0, math.radians(-0.3), 0.0))
    R = quat_to_rot(np.asarray(q))
    rb = np.array([0.27, 0.0, 0.0])
    inv_i = np.linalg.inv(veh.inertia_kg_m2)
    K = collision_matrix_ned(R @ rb, veh.mass_kg, R @ inv_i @ R.T)
    n = np.array([-1.0, 0.0, 0.0])
    v = np.array([1.0, 0.0, 0.0])
    e = 0.9
    J = (1.0 + e) * float(-(v @ n)) / float(n @ K @ n) * n
    dep = v + K @ J
    assert 0.05 < abs(dep[2]) < 0.9 * math.tan(math.radians(31.0))  # the tip leaves sideways, within the cone
    ne = estimate_normal(tuple(J), tuple(rb), q, tuple(v), (0.0, 0.0, 0.0), veh.mass_kg, inv_i, 0.6)
    # THEN the impulse direction is the normal (a sticking reading would tilt it by the departure's angle)
    assert ne.regime is FrictionRegime.BOUNDED
    assert _deg(np.asarray(ne.normal_ned), n) < 1e-6
