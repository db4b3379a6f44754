"""The reference the simulated autopilot flies in MISSION mode: timed waypoints
joined by quintic Hermite segments (position, velocity and zero acceleration at
each waypoint), so position, velocity and acceleration are continuous."""

from __future__ import annotations

import math

import numpy as np

from sim.scenario import Waypoint


class WaypointTrajectory:
    def __init__(self, waypoints: list[Waypoint], default_yaw_deg: float) -> None:
        self.t = np.array([w.t_s for w in waypoints], dtype=float)
        self.p = np.array([w.pos_ned_m for w in waypoints], dtype=float).reshape(-1, 3)
        n = len(waypoints)
        v = np.zeros((n, 3))
        for i, w in enumerate(waypoints):
            if w.vel_ned_m_s is not None:
                v[i] = w.vel_ned_m_s
            elif 0 < i < n - 1:
                v[i] = (self.p[i + 1] - self.p[i - 1]) / (self.t[i + 1] - self.t[i - 1])
        self.v = v
        yaw = []
        last = default_yaw_deg
        for w in waypoints:
            last = w.yaw_deg if w.yaw_deg is not None else last
            yaw.append(math.radians(last))
        self.yaw = np.array(yaw)

    @property
    def empty(self) -> bool:
        return self.t.size == 0

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(pos, vel, acc, yaw_rad)`` at ``t_s``; holds the ends outside the waypoints' span."""
        t, p, v = self.t, self.p, self.v
        if t_s <= t[0]:
            return p[0].copy(), np.zeros(3), np.zeros(3), float(self.yaw[0])
        if t_s >= t[-1]:
            # past the last waypoint: keep its velocity (a constant-velocity leg) if it has one
            dt = t_s - t[-1]
            return p[-1] + v[-1] * dt, v[-1].copy(), np.zeros(3), float(self.yaw[-1])
        i = int(np.searchsorted(t, t_s, side="right") - 1)
        T = t[i + 1] - t[i]
        s = (t_s - t[i]) / T
        # quintic Hermite basis with zero end accelerations
        s2, s3, s4, s5 = s * s, s**3, s**4, s**5
        h00 = 1 - 10 * s3 + 15 * s4 - 6 * s5
        h10 = s - 6 * s3 + 8 * s4 - 3 * s5
        h01 = 10 * s3 - 15 * s4 + 6 * s5
        h11 = -4 * s3 + 7 * s4 - 3 * s5
        d00 = (-30 * s2 + 60 * s3 - 30 * s4) / T
        d10 = 1 - 18 * s2 + 32 * s3 - 15 * s4
        d01 = -d00
        d11 = -12 * s2 + 28 * s3 - 15 * s4
        a00 = (-60 * s + 180 * s2 - 120 * s3) / (T * T)
        a10 = (-36 * s + 96 * s2 - 60 * s3) / T
        a01 = -a00
        a11 = (-24 * s + 84 * s2 - 60 * s3) / T
        p0, p1, v0, v1 = p[i], p[i + 1], v[i] * T, v[i + 1] * T
        pos = h00 * p0 + h10 * v0 + h01 * p1 + h11 * v1
        vel = d00 * p0 + d10 * v0 / T + d01 * p1 + d11 * v1 / T
        acc = a00 * p0 + a10 * v0 / T + a01 * p1 + a11 * v1 / T
        yaw = self.yaw[i] + (self.yaw[i + 1] - self.yaw[i]) * h01
        return pos, vel, acc, float(yaw)
