"""Properties of the rotation and quaternion maths in companion/core/frames.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.frames import (
    cross_f,
    euler_to_quat,
    mat_t_vec_f,
    mat_vec_f,
    norm_f,
    quat_mul,
    quat_norm_f,
    quat_normalize,
    quat_to_euler,
    quat_to_rot,
    quat_to_rot_batch,
    rot_f,
    rot_to_quat,
    skew,
    tilt_rad,
    vee,
)

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite)


@st.composite
def unit_quats(draw: st.DrawFn) -> np.ndarray:
    q = np.array([draw(st.floats(-1.0, 1.0)) for _ in range(4)])
    n = np.linalg.norm(q)
    if n < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
        n = 1.0
    return q / n


angles = st.floats(min_value=-math.pi, max_value=math.pi)
pitches = st.floats(min_value=-math.radians(85.0), max_value=math.radians(85.0))  # away from gimbal lock

SETTINGS = settings(max_examples=150, deadline=None)


@SETTINGS
@given(unit_quats())
def test_rotation_is_orthonormal_with_unit_determinant(q: np.ndarray) -> None:
    R = quat_to_rot(q)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


@SETTINGS
@given(unit_quats())
def test_quat_rot_round_trip_up_to_sign(q: np.ndarray) -> None:
    q2 = rot_to_quat(quat_to_rot(q))
    assert q2[0] >= 0.0
    # q and -q are the same rotation
    assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-9
    np.testing.assert_allclose(quat_to_rot(q2), quat_to_rot(q), atol=1e-12)


@SETTINGS
@given(unit_quats(), unit_quats())
def test_quat_mul_composes_like_the_matrix_product(p: np.ndarray, q: np.ndarray) -> None:
    np.testing.assert_allclose(quat_to_rot(quat_mul(p, q)), quat_to_rot(p) @ quat_to_rot(q), atol=1e-12)
    assert np.linalg.norm(quat_mul(p, q)) == pytest.approx(1.0, abs=1e-12)


@SETTINGS
@given(unit_quats())
def test_conjugate_is_the_inverse(q: np.ndarray) -> None:
    conj = q * np.array([1.0, -1.0, -1.0, -1.0])
    np.testing.assert_allclose(quat_mul(q, conj), [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(quat_to_rot(conj), quat_to_rot(q).T, atol=1e-12)


@SETTINGS
@given(angles, pitches, angles)
def test_euler_round_trip_away_from_gimbal_lock(roll: float, pitch: float, yaw: float) -> None:
    q = euler_to_quat(roll, pitch, yaw)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    r2, p2, y2 = quat_to_euler(q)
    np.testing.assert_allclose(quat_to_rot(euler_to_quat(r2, p2, y2)), quat_to_rot(q), atol=1e-9)
    assert p2 == pytest.approx(pitch, abs=1e-9)
    # ZYX convention: R = Rz(yaw) Ry(pitch) Rx(roll), body-to-NED
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    np.testing.assert_allclose(quat_to_rot(q), Rz @ Ry @ Rx, atol=1e-12)
    assert tilt_rad(q) == pytest.approx(math.acos(max(-1.0, min(1.0, cp * cr))), abs=1e-7)


@SETTINGS
@given(unit_quats(), vec3, vec3)
def test_plain_float_helpers_match_numpy(
    q: np.ndarray, a: tuple[float, float, float], b: tuple[float, float, float]
) -> None:
    qt = tuple(float(x) for x in q)
    R = quat_to_rot(q)
    np.testing.assert_allclose(np.array(rot_f(qt)).reshape(3, 3), R, atol=1e-15)  # type: ignore[arg-type]
    Rf = rot_f(qt)  # type: ignore[arg-type]
    np.testing.assert_allclose(mat_vec_f(Rf, a), R @ np.array(a), atol=1e-9)
    np.testing.assert_allclose(mat_t_vec_f(Rf, a), R.T @ np.array(a), atol=1e-9)
    np.testing.assert_allclose(cross_f(a, b), np.cross(a, b), atol=1e-6)
    assert norm_f(a) == pytest.approx(float(np.linalg.norm(a)), abs=1e-9)
    assert quat_norm_f(qt) == pytest.approx(1.0, abs=1e-12)  # type: ignore[arg-type]
    np.testing.assert_allclose(skew(a) @ np.array(b), np.cross(a, b), atol=1e-6)
    np.testing.assert_allclose(vee(skew(a)), a, atol=0)
    # rotation preserves lengths and cross products
    np.testing.assert_allclose(np.cross(R @ np.array(a), R @ np.array(b)), R @ np.cross(a, b), atol=1e-6)


@SETTINGS
@given(st.lists(unit_quats(), min_size=1, max_size=8))
def test_batch_rotation_matches_single(qs: list[np.ndarray]) -> None:
    Q = np.array(qs)
    np.testing.assert_allclose(quat_to_rot_batch(Q), np.array([quat_to_rot(q) for q in qs]), atol=0)


@SETTINGS
@given(st.tuples(*[st.floats(-10.0, 10.0) for _ in range(4)]).filter(lambda q: sum(x * x for x in q) > 1e-6))
def test_normalize_gives_unit_norm_same_rotation(q: tuple[float, float, float, float]) -> None:
    qn = quat_normalize(q)
    assert np.linalg.norm(qn) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(qn * np.linalg.norm(q), q, atol=1e-9)
