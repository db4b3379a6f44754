"""The vehicle: rotors (thrust along -z_b, yaw drag torque), aerodynamic drag (linear body drag
on the air-relative velocity, optional rotor drag), and the rigid-body equations
(docs/THEORY.md (1)-(3)) that add the contacts (``sim.kernel.contacts``) and the applied wrench;
and the accelerometer's specific force at the IMU's lever arm.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sim.kernel.contacts import contact_forces
from sim.kernel.layout import (
    P_CP,
    P_DRAG,
    P_G,
    P_IMU,
    P_KF,
    P_KM,
    P_MASS,
    P_ROTOR_DRAG,
    P_THRUST_SCALE,
    X_Q,
    X_ROT,
    X_VEL,
    X_W,
)
from sim.kernel.rotation import mat3_vec_into, quat_to_rot

DERIV_SCRATCH_LEN = 33  # floats of scratch rigid_body_derivatives needs


@njit(cache=True, inline="always")
def rigid_body_derivatives(
    P: np.ndarray,
    inertia: np.ndarray,
    inertia_inv: np.ndarray,
    rotor_pos: np.ndarray,
    spin: np.ndarray,
    X: np.ndarray,
    pts: np.ndarray,
    O: np.ndarray,
    CS: np.ndarray,
    E: np.ndarray,
    f_app_ned: np.ndarray,
    m_app_b: np.ndarray,
    wind_ned: np.ndarray,
    t: float,
    h: float,
    update: bool,
    acc_ned: np.ndarray,
    wdot_b: np.ndarray,
    fext_ned: np.ndarray,
    mext_b: np.ndarray,
    fdrag_ned: np.ndarray,
    fcon_ned: np.ndarray,
    R: np.ndarray,
    W: np.ndarray,
) -> None:
    """Accelerations of the rigid body (NED, and the body rates') and the step's wrench records, from the
    rotors, drag, contacts and the applied wrench. ``R`` (3x3) and ``W`` (``DERIV_SCRATCH_LEN``) are
    scratch, so that a sub-step allocates nothing."""
    quat_to_rot(X[X_Q : X_Q + 4], R)
    n = rotor_pos.shape[0]
    # rotors: thrust along -z_b, yaw drag torque -spin k_m T
    thrust = 0.0
    mrot = W[0:3]
    mrot[:] = 0.0
    omega_sum = 0.0
    for i in range(n):
        om = X[X_ROT + i]
        T = P[P_THRUST_SCALE] * P[P_KF] * om * om
        thrust += T
        omega_sum += om
        mrot[0] += -rotor_pos[i, 1] * T
        mrot[1] += rotor_pos[i, 0] * T
        mrot[2] += -spin[i] * P[P_KM] * T
    # aerodynamics: linear body drag on the air-relative velocity (+ optional rotor drag)
    v = X[X_VEL : X_VEL + 3]
    vrel = W[3:6]
    for a in range(3):
        vrel[a] = v[a] - wind_ned[a]
    vb = W[6:9]
    vgb = W[9:12]
    for a in range(3):
        vb[a] = R[0, a] * vrel[0] + R[1, a] * vrel[1] + R[2, a] * vrel[2]
        vgb[a] = R[0, a] * v[0] + R[1, a] * v[1] + R[2, a] * v[2]
    faero_b = W[12:15]
    fmodel_b = W[15:18]
    for a in range(3):
        faero_b[a] = -P[P_DRAG + a] * vb[a]
        fmodel_b[a] = -P[P_DRAG + a] * vgb[a]
    if P[P_ROTOR_DRAG] > 0.0:
        faero_b[0] -= P[P_ROTOR_DRAG] * omega_sum * vb[0]
        faero_b[1] -= P[P_ROTOR_DRAG] * omega_sum * vb[1]
    # contacts
    fc = W[18:21]
    mc = W[21:24]
    contact_forces(P, X, R, pts, O, CS, E, t, h, update, fc, mc)
    for a in range(3):
        fcon_ned[a] = fc[a]
    # totals in NED
    fthr_b2 = -thrust
    mass = P[P_MASS]
    for a in range(3):
        fa_ned = R[a, 0] * faero_b[0] + R[a, 1] * faero_b[1] + R[a, 2] * faero_b[2]
        fm_ned = R[a, 0] * fmodel_b[0] + R[a, 1] * fmodel_b[1] + R[a, 2] * fmodel_b[2]
        fdrag_ned[a] = fm_ned
        fext_ned[a] = fc[a] + f_app_ned[a] + (fa_ned - fm_ned)
        ftot = R[a, 2] * fthr_b2 + fa_ned + fc[a] + f_app_ned[a]
        acc_ned[a] = ftot / mass
    acc_ned[2] += P[P_G]
    w = X[X_W : X_W + 3]
    Iw = W[24:27]
    mat3_vec_into(inertia, w, Iw)
    tau = W[27:30]
    for a in range(3):
        mext_b[a] = mc[a] + m_app_b[a]
    cx, cy, cz = P[P_CP], P[P_CP + 1], P[P_CP + 2]
    if cx != 0.0 or cy != 0.0 or cz != 0.0:  # the aerodynamic force's torque about the centre of mass
        mext_b[0] += cy * faero_b[2] - cz * faero_b[1]
        mext_b[1] += cz * faero_b[0] - cx * faero_b[2]
        mext_b[2] += cx * faero_b[1] - cy * faero_b[0]
    for a in range(3):
        tau[a] = mrot[a] + mext_b[a]
    # I w' = -w x (I w) + m
    tau[0] -= w[1] * Iw[2] - w[2] * Iw[1]
    tau[1] -= w[2] * Iw[0] - w[0] * Iw[2]
    tau[2] -= w[0] * Iw[1] - w[1] * Iw[0]
    wd = W[30:33]
    mat3_vec_into(inertia_inv, tau, wd)
    for a in range(3):
        wdot_b[a] = wd[a]


@njit(cache=True, inline="always")
def specific_force_at_imu(
    P: np.ndarray, X: np.ndarray, acc_ned: np.ndarray, wdot_b: np.ndarray, out_b: np.ndarray, R: np.ndarray
) -> None:
    """Accelerometer reading at the IMU's lever arm r: R^T (r'' - g e3) + w' x r + w x (w x r); ``R``: the
    body-to-NED rotation of ``X``'s attitude (what :func:`rigid_body_derivatives` left in its scratch)."""
    ax, ay, az = acc_ned[0], acc_ned[1], acc_ned[2] - P[P_G]
    for a in range(3):
        out_b[a] = R[0, a] * ax + R[1, a] * ay + R[2, a] * az
    rx, ry, rz = P[P_IMU], P[P_IMU + 1], P[P_IMU + 2]
    if rx != 0.0 or ry != 0.0 or rz != 0.0:
        w0, w1, w2 = X[X_W], X[X_W + 1], X[X_W + 2]
        cx = w1 * rz - w2 * ry
        cy = w2 * rx - w0 * rz
        cz = w0 * ry - w1 * rx
        out_b[0] += wdot_b[1] * rz - wdot_b[2] * ry + (w1 * cz - w2 * cy)
        out_b[1] += wdot_b[2] * rx - wdot_b[0] * rz + (w2 * cx - w0 * cz)
        out_b[2] += wdot_b[0] * ry - wdot_b[1] * rx + (w0 * cy - w1 * cx)
