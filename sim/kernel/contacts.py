"""Contacts: Hunt-Crossley normal forces with elasto-plastic Coulomb friction (an anchor per
contact point and obstacle), the contact-episode records the truth is built from, and the choice
of integration sub-steps that resolves the stiffest contact a physics step can meet.

The sub-step is ``dt_sub <= t_c / 50`` with the Hertz contact time
``t_c = 3.22 (m_eff / k)^(2/5) v^(-1/5)``; free flight uses one sub-step. docs/THEORY.md has the
equations.

Obstacles are rows of O (``O_*``); each obstacle's current contact episode is a row of E (``E_*``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.extending import register_jitable

from sim.kernel.layout import P_MASS, P_MAX_SUB, P_REACH, X_Q, X_W
from sim.kernel.rotation import quat_to_rot

# ---- obstacle rows O
O_TYPE = 0  # 0 plane (half-space), 1 box
O_P0 = 1  # plane point / box centre, NED
O_N = 4  # plane outward normal
O_R = 7  # box axes: R_ned_box row-major (9)
O_HALF = 16  # box half extents
O_K = 19  # Hunt-Crossley stiffness, N/m^n
O_ALPHA = 20  # Hunt-Crossley alpha, s/m (lambda = 1.5 alpha k)
O_MU = 21  # Coulomb friction coefficient
O_NEXP = 22  # Hunt-Crossley exponent n
O_KT = 23  # tangential stiffness / linearised normal stiffness
O_LEN = 24

# ---- per obstacle contact-episode record E
E_ACTIVE = 0
E_T_START = 1
E_T_LAST = 2
E_PEAK = 3
E_PB = 4  # first contact point, body
E_PN = 7  # first contact point, NED
E_SP = 10  # surface point under it, NED
E_SN = 13  # surface normal (out of the obstacle), NED
E_VIMP = 16  # normal approach speed at onset, m/s
E_IMPULSE = 17  # integral of the normal force, N s
E_OBS = 18  # obstacle index
E_LEN = 19
EPISODE_MERGE_GAP_S = 0.010  # contacts with one obstacle closer than this in time are one episode


@register_jitable
def episode_ends(E: np.ndarray, j: int, t_s: float) -> bool:
    """Has obstacle ``j``'s contact episode ended by ``t_s`` (open, last touch more than the merge gap ago)?"""
    return E[j, E_ACTIVE] > 0.0 and t_s - E[j, E_T_LAST] > EPISODE_MERGE_GAP_S


@njit(cache=True, inline="always")
def point_velocity_ned(X: np.ndarray, R: np.ndarray, rb: np.ndarray) -> tuple[float, float, float]:
    """Velocity (NED, m/s) of the body point ``rb`` (body axes, m): v + R (w x r_b), ``R`` the body-to-NED
    rotation of ``X``'s attitude."""
    w0, w1, w2 = X[X_W], X[X_W + 1], X[X_W + 2]
    cxb = w1 * rb[2] - w2 * rb[1]
    cyb = w2 * rb[0] - w0 * rb[2]
    czb = w0 * rb[1] - w1 * rb[0]
    vx = X[3] + R[0, 0] * cxb + R[0, 1] * cyb + R[0, 2] * czb
    vy = X[4] + R[1, 0] * cxb + R[1, 1] * cyb + R[1, 2] * czb
    vz = X[5] + R[2, 0] * cxb + R[2, 1] * cyb + R[2, 2] * czb
    return vx, vy, vz


