"""Kalman-filter wrench estimator (filterpy), a rival to the paper's observers.

State (12): ``x = [f_e_ned (3), m_e_b (3), w_b (3), v_ned (3)]``; the external
force and torque are random walks. Over a sample interval, with the mean control
wrench ``f_b``, ``m_b`` from the input model and ``w x I w`` from the gyro
(trapezoid) as known inputs:

    w_k = w_{k-1} + dt I^-1 (m_b - w x I w + m_e)                         (2)
    v_k = v_{k-1} + dt (g e3 + (R f_b + f_drag + f_e) / m)                 (1)

Measurements: the accelerometer (interval-mean specific force at the centre of
mass) ``a_b = (f_b + f_drag_b + R^T f_e) / m``, the gyro ``w``, and, when a new
LocalPosition sample is held, the velocity (moved to the IMU time with the
measured acceleration). The model is linear given the measured attitude and
rates, so this is a linear time-varying Kalman filter; process noise uses the
exact discretisation of random walk -> integrator (``dt^2/2``, ``dt^3/3`` terms).

Tuning (KalmanParams): noise densities of the sensors, and random-walk
densities derived from the wanted bandwidths (``q_f = (w_f m s_a)^2`` gives a
first-order force response at ``w_f``; ``q_m = I^2 w_m^4 s_g^2`` a second-order
torque response with natural frequency ``w_m``). Steady state is exact; the step
response is not the observers' first-order lag.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from companion.core.estimation.enums import EstimatorKind
from companion.core.estimation.params import EstimatorParams
from companion.core.estimation.streaming import StepContext, StreamingEstimator
from companion.core.frames import G_M_S2, FloatArray, Mat3, Vec3
from companion.core.vehicle import VehicleParams

_F, _M, _W, _V = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


def _mat(R: Mat3) -> FloatArray:
    return np.array(R, dtype=float).reshape(3, 3)


class KalmanEstimator(StreamingEstimator):
    """Linear Kalman filter over [f_e, m_e, w, v]; reports the (6, 6) covariance of [f_e_ned; m_e_b]."""

    kind = EstimatorKind.KALMAN

    def __init__(self, vehicle: VehicleParams, params: EstimatorParams | None = None) -> None:
        p = params if params is not None else EstimatorParams()
        kp = p.kalman
        I = np.asarray(vehicle.inertia_kg_m2, dtype=float)
        self._In = I
        self._In_inv = np.linalg.inv(I)
        w_f = kp.force_bandwidth_rad_s if kp.force_bandwidth_rad_s is not None else p.k_i_force_rad_s
        w_m = kp.torque_bandwidth_rad_s if kp.torque_bandwidth_rad_s is not None else p.k_i_torque_rad_s
        m = vehicle.mass_kg
        self._q_f = (w_f * m * kp.accel_noise_m_s2_rthz) ** 2 * np.eye(3)  # N^2/s
        self._q_m = w_m**4 * kp.gyro_noise_rad_s_rthz**2 * (I @ I.T)  # (N m)^2/s
        self._q_w = kp.control_torque_noise_nm_rthz**2 * (self._In_inv @ self._In_inv.T)  # (rad/s)^2/s
        self._q_v = (kp.control_force_noise_n_rthz / m) ** 2 * np.eye(3)  # (m/s)^2/s
        self._r_a = kp.accel_noise_m_s2_rthz**2
        self._r_g = kp.gyro_noise_rad_s_rthz**2
        self._r_v = kp.vel_noise_m_s**2 * np.eye(3)
        self._kp = kp
        self._H = np.zeros((6, 12))
        self._H[3:6, _W] = np.eye(3)
        self._Hv = np.zeros((3, 12))
        self._Hv[:, _V] = np.eye(3)
        self._Bu = np.eye(12)
        self.kf = KalmanFilter(dim_x=12, dim_z=6)
        super().__init__(vehicle, p)

    def _core_reset(self) -> None:
        self._f = (0.0, 0.0, 0.0)
        self._tb = (0.0, 0.0, 0.0)
        self._cov = None
        self._c_prev = np.zeros(3)

    def _cor(self, g: Vec3) -> FloatArray:
        w = np.array(g)
        return np.cross(w, self._In @ w)

    def _core_start(self, c: StepContext) -> None:
        g, vel = c.gyro_b, c.vel_ned
        kp = self._kp
        kf = self.kf
        kf.x = np.zeros((12, 1))
        kf.x[_W, 0] = g
        if vel is not None:
            kf.x[_V, 0] = vel
        P = np.zeros((12, 12))
        P[_F, _F] = kp.p0_force_n**2 * np.eye(3)
        P[_M, _M] = kp.p0_torque_nm**2 * np.eye(3)
        P[_W, _W] = (1e-2) ** 2 * np.eye(3)
        P[_V, _V] = (kp.p0_vel_m_s if vel is None else kp.vel_noise_m_s) ** 2 * np.eye(3)
        kf.P = P
        self._c_prev = self._cor(g)
        self._f = (0.0, 0.0, 0.0)
        self._tb = (0.0, 0.0, 0.0)
        self._cov = self._cov_out()

    def _cov_out(self) -> FloatArray:
        c = np.array(self.kf.P[0:6, 0:6], dtype=float)
        c.setflags(write=False)
        return c

    def _core_update(self, c: StepContext) -> None:
        dt, R, R_prev, a, g, avg = c.dt_s, c.R, c.R_prev, c.accel_b, c.gyro_b, c.wrench_b
        drag_b, vel, vel_t, vel_new = c.drag_b, c.vel_ned, c.vel_t_s, c.vel_new
        kf = self.kf
        m = self._m
        Rm = _mat(R)
        Rbar = 0.5 * (Rm + _mat(R_prev))
        f_b = np.array(avg[0:3])
        m_b = np.array(avg[3:6])
        d_b = np.zeros(3) if drag_b is None else np.array(drag_b)
        cor = self._cor(g)
        cbar = 0.5 * (cor + self._c_prev)
        self._c_prev = cor
        Iinv = self._In_inv

        # ---- predict: exact for constant inputs over dt
        F = np.eye(12)
        F[_W, _M] = dt * Iinv
        F[_V, _F] = (dt / m) * np.eye(3)
        u = np.zeros(12)
        u[_W] = dt * (Iinv @ (m_b - cbar))
        u[_V] = dt * (np.array([0.0, 0.0, G_M_S2]) + (Rbar @ f_b + Rm @ d_b) / m)
        Q = np.zeros((12, 12))
        dt2, dt3 = dt * dt / 2.0, dt**3 / 3.0
        qm, qf = self._q_m, self._q_f
        Q[_F, _F] = qf * dt
        Q[_M, _M] = qm * dt
        Q[_W, _M] = dt2 * (Iinv @ qm)
        Q[_M, _W] = Q[_W, _M].T
        Q[_W, _W] = dt3 * (Iinv @ qm @ Iinv.T) + self._q_w * dt
        Q[_V, _F] = (dt2 / m) * qf
        Q[_F, _V] = Q[_V, _F].T
        Q[_V, _V] = (dt3 / (m * m)) * qf + self._q_v * dt
        kf.predict(u=u.reshape(12, 1), B=self._Bu, F=F, Q=Q)

        # ---- accelerometer + gyro
        H = self._H
        H[0:3, _F] = Rm.T / m
        z = np.empty((6, 1))
        z[0:3, 0] = np.array(a) - (f_b + d_b) / m
        z[3:6, 0] = g
        Rz = np.zeros((6, 6))
        Rz[0:3, 0:3] = (self._r_a / dt) * np.eye(3)
        Rz[3:6, 3:6] = (self._r_g / dt) * np.eye(3)
        kf.update(z, R=Rz, H=H)

        # ---- velocity, moved from its timestamp to the IMU time with the measured acceleration
        if vel_new and vel is not None:
            acc_ned = Rm @ np.array(a) + np.array([0.0, 0.0, G_M_S2])
            t = self._t_prev + dt
            zv = (np.array(vel) + (t - vel_t) * acc_ned).reshape(3, 1)
            kf.update(zv, R=self._r_v, H=self._Hv)

        x = kf.x[:, 0]
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(kf.P))):
            self._f = (float("nan"), 0.0, 0.0)  # the front end turns this into a NUMERIC reset
            return
        self._f = (float(x[0]), float(x[1]), float(x[2]))
        self._tb = (float(x[3]), float(x[4]), float(x[5]))
        self._cov = self._cov_out()
