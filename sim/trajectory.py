"""The reference the simulated autopilot flies in MISSION mode: timed waypoints
joined by quintic Hermite segments (position, velocity and zero acceleration at
each waypoint), so position, velocity and acceleration are continuous. The
sampling is compiled (``sim.kernel.reference``), for the kernel's position loop
and for the Python autopilot alike."""

from __future__ import annotations

import math

import numpy as np

from sim.kernel import reference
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
        # the compiled form's table (sim.kernel.reference.W_*); one row of zeros when there are no waypoints
        table = np.zeros((max(n, 1), reference.W_LEN))
        table[:n, reference.W_T] = self.t
        table[:n, reference.W_POS : reference.W_POS + 3] = self.p
        table[:n, reference.W_VEL : reference.W_VEL + 3] = self.v
        table[:n, reference.W_YAW] = self.yaw
        self.table = table
        self._out = np.zeros(reference.REF_LEN)

    @property
    def empty(self) -> bool:
        return self.t.size == 0

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(pos, vel, acc, yaw_rad)`` at ``t_s``; holds the ends outside the waypoints' span."""
        out = self._out
        R = reference
        R.reference_sample(self.table, t_s, out)
        return (out[R.REF_POS : R.REF_POS + 3].copy(), out[R.REF_VEL : R.REF_VEL + 3].copy(),
                out[R.REF_ACC : R.REF_ACC + 3].copy(), float(out[R.REF_YAW]))
