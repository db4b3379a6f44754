"""The simulator's compiled physics kernel: one physics step of the vehicle.

One call advances the world by one physics step (default 1 ms) and runs, in
order, the simulated autopilot's attitude controller (paper (6), with the
autopilot's *estimated* attitude and rates), its mixer (allocation inverse with
yaw-first desaturation), the motors (first-order lag, saturation) and the
rigid-body dynamics (docs/THEORY.md (1)-(3)) with aerodynamic drag, wind and
Hunt-Crossley contacts with elasto-plastic Coulomb friction.

Integration: velocity-Verlet (leapfrog) sub-steps, symplectic for the position-
dependent contact forces so a stiff impact gains no energy. The sub-step is
chosen per physics step from the stiffest contact that can happen during it:
``dt_sub <= t_c / 50`` with the Hertz contact time
``t_c = 3.22 (m_eff / k)^(2/5) v^(-1/5)``; free flight uses one sub-step.

Everything here is plain float64 arrays so numba can compile it; set
``NUMBA_DISABLE_JIT=1`` to run it as ordinary Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# ---- layout of the parameter vector P
P_MASS = 0
P_G = 1
P_KF = 2
P_KM = 3
P_TAU_UP = 4
P_TAU_DN = 5
P_MOTOR_LAG = 6
P_THRUST_SCALE = 7
P_DRAG = 8  # 8, 9, 10
P_ROTOR_DRAG = 11
P_OMEGA_MIN = 12
P_OMEGA_MAX = 13
P_ATT_C = 14
P_KW = 15  # 15, 16, 17
P_IMU = 18  # 18, 19, 20
P_MAX_SUB = 21
P_LEN = 22

# ---- state vector X: position, velocity (NED), quaternion body->NED, body rates, rotor speeds
X_POS = 0
X_VEL = 3
X_Q = 6
X_W = 10
X_ROT = 13

# ---- control vector C
C_MODE = 0  # see MODE_*
C_QD = 1  # 1..4 desired attitude
C_WD = 5  # 5..7 desired body rates (rate mode) / feed-forward
C_THRUST = 8  # collective thrust, N
C_EST_Q = 9  # 9..12 autopilot's attitude estimate
C_EST_W = 13  # 13..15 autopilot's rate estimate (gyro)
C_LEN = 16

MODE_OFF = 0  # disarmed: motors stopped
MODE_ATTITUDE = 1
MODE_RATES = 2
MODE_IDLE = 3  # armed on the ground: motors at idle

# ---- the simulated autopilot's position controller (5)
# Lowest upward force it asks for, a fraction of the weight (PX4's MPC_THR_MIN is of this order): it keeps
# attitude authority in a fast descent. The companion's envelope uses its own, higher floor
# (EnvelopeParams.thrust_min_frac 0.15); tests/unit/test_position_law_agreement.py checks that the two laws
# agree with the floors and the tilt limits set alike.
POS_THRUST_MIN_FRAC = 0.1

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

# ---- per-step outputs Y
Y_DV_B = 0  # integral of specific force at the IMU, body, over the step (m/s)
Y_DTHETA_B = 3  # integral of body rates over the step (rad)
Y_FEXT_NED = 6  # integral of the true external force, NED (N s)
Y_MEXT_B = 9  # integral of the true external torque, body (N m s)
Y_FDRAG_NED = 12  # integral of the modelled (linear body) drag force, NED (N s)
Y_NSUB = 15  # sub-steps used
Y_FCONTACT = 16  # integral of the contact force (all obstacles), NED (N s)
Y_LEN = 19


@njit(cache=True)
def _mat3_vec(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``M v`` for a 3x3 matrix, in plain loops: numba's ``@`` goes through scipy's BLAS, whose import alone
    costs ~0.2 s of the simulator's start-up."""
    out = np.empty(3)
    for i in range(3):
        out[i] = M[i, 0] * v[0] + M[i, 1] * v[1] + M[i, 2] * v[2]
    return out


@njit(cache=True)
def quat_to_rot(q: np.ndarray, R: np.ndarray) -> None:
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)


