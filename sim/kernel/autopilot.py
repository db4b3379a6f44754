"""The simulated autopilot's compiled controllers: the attitude controller (paper (6)) that runs at
every physics step on the autopilot's *estimated* attitude and rates, the mixer (allocation inverse
with yaw given up first when a motor saturates), and the position controller (5) with its tilt limit
and attitude extraction that ``sim.autopilot.Autopilot`` calls at its position-loop rate.

The control vector C is what the Python autopilot hands the physics for a block of steps. The
autopilot's position loop A (``A_*``) is what the kernel needs to run the position loop's ticks itself
over many blocks (``position_tick``, when ``sim.autopilot.Autopilot.kernel_ticks`` allows it): the gains,
the reference, the next tick's time and the last command; the Python autopilot reads it back.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.extending import register_jitable

from sim.kernel.layout import P_ATT_C, P_KW, P_OMEGA_MAX, P_OMEGA_MIN
from sim.kernel.reference import REF_ACC, REF_POS, REF_VEL, REF_YAW, reference_sample
from sim.kernel.rotation import mat3_vec_into, quat_to_rot, rot_to_quat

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

# ---- the position loop's state A (the kernel runs its ticks between two calls from Python)
A_TICKS = 0  # see TICKS_*
A_HELD_UNTIL = 1  # TICKS_NONE: the autopilot's updates change nothing before this time, s
A_NEXT_TICK = 2  # time of the next position-loop tick, s
A_PERIOD = 3  # position-loop period, s
A_MASS = 4  # kg
A_G = 5  # gravity, m/s^2
A_KP = 6  # 6..8 position gains, 1/s^2
A_KD = 9  # 9..11 velocity gains, 1/s
A_TILT_MAX = 12  # rad
A_THRUST_MAX = 13  # N
A_DETECT_THRUST = 14  # TICKS_HOLD: the land detector is idle at or above this thrust, N ...
A_DETECT_Z = 15  # ... or with the estimate above (NED z below) this, m
A_THRUST = 16  # the last commanded collective thrust, N
A_LAST_T = 17  # time of the last update, s
A_QD = 18  # 18..21 the last desired attitude
A_REF = 22  # 22..31 the reference (sim.kernel.reference.REF_*: position, velocity, acceleration NED, yaw)
A_LEN = 32

TICKS_NONE = 0  # the kernel runs no tick: it stops where the autopilot's updates would do something
TICKS_MISSION = 1  # flying a mission: the reference is sampled at every tick
TICKS_HOLD = 2  # holding a fixed reference; the kernel stops where the land detector could count

# ---- the simulated autopilot's position controller (5)
# Lowest upward force it asks for, a fraction of the weight (PX4's MPC_THR_MIN is of this order): it keeps
# attitude authority in a fast descent. The companion's envelope uses its own, higher floor
# (EnvelopeParams.thrust_min_frac 0.15); tests/unit/test_position_law_agreement.py checks that the two laws
# agree with the floors and the tilt limits set alike.
POS_THRUST_MIN_FRAC = 0.1


ATT_SCRATCH_LEN = 9  # floats of scratch attitude_control needs (besides two 3x3)


@njit(cache=True)
def _half_attitude_error(Rd: np.ndarray, R: np.ndarray, i: int, j: int) -> float:
    """``E[i, j] / 2`` with E = R_d^T R - R^T R_d (one entry, without forming E)."""
    a = 0.0
    b = 0.0
    for k in range(3):
        a += Rd[k, i] * R[k, j]
        b += R[k, i] * Rd[k, j]
    return 0.5 * (a - b)


@njit(cache=True)
def attitude_control(
    P: np.ndarray, inertia: np.ndarray, C: np.ndarray, m_out: np.ndarray, R: np.ndarray, Rd: np.ndarray,
    W: np.ndarray
) -> None:
    """Paper (6): m_b = I(-K_w w - c e) + w x (I w), e = 1/2 vee(R_d^T R - R^T R_d).

    ``R``, ``Rd`` (3x3) and ``W`` (``ATT_SCRATCH_LEN``) are scratch."""
    quat_to_rot(C[C_EST_Q : C_EST_Q + 4], R)
    w = C[C_EST_W : C_EST_W + 3]
    e0 = 0.0
    e1 = 0.0
    e2 = 0.0
    mode = int(C[C_MODE])
    wr0 = 0.0
    wr1 = 0.0
    wr2 = 0.0
    if mode == MODE_ATTITUDE:
        quat_to_rot(C[C_QD : C_QD + 4], Rd)
        # the three entries of E = R_d^T R - R^T R_d that vee() takes: E[2, 1], E[0, 2], E[1, 0]
        e0 = _half_attitude_error(Rd, R, 2, 1)
        e1 = _half_attitude_error(Rd, R, 0, 2)
        e2 = _half_attitude_error(Rd, R, 1, 0)
    else:
        wr0 = C[C_WD]
        wr1 = C[C_WD + 1]
        wr2 = C[C_WD + 2]
    c = P[P_ATT_C] if mode == MODE_ATTITUDE else 0.0
    alpha = W[0:3]
    alpha[0] = -P[P_KW] * (w[0] - wr0) - c * e0
    alpha[1] = -P[P_KW + 1] * (w[1] - wr1) - c * e1
    alpha[2] = -P[P_KW + 2] * (w[2] - wr2) - c * e2
    Iw = W[3:6]
    Ia = W[6:9]
    mat3_vec_into(inertia, w, Iw)
    mat3_vec_into(inertia, alpha, Ia)
    m_out[0] = Ia[0] + (w[1] * Iw[2] - w[2] * Iw[1])
    m_out[1] = Ia[1] + (w[2] * Iw[0] - w[0] * Iw[2])
    m_out[2] = Ia[2] + (w[0] * Iw[1] - w[1] * Iw[0])


@njit(cache=True)
def mix(P: np.ndarray, Minv: np.ndarray, thrust_n: float, m_b: np.ndarray, omega_cmd: np.ndarray,
        W: np.ndarray) -> None:
    """u = Minv [T, m_x, m_y, m_z], yaw given up first when a motor saturates, then clamped (``W``: scratch
    of two floats per rotor)."""
    n = Minv.shape[0]
    umin = P[P_OMEGA_MIN] ** 2
    umax = P[P_OMEGA_MAX] ** 2
    base = W[0:n]
    yaw = W[n : 2 * n]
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


@register_jitable
def next_tick_t(next_tick_s: float, period_s: float, t_s: float) -> float:
    """The position loop's next tick after the one due at ``next_tick_s`` runs at ``t_s``: one period on (the
    loop's rate stays exact when its period is not a whole number of physics steps), or one period after
    ``t_s`` when the loop fell behind."""
    nxt = next_tick_s + period_s
    if nxt <= t_s + 1e-12:
        nxt = t_s + period_s
    return nxt


@register_jitable
def tick_due(next_tick_s: float, t_s: float) -> bool:
    """Is the position loop's tick due at ``t_s``?"""
    return t_s + 1e-12 >= next_tick_s