@njit(cache=True, inline="always")
def contact_forces(
    P: np.ndarray,
    X: np.ndarray,
    R: np.ndarray,
    pts: np.ndarray,
    O: np.ndarray,
    CS: np.ndarray,
    E: np.ndarray,
    t: float,
    h: float,
    update: bool,
    f_ned: np.ndarray,
    m_b: np.ndarray,
) -> None:
    """Sum of contact forces (NED) and torques (body) over all points and obstacles (``P_REACH``: how far the
    contact points reach from the CoM, so that a plane out of reach costs one distance)."""
    f_ned[:] = 0.0
    m_b[:] = 0.0
    npts = pts.shape[0]
    nobs = O.shape[0]
    m_share = P[P_MASS] / 4.0
    reach = P[P_REACH]
    for j in range(nobs):
        touching = False
        fn_total = 0.0
        if int(O[j, O_TYPE]) == 0:
            # a plane farther from the CoM than any contact point reaches: no point penetrates it
            com = (X[0] - O[j, 1]) * O[j, O_N] + (X[1] - O[j, 2]) * O[j, O_N + 1] + (X[2] - O[j, 3]) * O[j, O_N + 2]
            if com > reach:
                if update:
                    for i in range(npts):
                        CS[i, j, 0] = 0.0
                continue
        for i in range(npts):
            rb = pts[i]
            # point position and velocity, NED
            px = X[0] + R[0, 0] * rb[0] + R[0, 1] * rb[1] + R[0, 2] * rb[2]
            py = X[1] + R[1, 0] * rb[0] + R[1, 1] * rb[1] + R[1, 2] * rb[2]
            pz = X[2] + R[2, 0] * rb[0] + R[2, 1] * rb[1] + R[2, 2] * rb[2]
            # penetration depth and outward normal
            typ = int(O[j, O_TYPE])
            depth = -1.0
            nx = 0.0
            ny = 0.0
            nz = 0.0
            if typ == 0:
                nx, ny, nz = O[j, O_N], O[j, O_N + 1], O[j, O_N + 2]
                depth = -((px - O[j, 1]) * nx + (py - O[j, 2]) * ny + (pz - O[j, 3]) * nz)
            else:
                dx, dy, dz = px - O[j, 1], py - O[j, 2], pz - O[j, 3]
                best = 1e30
                for a in range(3):
                    # box axis a (column a of R_ned_box)
                    axx = O[j, O_R + a]
                    axy = O[j, O_R + 3 + a]
                    axz = O[j, O_R + 6 + a]
                    loc = dx * axx + dy * axy + dz * axz
                    pen = O[j, O_HALF + a] - abs(loc)
                    if pen < 0.0:
                        best = -1.0
                        break
                    if pen < best:
                        best = pen
                        sgn = 1.0 if loc >= 0.0 else -1.0
                        nx, ny, nz = sgn * axx, sgn * axy, sgn * axz
                depth = best
            if depth <= 0.0:
                if update and CS[i, j, 0] > 0.0:
                    CS[i, j, 0] = 0.0
                continue
            # w x r_b in body, then to NED, plus translational velocity
            vx, vy, vz = point_velocity_ned(X, R, rb)
            vn = vx * nx + vy * ny + vz * nz  # > 0: separating
            ddepth = -vn
            k = O[j, O_K]
            nexp = O[j, O_NEXP]
            dn = depth**nexp
            lam = 1.5 * O[j, O_ALPHA] * k
            fn = k * dn + lam * dn * ddepth
            if fn < 0.0:
                fn = 0.0
            # elasto-plastic Coulomb friction with an anchor on the surface
            if CS[i, j, 0] <= 0.0:
                if update:
                    CS[i, j, 0] = 1.0
                    CS[i, j, 1] = px
                    CS[i, j, 2] = py
                    CS[i, j, 3] = pz
                ax, ay, az = px, py, pz
            else:
                ax, ay, az = CS[i, j, 1], CS[i, j, 2], CS[i, j, 3]
            sx, sy, sz = px - ax, py - ay, pz - az
            sn = sx * nx + sy * ny + sz * nz
            sx -= sn * nx
            sy -= sn * ny
            sz -= sn * nz
            vtx, vty, vtz = vx - vn * nx, vy - vn * ny, vz - vn * nz
            klin = nexp * k * depth ** (nexp - 1.0)  # d(k depth^n)/d depth
            kt = O[j, O_KT] * klin
            ct = 2.0 * 0.7 * math.sqrt(kt * m_share)
            ftx = -kt * sx - ct * vtx
            fty = -kt * sy - ct * vty
            ftz = -kt * sz - ct * vtz
            ftn = math.sqrt(ftx * ftx + fty * fty + ftz * ftz)
            fmax = O[j, O_MU] * fn
            if ftn > fmax:
                sc = fmax / ftn if ftn > 0.0 else 0.0
                ftx *= sc
                fty *= sc
                ftz *= sc
                if update and kt > 0.0:
                    # slide: move the anchor so the spring holds exactly the sliding force
                    CS[i, j, 1] = px + ftx / kt
                    CS[i, j, 2] = py + fty / kt
                    CS[i, j, 3] = pz + ftz / kt
            fx = fn * nx + ftx
            fy = fn * ny + fty
            fz = fn * nz + ftz
            f_ned[0] += fx
            f_ned[1] += fy
            f_ned[2] += fz
            # torque about the CoM in body axes: r_b x (R^T f)
            fbx = R[0, 0] * fx + R[1, 0] * fy + R[2, 0] * fz
            fby = R[0, 1] * fx + R[1, 1] * fy + R[2, 1] * fz
            fbz = R[0, 2] * fx + R[1, 2] * fy + R[2, 2] * fz
            m_b[0] += rb[1] * fbz - rb[2] * fby
            m_b[1] += rb[2] * fbx - rb[0] * fbz
            m_b[2] += rb[0] * fby - rb[1] * fbx
            fn_total += math.sqrt(fx * fx + fy * fy + fz * fz)
            if update and E[j, E_ACTIVE] <= 0.0 and not touching:
                # onset of an episode (or a continuation if recently active: handled by caller)
                E[j, E_ACTIVE] = 1.0
                E[j, E_T_START] = t
                E[j, E_PEAK] = 0.0
                E[j, E_IMPULSE] = 0.0
                for a in range(3):
                    E[j, E_PB + a] = rb[a]
                E[j, E_PN] = px
                E[j, E_PN + 1] = py
                E[j, E_PN + 2] = pz
                E[j, E_SP] = px + depth * nx
                E[j, E_SP + 1] = py + depth * ny
                E[j, E_SP + 2] = pz + depth * nz
                E[j, E_SN] = nx
                E[j, E_SN + 1] = ny
                E[j, E_SN + 2] = nz
                E[j, E_VIMP] = ddepth if ddepth > 0.0 else 0.0
            touching = True
        if update and touching:
            E[j, E_T_LAST] = t
            E[j, E_IMPULSE] += fn_total * h
            if fn_total > E[j, E_PEAK]:
                E[j, E_PEAK] = fn_total