@njit(cache=True)
def _quat_integrate(q: np.ndarray, w: np.ndarray, dt: float) -> None:
    """q <- q ⊗ exp(w dt / 2): exact for constant body rates over dt."""
    ang = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]) * dt
    if ang < 1e-12:
        return
    s = math.sin(ang / 2) / (ang / dt)
    c = math.cos(ang / 2)
    dw, dx, dy, dz = c, w[0] * s, w[1] * s, w[2] * s
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    q[0] = qw * dw - qx * dx - qy * dy - qz * dz
    q[1] = qw * dx + qx * dw + qy * dz - qz * dy
    q[2] = qw * dy - qx * dz + qy * dw + qz * dx
    q[3] = qw * dz + qx * dy - qy * dx + qz * dw
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for i in range(4):
        q[i] /= n


@njit(cache=True)
def _attitude_control(
    P: np.ndarray, inertia: np.ndarray, C: np.ndarray, m_out: np.ndarray
) -> None:
    """Paper (6): m_b = I(-K_w w - c e) + w x (I w), e = 1/2 vee(R_d^T R - R^T R_d)."""
    R = np.empty((3, 3))
    Rd = np.empty((3, 3))
    quat_to_rot(C[C_EST_Q : C_EST_Q + 4], R)
    w = C[C_EST_W : C_EST_W + 3]
    e = np.zeros(3)
    mode = int(C[C_MODE])
    wref = np.zeros(3)
    if mode == MODE_ATTITUDE:
        quat_to_rot(C[C_QD : C_QD + 4], Rd)
        E = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                a = 0.0
                b = 0.0
                for k in range(3):
                    a += Rd[k, i] * R[k, j]
                    b += R[k, i] * Rd[k, j]
                E[i, j] = a - b
        e[0] = 0.5 * E[2, 1]
        e[1] = 0.5 * E[0, 2]
        e[2] = 0.5 * E[1, 0]
    else:
        for i in range(3):
            wref[i] = C[C_WD + i]
    c = P[P_ATT_C] if mode == MODE_ATTITUDE else 0.0
    alpha = np.empty(3)
    for i in range(3):
        alpha[i] = -P[P_KW + i] * (w[i] - wref[i]) - c * e[i]
    Iw = _mat3_vec(inertia, w)
    Ia = _mat3_vec(inertia, alpha)
    m_out[0] = Ia[0] + (w[1] * Iw[2] - w[2] * Iw[1])
    m_out[1] = Ia[1] + (w[2] * Iw[0] - w[0] * Iw[2])
    m_out[2] = Ia[2] + (w[0] * Iw[1] - w[1] * Iw[0])


@njit(cache=True)
def mix(P: np.ndarray, Minv: np.ndarray, thrust_n: float, m_b: np.ndarray, omega_cmd: np.ndarray) -> None:
    """u = Minv [T, m_x, m_y, m_z], yaw given up first when a motor saturates, then clamped."""
    n = Minv.shape[0]
    umin = P[P_OMEGA_MIN] ** 2
    umax = P[P_OMEGA_MAX] ** 2
    base = np.empty(n)
    yaw = np.empty(n)
    for i in range(n):
        base[i] = Minv[i, 0] * thrust_n + Minv[i, 1] * m_b[0] + Minv[i, 2] * m_b[1]
        yaw[i] = Minv[i, 3] * m_b[2]
    k = 1.0
    for _ in range(8):
        ok = True
        for i in range(n):
            u = base[i] + k * yaw[i]
            if u > umax * 1.000001 or u < umin * 0.999999:
                ok = False
                break
        if ok:
            break
        k *= 0.5
    if k < 0.004:
        k = 0.0
    for i in range(n):
        u = base[i] + k * yaw[i]
        if u < umin:
            u = umin
        if u > umax:
            u = umax
        omega_cmd[i] = math.sqrt(u)


