"""Quaternion and rotation helpers of the compiled kernel (plain loops, no BLAS), and a fused multiply-add."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from numba import njit, types
from numba.extending import intrinsic, overload, register_jitable


def fma(a: float, b: float, c: float) -> float:
    """``a * b + c`` rounded once (IEEE fused multiply-add), whatever the CPU: exact rational arithmetic in
    Python (``math.fma`` arrived in Python 3.13), LLVM's ``llvm.fma`` compiled."""
    return float(Fraction(a) * Fraction(b) + Fraction(c))


@intrinsic
def _llvm_fma(typingctx, a, b, c):  # type: ignore[no-untyped-def]
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.fma(*args)

    return sig, codegen


@overload(fma)
def _fma_compiled(a, b, c):  # type: ignore[no-untyped-def]
    return lambda a, b, c: _llvm_fma(float(a), float(b), float(c))


@register_jitable
def sum_squares4(r: np.ndarray) -> float:
    """``r . r`` for four entries, accumulated with fused multiply-adds in order: the sum OpenBLAS's ``ddot``
    (numpy's and scipy's) forms for so short a vector on an FMA-capable x86-64, as the estimate's
    normalisation always used; here without a BLAS call, so the kernel needs no BLAS (numba then starts
    without scipy.linalg, see ``sim.kernel``) and the sum is the same on every CPU."""
    return fma(r[3], r[3], fma(r[2], r[2], fma(r[1], r[1], r[0] * r[0])))


@njit(cache=True, inline="always")
def mat3_vec_into(M: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    """``out = M v`` for a 3x3 matrix (``out`` must not be ``v``), without allocating."""
    for i in range(3):
        out[i] = M[i, 0] * v[0] + M[i, 1] * v[1] + M[i, 2] * v[2]


@njit(cache=True, inline="always")
def quat_to_rot(q: np.ndarray, R: np.ndarray) -> None:
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)


@njit(cache=True)
def rot_to_quat(m: np.ndarray, q: np.ndarray) -> None:
    """Shepperd's method, w >= 0."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q[0], q[1], q[2], q[3] = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        q[0], q[1], q[2], q[3] = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        q[0], q[1], q[2], q[3] = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        q[0], q[1], q[2], q[3] = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sg = 1.0 if q[0] >= 0.0 else -1.0
    for i in range(4):
        q[i] = sg * q[i] / n


@njit(cache=True, inline="always")
def quat_integrate(q: np.ndarray, w: np.ndarray, dt: float) -> None:
    """q <- q ⊗ exp(w dt / 2): exact for constant body rates over dt."""
    ang = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]) * dt
    if ang < 1e-12:
        return
    s = math.sin(ang / 2) / (ang / dt)
    c = math.cos(ang / 2)
    dw, dx, dy, dz = c, w[0] * s, w[1] * s, w[2] * s
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    q[0] = qw * dw - qx * dx - qy * dy - qz * dz
    q[1] = qw * dx + qx * dw + qy * dz - qz * dy
    q[2] = qw * dy - qx * dz + qy * dw + qz * dx
    q[3] = qw * dz + qx * dy - qy * dx + qz * dw
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for i in range(4):
        q[i] /= n


@njit(cache=True)
def noisy_quat(q: np.ndarray, e: np.ndarray, out: np.ndarray) -> None:
    """out = q ⊗ [1, e/2], normalised: a small body-frame rotation of angle |e|."""
    hx, hy, hz = 0.5 * e[0], 0.5 * e[1], 0.5 * e[2]
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0] = w - x * hx - y * hy - z * hz
    out[1] = x + w * hx + y * hz - z * hy
    out[2] = y + w * hy - x * hz + z * hx
    out[3] = z + w * hz + x * hy - y * hx
    n = math.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2 + out[3] ** 2)
    for i in range(4):
        out[i] /= n