@njit(cache=True)
def substeps_needed(P: np.ndarray, X: np.ndarray, pts: np.ndarray, O: np.ndarray, dt: float, R: np.ndarray) -> int:
    """Sub-steps for this physics step: resolve the stiffest contact that can occur in it (``R``: 3x3 scratch)."""
    quat_to_rot(X[X_Q : X_Q + 4], R)
    best_dt = dt
    m_eff = 0.5 * P[P_MASS]
    for i in range(pts.shape[0]):
        rb = pts[i]
        px = X[0] + R[0, 0] * rb[0] + R[0, 1] * rb[1] + R[0, 2] * rb[2]
        py = X[1] + R[1, 0] * rb[0] + R[1, 1] * rb[1] + R[1, 2] * rb[2]
        pz = X[2] + R[2, 0] * rb[0] + R[2, 1] * rb[1] + R[2, 2] * rb[2]
        vx, vy, vz = point_velocity_ned(X, R, rb)
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        for j in range(O.shape[0]):
            typ = int(O[j, O_TYPE])
            if typ == 0:
                nx, ny, nz = O[j, O_N], O[j, O_N + 1], O[j, O_N + 2]
                dist = (px - O[j, 1]) * nx + (py - O[j, 2]) * ny + (pz - O[j, 3]) * nz
                vn = -(vx * nx + vy * ny + vz * nz)  # approach speed (> 0: closing)
            else:
                dx, dy, dz = px - O[j, 1], py - O[j, 2], pz - O[j, 3]
                dist = -1e30
                for a in range(3):
                    loc = dx * O[j, O_R + a] + dy * O[j, O_R + 3 + a] + dz * O[j, O_R + 6 + a]
                    out = abs(loc) - O[j, O_HALF + a]
                    if out > dist:
                        dist = out
                vn = speed
            k = O[j, O_K]
            nexp = O[j, O_NEXP]
            if dist < 0.0:
                # in contact: resolve the linearised contact oscillation, and an impact still closing
                depth = -dist
                klin = nexp * k * depth ** (nexp - 1.0)
                d = 0.3 / math.sqrt(klin / m_eff) if klin > 0.0 else dt
                if abs(vn) > 0.05:  # closing or separating: an impact under way
                    d = min(d, 3.22 * (m_eff / k) ** 0.4 * abs(vn) ** (-0.2) / 50.0)
            elif vn > 0.0 and dist < 3.0 * vn * dt + 1e-4:
                # may touch during this step: resolve the impact it would start
                tc = 3.22 * (m_eff / k) ** 0.4 * max(vn, 0.05) ** (-0.2)
                d = tc / 50.0
            else:
                continue
            if d < best_dt:
                best_dt = d
    n = math.ceil(dt / best_dt - 1e-9)
    if n < 1:
        n = 1
    if n > int(P[P_MAX_SUB]):
        n = int(P[P_MAX_SUB])
    return n
