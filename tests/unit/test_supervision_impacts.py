"""Issue 13 (impacts): honest normals under friction, every impact its own event, the plane from touch points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.supervision.contact_map import ContactMap
from companion.core.supervision.detection import FRESH_IMPACT_RATIO, CollisionDetector
from companion.core.supervision.friction_normal import FrictionRegime, estimate_normal
from companion.evaluate.sweep_impacts import run_impacts


def _deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, float(a @ b) / float(np.linalg.norm(a) * np.linalg.norm(b))))))


def test_a_sliding_point_impact_is_covered_by_the_stated_cone() -> None:
    # GIVEN a point mass (contact at the centre: K = I/m) hitting a wall 50 deg off its normal, sliding with mu 0.5
    m, e, mu = 0.5, 0.7, 0.5
    n_true = np.array([-1.0, 0.0, 0.0])
    v = 1.0 * np.array([math.cos(math.radians(50.0)), math.sin(math.radians(50.0)), 0.0])
    u = -float(v @ n_true)
    jn = m * (1.0 + e) * u
    t_hat = (v - float(v @ n_true) * n_true) / np.linalg.norm(v - float(v @ n_true) * n_true)
    J = jn * n_true - mu * jn * t_hat  # friction against the slip, sliding throughout
    inv_i = np.eye(3) / 1e9  # no rotation
    ne = estimate_normal(tuple(J), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), tuple(v), (0.0, 0.0, 0.0), m, inv_i, 0.6)
    err = _deg(np.asarray(ne.normal_ned), n_true)
    # THEN the impulse is atan(mu) off and the stated uncertainty (at most the cone and the noise floor) covers it
    assert err == pytest.approx(math.degrees(math.atan(mu)), abs=0.01)
    assert ne.regime is FrictionRegime.BOUNDED
    assert err <= ne.uncertainty_deg <= math.degrees(math.atan(0.6)) + 1.0 + 1e-9
    # without a velocity: the whole cone; with friction_max 0: the impulse and the noise floor only
    cone = estimate_normal(tuple(J), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), None, None, m, inv_i, 0.6)
    assert cone.regime is FrictionRegime.UNKNOWN and cone.uncertainty_deg >= math.degrees(math.atan(0.6))
    none = estimate_normal(tuple(J), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), tuple(v), None, m, inv_i, 0.0)
    assert none.regime is FrictionRegime.NONE and none.uncertainty_deg < 2.0
    with pytest.raises(ValueError, match="impulse"):
        estimate_normal((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), None, None, m, inv_i)
    with pytest.raises(ValueError, match="mu_max"):
        estimate_normal(tuple(J), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), tuple(v), None, m, inv_i, -0.1)
    with pytest.raises(ValueError, match="mass_kg"):
        estimate_normal(tuple(J), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), tuple(v), None, 0.0, inv_i)


def test_frictional_oblique_impact_in_the_simulator_is_covered() -> None:
    # GIVEN the paper quad flying 40 deg off the normal into a wall with mu 0.6 (it rebounds and hits again)
    scores = run_impacts("paper-quad", "wall", 40.0, 0.6, "ideal", 1000.0, 1, 1.0)
    assert len(scores) >= 2
    # THEN every impact is its own event, its stated uncertainty covers the true normal, the point is right
    assert all(s.detected for s in scores)
    assert all(s.covered for s in scores)
    assert max(s.normal_error_deg for s in scores) > 5.0  # friction does tilt the impulse
    assert all(s.point_error_m < 0.02 for s in scores)


def test_a_cartwheel_gives_one_event_per_impact_with_its_arm() -> None:
    # GIVEN the paper quad 60 deg off a frictionless wall at 2 m/s with a realistic IMU: after the first hit the
    # autopilot pushes on and the vehicle cartwheels along the wall, knocking it with one arm and then another
    scores = run_impacts("paper-quad", "wall", 60.0, 0.0, "icm42688", 250.0, 1, 1.0)
    burst = [s for s in scores if 0.7 < s.t_truth_s < 0.9]
    assert len(burst) >= 3
    assert burst[-1].t_truth_s - burst[0].t_truth_s < 0.07
    # THEN each impact is a collision event of its own, located at its arm tip within 2 cm
    assert all(s.detected for s in burst)
    assert all(s.point_error_m < 0.02 for s in burst)


def test_detector_finds_a_second_impact_before_it_rearms() -> None:
    d = CollisionDetector(rearm_s=0.05)
    assert d.update(0.000, 5.0, busy=False, fresh_ratio=40.0)
    assert not d.update(0.001, 8.0, busy=True, fresh_ratio=40.0)  # the first being measured
    assert not d.update(0.004, 3.0, busy=False, fresh_ratio=0.2)  # its band-passed tail: no new impact
    assert not d.update(0.005, 2.5, busy=False, fresh_ratio=FRESH_IMPACT_RATIO - 0.1)
    assert d.update(0.020, 2.0, busy=False, fresh_ratio=20.0)  # a fresh crossing: the next arm's impact
    assert not d.update(0.021, 2.0, busy=False, fresh_ratio=25.0)  # still the same one (no new crossing)


def test_repeated_touches_give_the_plane_whatever_the_friction() -> None:
    # GIVEN a wall x = 1 (normal -x) touched at three points, each collision's normal tilted ~20 deg by friction
    cm = ContactMap()
    n_true = np.array([-1.0, 0.0, 0.0])
    tilted = [(-0.94, 0.34, 0.0), (-0.94, -0.2, 0.27), (-0.94, 0.1, -0.33)]
    pts = [(1.0, 0.0, -1.0), (1.0, 0.6, -1.2), (1.0, -0.3, -0.7)]
    for k, (p, n) in enumerate(zip(pts, tilted, strict=True)):
        s = cm.add(float(k), p, n, "rigid", normal_uncertainty_deg=32.0)
    # THEN one surface, its normal from the points (not from the impulses)
    assert len(cm.surfaces) == 1 and s.hits == 3 and s.normal_source == "points"
    assert _deg(np.asarray(s.normal_ned), n_true) < 0.1
    first = _deg(np.asarray(tilted[0]), n_true)
    assert first > 15.0
    # two points only: the normal is perpendicular to the line between them
    cm2 = ContactMap()
    cm2.add(0.0, pts[0], tilted[0], normal_uncertainty_deg=32.0)
    s2 = cm2.add(1.0, (1.0, 0.6, -1.0), tilted[0], normal_uncertainty_deg=32.0)
    assert s2.normal_source == "line" and abs(s2.normal_ned[1]) < 1e-9


def test_a_standing_force_after_an_impact_does_not_hide_the_next_one() -> None:
    # GIVEN the 3 kg quad climbing into a ceiling 20 deg off, mu 0.6: after the first hit the force stands off the
    # frozen baseline (the drag of the climb is gone), so that pulse never falls below 5 % of its peak
    scores = run_impacts("x500-3kg", "ceiling", 20.0, 0.6, "icm42688", 250.0, 1, 1.0)
    assert len(scores) >= 3
    # THEN the next impact (0.33 m/s, 0.18 s later) still ends it and is its own event
    assert all(s.detected for s in scores)
    assert all(s.covered for s in scores)
