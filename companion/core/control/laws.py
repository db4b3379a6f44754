"""Control laws (pure functions): position control (5), thrust/attitude extraction,
admittance (14)/(15)/(20), impedance (22)/(21) — docs/THEORY.md's forms.

All vectors NED unless the name says otherwise; gains are per unit mass
(accelerations), as in Table II.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.core.frames import G_M_S2, Quat, Vec3, cross_f, norm_f, rot_to_quat_f


@dataclass(frozen=True, slots=True)
class Reference:
    """What the position controller tracks."""

    pos_ned: Vec3
    vel_ned: Vec3 = (0.0, 0.0, 0.0)
    acc_ned: Vec3 = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0


def position_control(mass_kg: float, kp: Vec3, kd: Vec3, ref: Reference, pos_ned: Vec3, vel_ned: Vec3) -> Vec3:
    """Paper (5): f_i = m (r_d'' - K_d (v - v_d) - K_p (r - r_d)) - m g e3 (the force the thrust must produce)."""
    f = [mass_kg * (ref.acc_ned[i] - kd[i] * (vel_ned[i] - ref.vel_ned[i]) - kp[i] * (pos_ned[i] - ref.pos_ned[i]))
         for i in range(3)]
    f[2] -= mass_kg * G_M_S2
    return (f[0], f[1], f[2])


def impedance_force(mass_kg: float, m_v_kg: float, d_v: Vec3, k_v: Vec3, ref: Reference, pos_ned: Vec3,
                    vel_ned: Vec3, f_hat_ned: Vec3, k_r: float = 1.0) -> Vec3:
    """Paper (22) (with docs/THEORY.md's correction) / (21) with ``k_r``:

        f_i = m a_d + (K_r m/m_v - 1) f_hat - (m/m_v) (D_v (v - v_d) + K_v (r - r_d)) - m g e3

    giving the closed loop ``m_v e'' + D_v e' + K_v e = K_r f_e`` for ``e = r - r_d`` (with f_hat = f_e:
    m e'' = (K_r m/m_v) f_e - (m/m_v)(D_v e' + K_v e)); K_r = 1 is (22).
    """
    ratio = mass_kg / m_v_kg
    f = [mass_kg * ref.acc_ned[i] + (ratio * k_r - 1.0) * f_hat_ned[i]
         - ratio * (d_v[i] * (vel_ned[i] - ref.vel_ned[i]) + k_v[i] * (pos_ned[i] - ref.pos_ned[i]))
         for i in range(3)]
    f[2] -= mass_kg * G_M_S2
    return (f[0], f[1], f[2])


def attitude_thrust_from_force(f_i_ned: Vec3, yaw_rad: float, q_ned_b: Quat | None = None) -> tuple[Quat, float]:
    """Lee et al. (2010): ``b3_d = -f_i/|f_i|``, ``b1_c = [cos psi, sin psi, 0]``, R_d = [b1 b2 b3];
    thrust = |f_i|, or its projection on the current thrust axis ``-z_b`` when the attitude is given.
    Plain floats: it runs on every control tick (numpy costs ~25x more on 3-vectors)."""
    fx, fy, fz = float(f_i_ned[0]), float(f_i_ned[1]), float(f_i_ned[2])
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError("thrust force must be finite and non-zero")
    b3 = (-fx / n, -fy / n, -fz / n)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    b2 = cross_f(b3, (c, s, 0.0))
    nb2 = norm_f(b2)
    if nb2 < 1e-6:  # thrust axis horizontal along the heading: keep the previous lateral axis
        b2 = (-s, c, 0.0)
    else:
        b2 = (b2[0] / nb2, b2[1] / nb2, b2[2] / nb2)
    b1 = cross_f(b2, b3)
    q = rot_to_quat_f((b1[0], b2[0], b3[0], b1[1], b2[1], b3[1], b1[2], b2[2], b3[2]))  # columns b1 b2 b3
    thrust = n
    if q_ned_b is not None:
        w, x, y, z = q_ned_b
        zb = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))  # R e3
        thrust = max(0.0, -(fx * zb[0] + fy * zb[1] + fz * zb[2]))
    return q, thrust


class VirtualSystem:
    """Admittance (14)/(15): ``M_v x'' + D_v x' + K_v (x - x*) = tau_v`` per axis (x, y, z, yaw).

    Discretised exactly for a piecewise-constant ``tau_v`` when ``K_v = 0`` (a first-order system in
    velocity); with stiffness, by a symplectic Euler step split so that each piece is short.
    """

    def __init__(self, m_v: tuple[float, float, float, float], d_v: tuple[float, float, float, float],
                 k_v: tuple[float, float, float, float]) -> None:
        for name, arr, strict in (("m_v", m_v, True), ("d_v", d_v, False), ("k_v", k_v, False)):
            if len(arr) != 4 or not all(math.isfinite(a) and (a > 0 if strict else a >= 0) for a in arr):
                raise ValueError(f"VirtualSystem.{name} must be 4 finite numbers {'> 0' if strict else '>= 0'}")
        self.m_v, self.d_v, self.k_v = m_v, d_v, k_v
        self.x = [0.0, 0.0, 0.0, 0.0]
        self.v = [0.0, 0.0, 0.0, 0.0]
        self.x_star = [0.0, 0.0, 0.0, 0.0]
        self.a = [0.0, 0.0, 0.0, 0.0]

    def reset(self, x: list[float], v: list[float] | None = None, x_star: list[float] | None = None) -> None:
        self.x = list(x)
        self.v = list(v) if v is not None else [0.0] * 4
        self.x_star = list(x_star) if x_star is not None else list(x)
        self.a = [0.0] * 4

    def step(self, tau: tuple[float, float, float, float], dt: float) -> None:
        for i in range(4):
            m, d, k = self.m_v[i], self.d_v[i], self.k_v[i]
            if k == 0.0 and d > 0.0:
                vss = tau[i] / d
                e = math.exp(-d * dt / m)
                v0 = self.v[i]
                self.x[i] += vss * dt + (v0 - vss) * (1.0 - e) * m / d
                self.v[i] = vss + (v0 - vss) * e
                self.a[i] = (tau[i] - d * self.v[i]) / m
            else:
                n = max(1, math.ceil(dt * math.sqrt(max(k, 1e-12) / m) / 0.1), math.ceil(dt * d / m / 0.5))
                h = dt / n
                for _ in range(n):
                    acc = (tau[i] - d * self.v[i] - k * (self.x[i] - self.x_star[i])) / m
                    self.v[i] += h * acc
                    self.x[i] += h * self.v[i]
                self.a[i] = (tau[i] - d * self.v[i] - k * (self.x[i] - self.x_star[i])) / m


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