@register_jitable
def next_event_t(next_tick_s: float, period_s: float, t_s: float) -> float:
    """The first time after ``t_s`` at which the position loop needs to run."""
    return next_tick_s if next_tick_s > t_s + 1e-9 else t_s + period_s


@register_jitable
def clamp_thrust(thrust_n: float, thrust_max_n: float) -> float:
    return min(max(thrust_n, 0.0), thrust_max_n)


@njit(cache=True)
def position_tick(A: np.ndarray, C: np.ndarray, table: np.ndarray, est: np.ndarray, t_s: float) -> None:
    """One tick of the position loop at ``t_s`` on the estimate ``est`` (X's layout), flying (TICKS_MISSION or
    TICKS_HOLD): the reference (sampled from the waypoint ``table`` in a mission), the position law (5), the
    thrust limits; the command into A and the control vector."""
    A[A_NEXT_TICK] = next_tick_t(A[A_NEXT_TICK], A[A_PERIOD], t_s)
    ref = A[A_REF : A_REF + REF_YAW + 1]
    if int(A[A_TICKS]) == TICKS_MISSION:
        reference_sample(table, t_s, ref)
    T = position_control(A[A_MASS], A[A_G], A[A_KP : A_KP + 3], A[A_KD : A_KD + 3], A[A_TILT_MAX], ref[REF_YAW],
                         ref[REF_POS : REF_POS + 3], ref[REF_VEL : REF_VEL + 3], ref[REF_ACC : REF_ACC + 3],
                         est[0:3], est[3:6], est[6:10], A[A_QD : A_QD + 4])
    A[A_THRUST] = clamp_thrust(T, A[A_THRUST_MAX])
    C[C_MODE] = MODE_ATTITUDE
    for i in range(4):
        C[C_QD + i] = A[A_QD + i]
    C[C_THRUST] = A[A_THRUST]


@register_jitable
def land_detector_idle(thrust_n: float, detect_thrust_n: float, z_ned_m: float, clear_z_ned_m: float) -> bool:
    """Can the land detector not start counting before the next update: the commanded thrust at or above its
    threshold, or the estimate clear above the ground (NED z below ``clear_z_ned_m``)?"""
    return thrust_n >= detect_thrust_n or z_ned_m < clear_z_ned_m


@register_jitable
def updates_held(A: np.ndarray, est: np.ndarray, t_s: float) -> bool:
    """May the kernel run the autopilot's update at ``t_s`` itself (a tick when due, or nothing)? Not when
    the update would need Python: past ``A_HELD_UNTIL`` without ticks, or holding where the land detector
    could count (``sim.autopilot.Autopilot.held_until_s``)."""
    ticks = int(A[A_TICKS])
    if ticks == TICKS_NONE:
        return t_s + 1e-12 < A[A_HELD_UNTIL]
    if ticks == TICKS_HOLD:
        return land_detector_idle(A[A_THRUST], A[A_DETECT_THRUST], est[2], A[A_DETECT_Z])
    return True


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
