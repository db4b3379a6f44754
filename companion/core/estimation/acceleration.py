"""Acceleration-based wrench estimator, paper (10), in docs/THEORY.md's convention.

    tau_hat = M nu' + C(nu) nu + D(nu) nu + g_vec - J^T tau,   g_vec = [-m g e3; 0]

with only the accelerations ``nu' = [r''; w']`` low-passed (first order, exact
discretisation, gains ``K_I^f`` and ``K_I^m``), the other terms taken as they are:

    force_ned = m LPF(r'') - m g e3 - R (f_b + f_drag_b)     r'' = R a_b + g e3 (accelerometer)
    torque_b  = I LPF(w') + w x (I w) - m_b                  w' = (w_k - w_{k-1}) / dt (gyro)

Unlike the hybrid / momentum forms, the filter sees only the accelerations, so a
changing control wrench goes into the estimate unfiltered while the measured
response lags; the numerical ``w'`` amplifies gyro noise by ``1/dt``. Both are
what the paper compares against. ``f_b``, ``m_b`` and ``w x I w`` are the means
over the sample interval, consistent with the interval-mean accelerations.
"""

from __future__ import annotations

import math

from companion.core.estimation.enums import EstimatorKind
from companion.core.estimation.streaming import StepContext, StreamingEstimator
from companion.core.frames import G_M_S2, Vec3


class AccelerationEstimator(StreamingEstimator):
    """Paper (10): filtered accelerations, algebraic wrench."""

    kind = EstimatorKind.ACCELERATION

    def _core_reset(self) -> None:
        self._f = (0.0, 0.0, 0.0)
        self._tb = (0.0, 0.0, 0.0)
        self._acc: Vec3 = (0.0, 0.0, G_M_S2)  # LPF(r''), NED, m/s^2
        self._wd: Vec3 = (0.0, 0.0, 0.0)  # LPF(w'), body, rad/s^2
        self._c_prev: Vec3 = (0.0, 0.0, 0.0)

    def _cor(self, g: Vec3) -> Vec3:
        I = self._I
        gx, gy, gz = g
        px = I[0] * gx + I[1] * gy + I[2] * gz
        py = I[3] * gx + I[4] * gy + I[5] * gz
        pz = I[6] * gx + I[7] * gy + I[8] * gz
        return (gy * pz - gz * py, gz * px - gx * pz, gx * py - gy * px)

    def _core_start(self, c: StepContext) -> None:
        R, g, now, drag_b = c.R, c.gyro_b, c.wrench_b, c.drag_b
        # Start the filter where the force estimate is zero, like the other kinds' residuals.
        m = self._m
        bx, by, bz = now[0], now[1], now[2]
        if drag_b is not None:
            bx += drag_b[0]
            by += drag_b[1]
            bz += drag_b[2]
        self._acc = (
            (R[0] * bx + R[1] * by + R[2] * bz) / m,
            (R[3] * bx + R[4] * by + R[5] * bz) / m,
            (R[6] * bx + R[7] * by + R[8] * bz) / m + G_M_S2,
        )
        self._wd = (0.0, 0.0, 0.0)
        self._c_prev = self._cor(g)
        self._f = (0.0, 0.0, 0.0)
        self._tb = (0.0, 0.0, 0.0)

    def _core_update(self, c: StepContext) -> None:
        dt, R, a, g, g_prev, avg, drag_b = c.dt_s, c.R, c.accel_b, c.gyro_b, c.gyro_prev_b, c.wrench_b, c.drag_b
        m = self._m
        ax, ay, az = a
        rx = R[0] * ax + R[1] * ay + R[2] * az
        ry = R[3] * ax + R[4] * ay + R[5] * az
        rz = R[6] * ax + R[7] * ay + R[8] * az + G_M_S2
        al = -math.expm1(-self._kf * dt)
        sx, sy, sz = self._acc
        sx += al * (rx - sx)
        sy += al * (ry - sy)
        sz += al * (rz - sz)
        self._acc = (sx, sy, sz)
        bx, by, bz = avg[0], avg[1], avg[2]
        if drag_b is not None:
            bx += drag_b[0]
            by += drag_b[1]
            bz += drag_b[2]
        self._f = (
            m * sx - (R[0] * bx + R[1] * by + R[2] * bz),
            m * sy - (R[3] * bx + R[4] * by + R[5] * bz),
            m * (sz - G_M_S2) - (R[6] * bx + R[7] * by + R[8] * bz),
        )
        inv = 1.0 / dt
        al = -math.expm1(-self._km * dt)
        wx, wy, wz = self._wd
        wx += al * ((g[0] - g_prev[0]) * inv - wx)
        wy += al * ((g[1] - g_prev[1]) * inv - wy)
        wz += al * ((g[2] - g_prev[2]) * inv - wz)
        self._wd = (wx, wy, wz)
        I = self._I
        cx, cy, cz = self._cor(g)
        cpx, cpy, cpz = self._c_prev
        self._c_prev = (cx, cy, cz)
        self._tb = (
            I[0] * wx + I[1] * wy + I[2] * wz + 0.5 * (cx + cpx) - avg[3],
            I[3] * wx + I[4] * wy + I[5] * wz + 0.5 * (cy + cpy) - avg[4],
            I[6] * wx + I[7] * wy + I[8] * wz + 0.5 * (cz + cpz) - avg[5],
        )
