"""The paper's hybrid wrench estimator, (11)-(13), in docs/THEORY.md's convention.

Force (11), acceleration-based, then a first-order low-pass with ``K_I^f``:

    f_raw = m R a_b - R f_b  [ - R f_drag_b ]      (= m (r'' - g e3) - R f_b - f_drag)
    d/dt f_hat = K_f (f_raw - f_hat)

``a_b`` is the specific force at the centre of mass (lever arm removed by the
front end), averaged over the sample interval as a delta-velocity IMU reports
it, and ``f_b = [0, 0, -T]`` the control force averaged over the same interval.

Torque (12)-(13), momentum observer in body axes (``p = I w``):

    m_hat_b = K_m [ p(t) - p(0) - int_0^t ( m_b - w x (I w) + m_hat_b ) ds ],   m_hat_ned = R m_hat_b

so that ``d/dt m_hat_b = K_m (m_e_b - m_hat_b)``.

Exact discretisation. Over one sample interval ``(t_{k-1}, t_k]`` the rigid
body gives ``p_k - p_{k-1} = int (m_b - w x I w) ds + int m_e ds``, so the mean
external torque over the interval is known exactly from the measurements:

    m_bar_k = (p_k - p_{k-1}) / dt - mean(m_b) + mean(w x I w)

(mean control torque from the input model's exact ZOH / motor-lag integral;
``w x I w`` by the trapezoid rule). For a true torque that is constant over the
interval, ``m_e = m_bar_k``, and the residual ODE ``x' = K (m_e - x)`` has the
exact solution ``x_k = x_{k-1} + (1 - e^{-K dt}) (m_bar_k - x_{k-1})``. Forward
Euler on the integral form of (12) gives the same update with ``K dt`` in place
of ``1 - e^{-K dt}``, which is why it is unstable for ``K dt > 2``; the exact
form is a convex combination for every ``dt``.
"""

from __future__ import annotations

import math

from companion.core.estimation.enums import EstimatorKind
from companion.core.estimation.inputs import Wrench6
from companion.core.estimation.streaming import StepContext, StreamingEstimator
from companion.core.frames import Vec3


class HybridEstimator(StreamingEstimator):
    """Paper (11)-(13): acceleration-based force, momentum-observer torque. Streaming; see batch.py."""

    kind = EstimatorKind.HYBRID

    def _core_reset(self) -> None:
        self._f = (0.0, 0.0, 0.0)
        self._tb = (0.0, 0.0, 0.0)
        self._p_prev: Vec3 = (0.0, 0.0, 0.0)  # I w at the previous step
        self._c_prev: Vec3 = (0.0, 0.0, 0.0)  # w x I w at the previous step
        self._al_dt = math.nan  # the sample period self._al_fm was computed for
        self._al_fm = (0.0, 0.0)

    def _momentum_start(self, g: Vec3) -> None:
        I = self._I
        gx, gy, gz = g
        px = I[0] * gx + I[1] * gy + I[2] * gz
        py = I[3] * gx + I[4] * gy + I[5] * gz
        pz = I[6] * gx + I[7] * gy + I[8] * gz
        self._p_prev = (px, py, pz)
        self._c_prev = (gy * pz - gz * py, gz * px - gx * pz, gx * py - gy * px)
        self._tb = (0.0, 0.0, 0.0)

    def _core_start(self, c: StepContext) -> None:
        g = c.gyro_b
        self._f = (0.0, 0.0, 0.0)  # both residuals start at zero, as the integral of (12) does
        self._momentum_start(g)

    def _momentum_update(self, dt: float, g: Vec3, avg: Wrench6) -> None:
        """Body-axes momentum residual (12), exact for a piecewise-constant external torque."""
        I = self._I
        gx, gy, gz = g
        px = I[0] * gx + I[1] * gy + I[2] * gz
        py = I[3] * gx + I[4] * gy + I[5] * gz
        pz = I[6] * gx + I[7] * gy + I[8] * gz
        cx = gy * pz - gz * py  # w x (I w)
        cy = gz * px - gx * pz
        cz = gx * py - gy * px
        ppx, ppy, ppz = self._p_prev
        cpx, cpy, cpz = self._c_prev
        inv = 1.0 / dt
        # mean external torque over the interval: dp/dt - mean(m_b) + mean(w x I w)
        ex = (px - ppx) * inv - avg[3] + 0.5 * (cx + cpx)
        ey = (py - ppy) * inv - avg[4] + 0.5 * (cy + cpy)
        ez = (pz - ppz) * inv - avg[5] + 0.5 * (cz + cpz)
        al = -math.expm1(-self._km * dt)
        tx, ty, tz = self._tb
        self._tb = (tx + al * (ex - tx), ty + al * (ey - ty), tz + al * (ez - tz))
        self._p_prev = (px, py, pz)
        self._c_prev = (cx, cy, cz)

    def _core_update(self, c: StepContext) -> None:
        dt, R, a, g, avg, drag_b = c.dt_s, c.R, c.accel_b, c.gyro_b, c.wrench_b, c.drag_b
        m = self._m
        # (11) in body axes first: R^T f_e = m a_b - f_b - f_drag_b; one rotation to NED.
        bx = m * a[0] - avg[0]
        by = m * a[1] - avg[1]
        bz = m * a[2] - avg[2]
        if drag_b is not None:
            bx -= drag_b[0]
            by -= drag_b[1]
            bz -= drag_b[2]
        rx = R[0] * bx + R[1] * by + R[2] * bz
        ry = R[3] * bx + R[4] * by + R[5] * bz
        rz = R[6] * bx + R[7] * by + R[8] * bz
        if dt != self._al_dt:  # 1 - e^{-K dt} of force and torque for this sample period (usually the last one's)
            self._al_dt = dt
            self._al_fm = (-math.expm1(-self._kf * dt), -math.expm1(-self._km * dt))
        al, al_m = self._al_fm
        fx, fy, fz = self._f
        self._f = (fx + al * (rx - fx), fy + al * (ry - fy), fz + al * (rz - fz))
        # (12): _momentum_update inlined (the hot path); test_estimation_* checks they agree.
        I = self._I
        gx, gy, gz = g
        px = I[0] * gx + I[1] * gy + I[2] * gz
        py = I[3] * gx + I[4] * gy + I[5] * gz
        pz = I[6] * gx + I[7] * gy + I[8] * gz
        cx = gy * pz - gz * py
        cy = gz * px - gx * pz
        cz = gx * py - gy * px
        ppx, ppy, ppz = self._p_prev
        cpx, cpy, cpz = self._c_prev
        inv = 1.0 / dt
        ex = (px - ppx) * inv - avg[3] + 0.5 * (cx + cpx)
        ey = (py - ppy) * inv - avg[4] + 0.5 * (cy + cpy)
        ez = (pz - ppz) * inv - avg[5] + 0.5 * (cz + cpz)
        tx, ty, tz = self._tb
        self._tb = (tx + al_m * (ex - tx), ty + al_m * (ey - ty), tz + al_m * (ez - tz))
        self._p_prev = (px, py, pz)
        self._c_prev = (cx, cy, cz)
