"""Full momentum observer, paper (7)-(9), with docs/THEORY.md's correction.

    p   = [m v ; I w]
    rho = K_I [ p - p(0) - int ( J^T tau - N + rho ) ds ]     (tau_e is NOT inside the integral)
    translational:  J^T tau - N = R f_b + m g e3 - D_f(v),   D_f(v) = R diag(d) R^T v
    rotational:     m_b - w x (I w)                           (the hybrid's torque observer)

so ``rho' = K_I (tau_e - rho)``: a first-order low-pass of the true wrench, the
force in NED and the torque in body axes.

The translational residual runs at the velocity stream's rate: between two
LocalPosition samples at ``t_a < t_b`` the known terms are integrated at the
IMU rate, and then

    f_bar = ( m (v_b - v_a) - int_{t_a}^{t_b} (R f_b + m g e3 + f_drag) ds ) / (t_b - t_a)
    rho   = rho + (1 - e^{-K (t_b - t_a)}) (f_bar - rho)

exact for an external force constant over the window (same derivation as the
hybrid's torque, see hybrid.py). The IMU steps do not fall on the velocity
timestamps; the part of the last IMU interval after ``t_b`` is carried into the
next window (using that interval's mean rate).
"""

from __future__ import annotations

import math

from companion.core.estimation.enums import EstimatorKind
from companion.core.estimation.hybrid import HybridEstimator
from companion.core.estimation.streaming import StepContext
from companion.core.frames import G_M_S2, Vec3


class MomentumEstimator(HybridEstimator):
    """Paper (7)-(9): momentum observer for force and torque; needs a fresh velocity every step."""

    kind = EstimatorKind.MOMENTUM
    needs_velocity = True

    def _core_reset(self) -> None:
        super()._core_reset()
        self._v_ref: Vec3 = (0.0, 0.0, 0.0)  # velocity sample at the start of the window
        self._t_ref = 0.0  # its timestamp
        self._acc_int: Vec3 = (0.0, 0.0, 0.0)  # int of the known force since t_ref, N s
        self._pre_s = 0.0  # part of the window before the first integrated IMU interval

    def _core_start(self, c: StepContext) -> None:
        t, g, vel, vel_t = c.t_s, c.gyro_b, c.vel_ned, c.vel_t_s
        self._f = (0.0, 0.0, 0.0)
        self._momentum_start(g)
        assert vel is not None  # needs_velocity: the front end rejects steps without one
        self._v_ref = vel
        self._t_ref = vel_t
        self._acc_int = (0.0, 0.0, 0.0)
        self._pre_s = t - vel_t  # (vel_t, t] is integrated with the first interval's rate

    def _core_update(self, c: StepContext) -> None:
        dt, R, R_prev, g, avg = c.dt_s, c.R, c.R_prev, c.gyro_b, c.wrench_b
        drag_b, vel, vel_t, vel_new = c.drag_b, c.vel_ned, c.vel_t_s, c.vel_new
        self._momentum_update(dt, g, avg)
        m = self._m
        fbx, fby, fbz = avg[0], avg[1], avg[2]
        # known force rate over the interval: trapezoid of R f_b, gravity, drag at the newest attitude
        kx = 0.5 * ((R[0] + R_prev[0]) * fbx + (R[1] + R_prev[1]) * fby + (R[2] + R_prev[2]) * fbz)
        ky = 0.5 * ((R[3] + R_prev[3]) * fbx + (R[4] + R_prev[4]) * fby + (R[5] + R_prev[5]) * fbz)
        kz = 0.5 * ((R[6] + R_prev[6]) * fbx + (R[7] + R_prev[7]) * fby + (R[8] + R_prev[8]) * fbz) + m * G_M_S2
        if drag_b is not None:
            dx, dy, dz = drag_b
            kx += R[0] * dx + R[1] * dy + R[2] * dz
            ky += R[3] * dx + R[4] * dy + R[5] * dz
            kz += R[6] * dx + R[7] * dy + R[8] * dz
        t = self._t_prev + dt
        span = dt + self._pre_s  # the first interval of a run also covers (t_ref, t_start]
        self._pre_s = 0.0
        ix, iy, iz = self._acc_int
        ix += kx * span
        iy += ky * span
        iz += kz * span
        if vel_new and vel is not None:
            window = vel_t - self._t_ref
            over = t - vel_t  # the part of this interval after the velocity sample
            if window > 0.0:
                wx = ix - kx * over
                wy = iy - ky * over
                wz = iz - kz * over
                vx, vy, vz = vel
                rx, ry, rz = self._v_ref
                inv = 1.0 / window
                ex = (m * (vx - rx) - wx) * inv
                ey = (m * (vy - ry) - wy) * inv
                ez = (m * (vz - rz) - wz) * inv
                al = -math.expm1(-self._kf * window)
                fx, fy, fz = self._f
                self._f = (fx + al * (ex - fx), fy + al * (ey - fy), fz + al * (ez - fz))
            ix, iy, iz = kx * over, ky * over, kz * over
            self._v_ref = vel
            self._t_ref = vel_t
        self._acc_int = (ix, iy, iz)
