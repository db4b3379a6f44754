"""The reference the simulated autopilot flies in MISSION mode, compiled: timed waypoints joined by quintic
Hermite segments (position, velocity and zero acceleration at each waypoint), so position, velocity and
acceleration are continuous. ``sim.trajectory.WaypointTrajectory`` builds the table; the kernel samples it
at the autopilot's position-loop ticks, and so does the Python autopilot (this one definition).

The table has one row per waypoint: its time, position and velocity (NED) and yaw (``W_*``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

W_T = 0  # s
W_POS = 1  # 1..3 NED, m
W_VEL = 4  # 4..6 NED, m/s
W_YAW = 7  # rad
W_LEN = 8

# a sample: position, velocity, acceleration (NED) and yaw
REF_POS = 0
REF_VEL = 3
REF_ACC = 6
REF_YAW = 9
REF_LEN = 10


@njit(cache=True)
def reference_sample(table: np.ndarray, t_s: float, out: np.ndarray) -> None:
    """Position, velocity, acceleration and yaw (rad) at ``t_s`` into ``out`` (``REF_*``); holds the ends
    outside the waypoints' span (past the last one, its velocity: a constant-velocity leg)."""
    n = table.shape[0]
    if t_s <= table[0, W_T]:
        for a in range(3):
            out[REF_POS + a] = table[0, W_POS + a]
            out[REF_VEL + a] = 0.0
            out[REF_ACC + a] = 0.0
        out[REF_YAW] = table[0, W_YAW]
        return
    if t_s >= table[n - 1, W_T]:
        dt = t_s - table[n - 1, W_T]
        for a in range(3):
            out[REF_POS + a] = table[n - 1, W_POS + a] + table[n - 1, W_VEL + a] * dt
            out[REF_VEL + a] = table[n - 1, W_VEL + a]
            out[REF_ACC + a] = 0.0
        out[REF_YAW] = table[n - 1, W_YAW]
        return
    i = 0
    while table[i + 1, W_T] <= t_s:  # the segment [t_i, t_i+1) that holds t_s
        i += 1
    T = table[i + 1, W_T] - table[i, W_T]
    s = (t_s - table[i, W_T]) / T
    # quintic Hermite basis with zero end accelerations (libm's pow: what numpy's scalar power computes;
    # numba's ``s**3`` multiplies, which differs in the last bit)
    s2, s3, s4, s5 = s * s, math.pow(s, 3.0), math.pow(s, 4.0), math.pow(s, 5.0)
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
    for a in range(3):
        p0 = table[i, W_POS + a]
        p1 = table[i + 1, W_POS + a]
        v0 = table[i, W_VEL + a] * T
        v1 = table[i + 1, W_VEL + a] * T
        out[REF_POS + a] = h00 * p0 + h10 * v0 + h01 * p1 + h11 * v1
        out[REF_VEL + a] = d00 * p0 + d10 * v0 / T + d01 * p1 + d11 * v1 / T
        out[REF_ACC + a] = a00 * p0 + a10 * v0 / T + a01 * p1 + a11 * v1 / T
    out[REF_YAW] = table[i, W_YAW] + (table[i + 1, W_YAW] - table[i, W_YAW]) * h01
