"""Frames, rotations and quaternions in the project's one convention.

Inertial frame NED, body frame FRD. ``R_ned_b`` maps body vectors to NED
(``v_ned = R_ned_b @ v_b``); quaternions are ``(w, x, y, z)`` of that same
body-to-NED rotation, as MAVLink's ATTITUDE_QUATERNION and ATTITUDE_TARGET carry
them (docs/THEORY.md, "Frames, symbols, units").

Two flavours of every helper: numpy arrays (batch work, tests) and plain-float
tuples (the per-sample path, where a numpy 3-vector costs ~25x more than the
arithmetic itself).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Mat3 = tuple[float, float, float, float, float, float, float, float, float]  # row-major

G_M_S2 = 9.80665  # standard gravity, m/s^2 (along +z, down, in NED)
E3: Vec3 = (0.0, 0.0, 1.0)

# ----------------------------------------------------------------- numpy forms


def skew(w: npt.ArrayLike) -> FloatArray:
    """``[w]x`` so that ``skew(w) @ v == cross(w, v)``."""
    x, y, z = np.asarray(w, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(m: npt.ArrayLike) -> FloatArray:
    """Inverse of :func:`skew` for a skew-symmetric matrix."""
    a = np.asarray(m, dtype=float)
    return np.array([a[2, 1], a[0, 2], a[1, 0]])


def quat_normalize(q: npt.ArrayLike) -> FloatArray:
    a = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(a))
    if not math.isfinite(n) or n == 0.0:
        raise ValueError("quaternion has zero or non-finite norm")
    return a / n


def quat_to_rot(q: npt.ArrayLike) -> FloatArray:
    """Rotation matrix ``R_ned_b`` of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = np.asarray(q, dtype=float)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: npt.ArrayLike) -> FloatArray:
    """Unit quaternion ``(w, x, y, z)``, ``w >= 0``, of a rotation matrix (Shepperd's method)."""
    m = np.asarray(R, dtype=float).reshape(9)
    return np.array(rot_to_quat_f(tuple(float(x) for x in m)))  # type: ignore[arg-type]


def rot_to_quat_f(m: Mat3) -> Quat:
    """:func:`rot_to_quat` in plain floats, ``m`` row-major (the per-tick control path)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[0] < 0.0:
        n = -n
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_mul(p: npt.ArrayLike, q: npt.ArrayLike) -> FloatArray:
    """Hamilton product ``p ⊗ q`` (rotation q first, then p)."""
    pw, px, py, pz = np.asarray(p, dtype=float)
    qw, qx, qy, qz = np.asarray(q, dtype=float)
    return np.array(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Quaternion of ZYX (yaw, pitch, roll) Euler angles, the aerospace convention MAVLink uses."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler(q: npt.ArrayLike) -> FloatArray:
    """ZYX Euler angles ``(roll, pitch, yaw)`` in radians of a unit quaternion."""
    w, x, y, z = np.asarray(q, dtype=float)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def tilt_rad(q: npt.ArrayLike) -> float:
    """Angle between body z and NED z (0 when level)."""
    w, x, y, z = np.asarray(q, dtype=float)
    c = 1 - 2 * (x * x + y * y)  # R[2, 2]
    return math.acos(max(-1.0, min(1.0, c)))


def quat_to_rot_batch(q: npt.ArrayLike) -> FloatArray:
    """``(N, 3, 3)`` rotation matrices of ``(N, 4)`` quaternions."""
    a = np.asarray(q, dtype=float)
    w, x, y, z = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    R = np.empty((a.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


# ------------------------------------------------------------ plain-float forms


def rot_f(q: Quat) -> Mat3:
    """Row-major ``R_ned_b`` of a unit quaternion, as a 9-tuple of floats."""
    w, x, y, z = q
    return (
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    )


def mat_vec_f(R: Mat3, v: Vec3) -> Vec3:
    """``R @ v``."""
    return (
        R[0] * v[0] + R[1] * v[1] + R[2] * v[2],
        R[3] * v[0] + R[4] * v[1] + R[5] * v[2],
        R[6] * v[0] + R[7] * v[1] + R[8] * v[2],
    )


def mat_t_vec_f(R: Mat3, v: Vec3) -> Vec3:
    """``R.T @ v``."""
    return (
        R[0] * v[0] + R[3] * v[1] + R[6] * v[2],
        R[1] * v[0] + R[4] * v[1] + R[7] * v[2],
        R[2] * v[0] + R[5] * v[1] + R[8] * v[2],
    )


def cross_f(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def norm_f(a: Vec3) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def quat_norm_f(q: Quat) -> float:
    return math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