@njit(cache=True)
def _contact_forces(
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
    """Sum of contact forces (NED) and torques (body) over all points and obstacles."""
    f_ned[:] = 0.0
    m_b[:] = 0.0
    npts = pts.shape[0]
    nobs = O.shape[0]
    m_share = P[P_MASS] / 4.0
    for j in range(nobs):
        touching = False
        fn_total = 0.0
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
            w0, w1, w2 = X[X_W], X[X_W + 1], X[X_W + 2]
            cxb = w1 * rb[2] - w2 * rb[1]
            cyb = w2 * rb[0] - w0 * rb[2]
            czb = w0 * rb[1] - w1 * rb[0]
            vx = X[3] + R[0, 0] * cxb + R[0, 1] * cyb + R[0, 2] * czb
            vy = X[4] + R[1, 0] * cxb + R[1, 1] * cyb + R[1, 2] * czb
            vz = X[5] + R[2, 0] * cxb + R[2, 1] * cyb + R[2, 2] * czb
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
def _derivatives(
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
) -> None:
    R = np.empty((3, 3))
    quat_to_rot(X[X_Q : X_Q + 4], R)
    n = rotor_pos.shape[0]
    # rotors: thrust along -z_b, yaw drag torque -spin k_m T
    thrust = 0.0
    mrot = np.zeros(3)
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
    vrel = np.empty(3)
    for a in range(3):
        vrel[a] = v[a] - wind_ned[a]
    vb = np.empty(3)
    vgb = np.empty(3)
    for a in range(3):
        vb[a] = R[0, a] * vrel[0] + R[1, a] * vrel[1] + R[2, a] * vrel[2]
        vgb[a] = R[0, a] * v[0] + R[1, a] * v[1] + R[2, a] * v[2]
    faero_b = np.empty(3)
    fmodel_b = np.empty(3)
    for a in range(3):
        faero_b[a] = -P[P_DRAG + a] * vb[a]
        fmodel_b[a] = -P[P_DRAG + a] * vgb[a]
    if P[P_ROTOR_DRAG] > 0.0:
        faero_b[0] -= P[P_ROTOR_DRAG] * omega_sum * vb[0]
        faero_b[1] -= P[P_ROTOR_DRAG] * omega_sum * vb[1]
    # contacts
    fc = np.empty(3)
    mc = np.empty(3)
    _contact_forces(P, X, R, pts, O, CS, E, t, h, update, fc, mc)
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
    Iw = _mat3_vec(inertia, w)
    tau = np.empty(3)
    for a in range(3):
        mext_b[a] = mc[a] + m_app_b[a]
        tau[a] = mrot[a] + mext_b[a]
    # I w' = -w x (I w) + m
    tau[0] -= w[1] * Iw[2] - w[2] * Iw[1]
    tau[1] -= w[2] * Iw[0] - w[0] * Iw[2]
    tau[2] -= w[0] * Iw[1] - w[1] * Iw[0]
    wd = _mat3_vec(inertia_inv, tau)
    for a in range(3):
        wdot_b[a] = wd[a]


@njit(cache=True)
def _specific_force_at_imu(
    P: np.ndarray, X: np.ndarray, acc_ned: np.ndarray, wdot_b: np.ndarray, out_b: np.ndarray
) -> None:
    """Accelerometer reading at the IMU's lever arm r: R^T (r'' - g e3) + w' x r + w x (w x r)."""
    R = np.empty((3, 3))
    quat_to_rot(X[X_Q : X_Q + 4], R)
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


@njit(cache=True)
def _substeps_needed(P: np.ndarray, X: np.ndarray, pts: np.ndarray, O: np.ndarray, dt: float) -> int:
    """Sub-steps for this physics step: resolve the stiffest contact that can occur in it."""
    R = np.empty((3, 3))
    quat_to_rot(X[X_Q : X_Q + 4], R)
    w0, w1, w2 = X[X_W], X[X_W + 1], X[X_W + 2]
    best_dt = dt
    m_eff = 0.5 * P[P_MASS]
    for i in range(pts.shape[0]):
        rb = pts[i]
        px = X[0] + R[0, 0] * rb[0] + R[0, 1] * rb[1] + R[0, 2] * rb[2]
        py = X[1] + R[1, 0] * rb[0] + R[1, 1] * rb[1] + R[1, 2] * rb[2]
        pz = X[2] + R[2, 0] * rb[0] + R[2, 1] * rb[1] + R[2, 2] * rb[2]
        cxb = w1 * rb[2] - w2 * rb[1]
        cyb = w2 * rb[0] - w0 * rb[2]
        czb = w0 * rb[1] - w1 * rb[0]
        vx = X[3] + R[0, 0] * cxb + R[0, 1] * cyb + R[0, 2] * czb
        vy = X[4] + R[1, 0] * cxb + R[1, 1] * cyb + R[1, 2] * czb
        vz = X[5] + R[2, 0] * cxb + R[2, 1] * cyb + R[2, 2] * czb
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


@njit(cache=True)
def step(
    P: np.ndarray,
    inertia: np.ndarray,
    inertia_inv: np.ndarray,
    rotor_pos: np.ndarray,
    spin: np.ndarray,
    Minv: np.ndarray,
    pts: np.ndarray,
    O: np.ndarray,
    X: np.ndarray,
    CS: np.ndarray,
    E: np.ndarray,
    C: np.ndarray,
    f_app_ned: np.ndarray,
    m_app_b: np.ndarray,
    wind_ned: np.ndarray,
    t0: float,
    dt: float,
    Y: np.ndarray,
    omega_cmd: np.ndarray,
    m_cmd_b: np.ndarray,
) -> None:
    """Advance the world by ``dt``: attitude control, mixing, motors, dynamics, contacts."""
    n = rotor_pos.shape[0]
    mode = int(C[C_MODE])
    if mode == MODE_OFF:
        for i in range(n):
            omega_cmd[i] = 0.0
        m_cmd_b[:] = 0.0
    elif mode == MODE_IDLE:
        for i in range(n):
            omega_cmd[i] = P[P_OMEGA_MIN]
        m_cmd_b[:] = 0.0
    else:
        _attitude_control(P, inertia, C, m_cmd_b)
        mix(P, Minv, C[C_THRUST], m_cmd_b, omega_cmd)

    for a in range(Y_LEN):
        Y[a] = 0.0
    nsub = _substeps_needed(P, X, pts, O, dt)
    h = dt / nsub
    Y[Y_NSUB] = nsub

    acc = np.empty(3)
    wdot = np.empty(3)
    fext = np.empty(3)
    mext = np.empty(3)
    fdrag = np.empty(3)
    fcon = np.empty(3)
    sf = np.empty(3)
    _derivatives(P, inertia, inertia_inv, rotor_pos, spin, X, pts, O, CS, E, f_app_ned, m_app_b, wind_ned,
                 t0, 0.0, False, acc, wdot, fext, mext, fdrag, fcon)
    _specific_force_at_imu(P, X, acc, wdot, sf)
    lag = P[P_MOTOR_LAG] > 0.5
    t = t0
    for _s in range(nsub):
        # trapezoid accumulation, first half
        for a in range(3):
            Y[Y_DV_B + a] += 0.5 * h * sf[a]
            Y[Y_DTHETA_B + a] += 0.5 * h * X[X_W + a]
            Y[Y_FEXT_NED + a] += 0.5 * h * fext[a]
            Y[Y_MEXT_B + a] += 0.5 * h * mext[a]
            Y[Y_FDRAG_NED + a] += 0.5 * h * fdrag[a]
            Y[Y_FCONTACT + a] += 0.5 * h * fcon[a]
        # leapfrog: half kick, drift
        for a in range(3):
            X[X_VEL + a] += 0.5 * h * acc[a]
            X[X_W + a] += 0.5 * h * wdot[a]
        for a in range(3):
            X[X_POS + a] += h * X[X_VEL + a]
        _quat_integrate(X[X_Q : X_Q + 4], X[X_W : X_W + 3], h)
        # motors: exact first-order lag over the sub-step
        for i in range(n):
            om = X[X_ROT + i]
            tgt = omega_cmd[i]
            if lag:
                tau = P[P_TAU_UP] if tgt > om else P[P_TAU_DN]
                if tau > 0.0:
                    X[X_ROT + i] = tgt + (om - tgt) * math.exp(-h / tau)
                else:
                    X[X_ROT + i] = tgt
            else:
                X[X_ROT + i] = tgt
        t = t0 + (_s + 1) * h
        # forces at the new configuration, then the second half kick
        _derivatives(P, inertia, inertia_inv, rotor_pos, spin, X, pts, O, CS, E, f_app_ned, m_app_b,
                     wind_ned, t, h, True, acc, wdot, fext, mext, fdrag, fcon)
        for a in range(3):
            X[X_VEL + a] += 0.5 * h * acc[a]
        # second half kick of the rates: implicit in the gyroscopic term (w_e = w_h + h/2 I^-1 (tau - w_e x I w_e)),
        # which keeps the scheme second order (an explicit one would be first order in dt)
        wh = X[X_W : X_W + 3].copy()
        Iwh = _mat3_vec(inertia, wh)
        tau = _mat3_vec(inertia, wdot)
        tau[0] += wh[1] * Iwh[2] - wh[2] * Iwh[1]
        tau[1] += wh[2] * Iwh[0] - wh[0] * Iwh[2]
        tau[2] += wh[0] * Iwh[1] - wh[1] * Iwh[0]
        we = wh + 0.5 * h * wdot
        for _it in range(3):
            Iwe = _mat3_vec(inertia, we)
            g0 = tau[0] - (we[1] * Iwe[2] - we[2] * Iwe[1])
            g1 = tau[1] - (we[2] * Iwe[0] - we[0] * Iwe[2])
            g2 = tau[2] - (we[0] * Iwe[1] - we[1] * Iwe[0])
            for a in range(3):
                wdot[a] = inertia_inv[a, 0] * g0 + inertia_inv[a, 1] * g1 + inertia_inv[a, 2] * g2
            for a in range(3):
                we[a] = wh[a] + 0.5 * h * wdot[a]
        for a in range(3):
            X[X_W + a] = we[a]
        _specific_force_at_imu(P, X, acc, wdot, sf)
        for a in range(3):
            Y[Y_DV_B + a] += 0.5 * h * sf[a]
            Y[Y_DTHETA_B + a] += 0.5 * h * X[X_W + a]
            Y[Y_FEXT_NED + a] += 0.5 * h * fext[a]
            Y[Y_MEXT_B + a] += 0.5 * h * mext[a]
            Y[Y_FDRAG_NED + a] += 0.5 * h * fdrag[a]
            Y[Y_FCONTACT + a] += 0.5 * h * fcon[a]


@njit(cache=True)
def position_control(
    mass: float,
    g: float,
    kp: np.ndarray,
    kd: np.ndarray,
    tilt_max_rad: float,
    yaw_d: float,
    r_d: np.ndarray,
    v_d: np.ndarray,
    a_d: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    q: np.ndarray,
    q_d_out: np.ndarray,
) -> float:
    """Paper (5) with a tilt limit, then R_d from the force direction and yaw (Lee et al. 2010).

    f_i = m (a_d - K_d (v - v_d) - K_p (r - r_d)) - m g e3;  b3_d = -f_i/|f_i|;
    returns the thrust T = -f_i . (R e3) (projection on the current thrust axis).
    """
    f = np.empty(3)
    for a in range(3):
        f[a] = mass * (a_d[a] - kd[a] * (vel[a] - v_d[a]) - kp[a] * (pos[a] - r_d[a]))
    f[2] -= mass * g
    up = -f[2]
    if up < POS_THRUST_MIN_FRAC * mass * g:
        up = POS_THRUST_MIN_FRAC * mass * g
        f[2] = -up
    horiz = math.sqrt(f[0] * f[0] + f[1] * f[1])
    max_h = up * math.tan(tilt_max_rad)
    if horiz > max_h:
        f[0] *= max_h / horiz
        f[1] *= max_h / horiz
    nf = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    b3 = np.empty(3)
    for a in range(3):
        b3[a] = -f[a] / nf
    c1 = math.cos(yaw_d)
    s1 = math.sin(yaw_d)
    # b2 = b3 x b1c / |.|
    b2x = b3[1] * 0.0 - b3[2] * s1
    b2y = b3[2] * c1 - b3[0] * 0.0
    b2z = b3[0] * s1 - b3[1] * c1
    nb2 = math.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
    b2x /= nb2
    b2y /= nb2
    b2z /= nb2
    # b1 = b2 x b3
    b1x = b2y * b3[2] - b2z * b3[1]
    b1y = b2z * b3[0] - b2x * b3[2]
    b1z = b2x * b3[1] - b2y * b3[0]
    Rd = np.empty((3, 3))
    Rd[0, 0], Rd[1, 0], Rd[2, 0] = b1x, b1y, b1z
    Rd[0, 1], Rd[1, 1], Rd[2, 1] = b2x, b2y, b2z
    Rd[0, 2], Rd[1, 2], Rd[2, 2] = b3[0], b3[1], b3[2]
    rot_to_quat(Rd, q_d_out)
    R = np.empty((3, 3))
    quat_to_rot(q, R)
    return -(f[0] * R[0, 2] + f[1] * R[1, 2] + f[2] * R[2, 2])


@njit(cache=True)
def rot_to_quat(m: np.ndarray, q: np.ndarray) -> None:
    """Shepperd's method, w >= 0."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q[0], q[1], q[2], q[3] = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        q[0], q[1], q[2], q[3] = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        q[0], q[1], q[2], q[3] = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        q[0], q[1], q[2], q[3] = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sg = 1.0 if q[0] >= 0.0 else -1.0
    for i in range(4):
        q[i] = sg * q[i] / n


@njit(cache=True)
def _noisy_quat(q: np.ndarray, e: np.ndarray, out: np.ndarray) -> None:
    """out = q ⊗ [1, e/2], normalised: a small body-frame rotation of angle |e|."""
    hx, hy, hz = 0.5 * e[0], 0.5 * e[1], 0.5 * e[2]
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0] = w - x * hx - y * hy - z * hz
    out[1] = x + w * hx + y * hz - z * hy
    out[2] = y + w * hy - x * hz + z * hx
    out[3] = z + w * hz + x * hy - y * hx
    n = math.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2 + out[3] ** 2)
    for i in range(4):
        out[i] /= n


@njit(cache=True)
def run_block(
    P: np.ndarray,
    inertia: np.ndarray,
    inertia_inv: np.ndarray,
    rotor_pos: np.ndarray,
    spin: np.ndarray,
    Minv: np.ndarray,
    pts: np.ndarray,
    O: np.ndarray,
    X: np.ndarray,
    CS: np.ndarray,
    E: np.ndarray,
    C: np.ndarray,
    f_app_ned: np.ndarray,
    m_app_b: np.ndarray,
    wind_ned: np.ndarray,
    t0: float,
    dt: float,
    nsteps: int,
    att_noise: np.ndarray,
    rate_noise: np.ndarray,
    gyro_bias: np.ndarray,
    Y: np.ndarray,
    omega_cmd: np.ndarray,
    m_cmd_b: np.ndarray,
    truth: np.ndarray,
    row0: int,
    imu_acc: np.ndarray,
    cmd_hist: np.ndarray,
) -> int:
    """``nsteps`` physics steps with the control vector held, except the attitude loop's inputs: the
    autopilot's attitude and rate estimates are the truth plus the given noise at every step.

    Writes one truth row per step (``truth[row0 + k]``), adds the IMU integrals to ``imu_acc`` and the
    commanded rotor speeds to ``cmd_hist``; returns the largest sub-step count used.
    """
    n = rotor_pos.shape[0]
    qe = np.empty(4)
    inv = 1.0 / dt
    max_sub = 1
    for k in range(nsteps):
        _noisy_quat(X[X_Q : X_Q + 4], att_noise[k], qe)
        for i in range(4):
            C[C_EST_Q + i] = qe[i]
        for i in range(3):
            C[C_EST_W + i] = X[X_W + i] + gyro_bias[i] + rate_noise[k, i]
        t = t0 + k * dt
        step(P, inertia, inertia_inv, rotor_pos, spin, Minv, pts, O, X, CS, E, C, f_app_ned, m_app_b, wind_ned,
             t, dt, Y, omega_cmd, m_cmd_b)
        row = truth[row0 + k]
        row[0] = t + dt
        for i in range(13):
            row[1 + i] = X[i]
        for i in range(3):
            row[14 + i] = Y[Y_FEXT_NED + i] * inv
            row[17 + i] = Y[Y_MEXT_B + i] * inv
            row[20 + i] = Y[Y_FDRAG_NED + i] * inv
        for i in range(n):
            row[23 + i] = X[X_ROT + i]
            row[23 + n + i] = omega_cmd[i]
            cmd_hist[k, i] = omega_cmd[i]
        for i in range(3):
            imu_acc[i] += Y[Y_DV_B + i]
            imu_acc[3 + i] += Y[Y_DTHETA_B + i]
        ns = int(Y[Y_NSUB])
        if ns > max_sub:
            max_sub = ns
    return max_sub
