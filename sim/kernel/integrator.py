"""One physics step, and a block of them: the order of the kernel's parts and the integration.

``step`` runs the simulated autopilot's attitude controller and mixer (``sim.kernel.autopilot``), the
motors (exact first-order lag, saturation) and the rigid body (``sim.kernel.vehicle``) with its
contacts (``sim.kernel.contacts``), integrated by velocity-Verlet (leapfrog) sub-steps: symplectic
for the position-dependent contact forces, so a stiff impact gains no energy; the rates' second half
kick is implicit in the gyroscopic term. ``run`` runs blocks of them with the control vector held,
writes the truth rows and the IMU integrals, takes the IMU samples and the autopilot's estimates, and
runs the autopilot's position loop between the blocks while nothing needs Python.

The per-step outputs Y (``sim.kernel.layout.Y_*``) are the step's integrals (trapezoid over the sub-steps).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.extending import register_jitable

from sim.kernel.autopilot import (
    A_LAST_T,
    A_NEXT_TICK,
    A_PERIOD,
    A_TICKS,
    ATT_SCRATCH_LEN,
    C_EST_Q,
    C_EST_W,
    C_MODE,
    C_THRUST,
    MODE_IDLE,
    MODE_OFF,
    TICKS_NONE,
    attitude_control,
    mix,
    next_event_t,
    position_tick,
    tick_due,
    updates_held,
)
from sim.kernel.contacts import episode_ends, substeps_needed
from sim.kernel.layout import (
    P_MOTOR_LAG,
    P_OMEGA_MIN,
    P_TAU_DN,
    P_TAU_UP,
    X_POS,
    X_Q,
    X_ROT,
    X_VEL,
    X_W,
    Y_DTHETA_B,
    Y_DV_B,
    Y_FCONTACT,
    Y_FDRAG_NED,
    Y_FEXT_NED,
    Y_LEN,
    Y_MEXT_B,
    Y_NSUB,
)
from sim.kernel.noise import WINDOW_LEN, available, take, window_rows
from sim.kernel.packing import unpack_model, unpack_state
from sim.kernel.rotation import mat3_vec_into, noisy_quat, quat_integrate
from sim.kernel.sensors import (
    EST_MAX_ROWS,
    S_EST_ATT,
    S_EST_RATE,
    S_IMU_NOISY,
    estimate,
    estimate_plan,
    imu_sample,
    plan_rows,
)
from sim.kernel.vehicle import DERIV_SCRATCH_LEN, rigid_body_derivatives, specific_force_at_imu

STEP_SCRATCH_LEN = 36  # floats of scratch a physics step needs besides the derivatives
MAX_BLOCK_STEPS = 20  # steps in one block at most
# stream numbers a block may take: the attitude loop's two rows per step and a window refill (the estimate's;
# the IMU's)
EST_NOISE_RESERVE = 6 * MAX_BLOCK_STEPS + WINDOW_LEN
IMU_NOISE_RESERVE = WINDOW_LEN


@njit(cache=True)
def step_scratch_len(n_rotors: int) -> int:
    """Floats of scratch ``step`` needs: its own, the derivatives', the attitude controller's or the mixer's."""
    return STEP_SCRATCH_LEN + DERIV_SCRATCH_LEN + max(ATT_SCRATCH_LEN, 2 * n_rotors)


@njit(cache=True)
def _accumulate_half(Y, X, h, sf, fext, mext, fdrag, fcon):
    """One half of a sub-step's trapezoid: ``h / 2`` times the integrands at one end added into ``Y``."""
    for a in range(3):
        Y[Y_DV_B + a] += 0.5 * h * sf[a]
        Y[Y_DTHETA_B + a] += 0.5 * h * X[X_W + a]
        Y[Y_FEXT_NED + a] += 0.5 * h * fext[a]
        Y[Y_MEXT_B + a] += 0.5 * h * mext[a]
        Y[Y_FDRAG_NED + a] += 0.5 * h * fdrag[a]
        Y[Y_FCONTACT + a] += 0.5 * h * fcon[a]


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
    R: np.ndarray,
    R2: np.ndarray,
    W: np.ndarray,
) -> None:
    """Advance the world by ``dt``: attitude control, mixing, motors, dynamics, contacts.

    ``R``, ``R2`` (3x3) and ``W`` (``step_scratch_len(n_rotors)`` floats) are scratch: a step allocates
    nothing."""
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
        WA = W[STEP_SCRATCH_LEN + DERIV_SCRATCH_LEN :]
        attitude_control(P, inertia, C, m_cmd_b, R, R2, WA)
        mix(P, Minv, C[C_THRUST], m_cmd_b, omega_cmd, WA)

    for a in range(Y_LEN):
        Y[a] = 0.0
    nsub = substeps_needed(P, X, pts, O, dt, R)
    h = dt / nsub
    Y[Y_NSUB] = nsub

    acc = W[0:3]
    wdot = W[3:6]
    fext = W[6:9]
    mext = W[9:12]
    fdrag = W[12:15]
    fcon = W[15:18]
    sf = W[18:21]
    wh = W[21:24]
    Iwh = W[24:27]
    tau = W[27:30]
    we = W[30:33]
    Iwe = W[33:36]
    WD = W[STEP_SCRATCH_LEN : STEP_SCRATCH_LEN + DERIV_SCRATCH_LEN]
    rigid_body_derivatives(P, inertia, inertia_inv, rotor_pos, spin, X, pts, O, CS, E, f_app_ned, m_app_b, wind_ned,
                           t0, 0.0, False, acc, wdot, fext, mext, fdrag, fcon, R, WD)
    specific_force_at_imu(P, X, acc, wdot, sf, R)
    lag = P[P_MOTOR_LAG] > 0.5
    # the motors' exact lag factors over one sub-step (h is the same for all of them)
    tau_up = P[P_TAU_UP]
    tau_dn = P[P_TAU_DN]
    lag_up = math.exp(-h / tau_up) if tau_up > 0.0 else 0.0
    lag_dn = math.exp(-h / tau_dn) if tau_dn > 0.0 else 0.0
    t = t0
    for _s in range(nsub):
        # trapezoid accumulation, first half
        _accumulate_half(Y, X, h, sf, fext, mext, fdrag, fcon)
        # leapfrog: half kick, drift
        for a in range(3):
            X[X_VEL + a] += 0.5 * h * acc[a]
            X[X_W + a] += 0.5 * h * wdot[a]
        for a in range(3):
            X[X_POS + a] += h * X[X_VEL + a]
        quat_integrate(X[X_Q : X_Q + 4], X[X_W : X_W + 3], h)
        # motors: exact first-order lag over the sub-step
        for i in range(n):
            om = X[X_ROT + i]
            tgt = omega_cmd[i]
            if lag:
                up = tgt > om
                if (tau_up if up else tau_dn) > 0.0:
                    X[X_ROT + i] = tgt + (om - tgt) * (lag_up if up else lag_dn)
                else:
                    X[X_ROT + i] = tgt
            else:
                X[X_ROT + i] = tgt
        t = t0 + (_s + 1) * h
        # forces at the new configuration, then the second half kick
        rigid_body_derivatives(P, inertia, inertia_inv, rotor_pos, spin, X, pts, O, CS, E, f_app_ned, m_app_b,
                               wind_ned, t, h, True, acc, wdot, fext, mext, fdrag, fcon, R, WD)
        for a in range(3):
            X[X_VEL + a] += 0.5 * h * acc[a]
        # second half kick of the rates: implicit in the gyroscopic term (w_e = w_h + h/2 I^-1 (tau - w_e x I w_e)),
        # which keeps the scheme second order (an explicit one would be first order in dt)
        for a in range(3):
            wh[a] = X[X_W + a]
        mat3_vec_into(inertia, wh, Iwh)
        mat3_vec_into(inertia, wdot, tau)
        tau[0] += wh[1] * Iwh[2] - wh[2] * Iwh[1]
        tau[1] += wh[2] * Iwh[0] - wh[0] * Iwh[2]
        tau[2] += wh[0] * Iwh[1] - wh[1] * Iwh[0]
        for a in range(3):
            we[a] = wh[a] + 0.5 * h * wdot[a]
        for _it in range(3):
            mat3_vec_into(inertia, we, Iwe)
            g0 = tau[0] - (we[1] * Iwe[2] - we[2] * Iwe[1])
            g1 = tau[1] - (we[2] * Iwe[0] - we[0] * Iwe[2])
            g2 = tau[2] - (we[0] * Iwe[1] - we[1] * Iwe[0])
            for a in range(3):
                wdot[a] = inertia_inv[a, 0] * g0 + inertia_inv[a, 1] * g1 + inertia_inv[a, 2] * g2
            for a in range(3):
                we[a] = wh[a] + 0.5 * h * wdot[a]
        for a in range(3):
            X[X_W + a] = we[a]
        specific_force_at_imu(P, X, acc, wdot, sf, R)
        _accumulate_half(Y, X, h, sf, fext, mext, fdrag, fcon)


@register_jitable
def block_len(steps_per_sample: int, pending: int, i: int, dt: float, max_steps: int, wind_every: int,
              next_event_t_s: float, next_action_t_s: float) -> int:
    """Steps of the block that starts at step ``i`` (time ``i * dt``) with ``pending`` steps of the IMU sample
    done: until the sample completes, the position loop's next event, the next scenario action, the next
    wind update, at most ``max_steps`` and ``MAX_BLOCK_STEPS`` (the control vector is held in a block)."""
    if max_steps <= 1 or steps_per_sample == 1:
        return 1
    t = i * dt
    n = min(max_steps, MAX_BLOCK_STEPS, wind_every - i % wind_every)
    n = min(n, max(1, math.ceil((next_event_t_s - t) / dt - 1e-9)))
    if next_action_t_s < math.inf:
        n = min(n, max(1, math.ceil((next_action_t_s - t) / dt - 1e-9)))
    return max(1, min(steps_per_sample - pending, max(1, n)))


@register_jitable
def noise_for_block(est_src: np.ndarray, imu_src: np.ndarray) -> bool:
    """Do the noise sources hold what any block can take (the attitude loop's noise of ``MAX_BLOCK_STEPS`` and a
    window refill of each)?"""
    return available(est_src) >= EST_NOISE_RESERVE and available(imu_src) >= IMU_NOISE_RESERVE


@njit(cache=True)
def run(
    model: np.ndarray,
    state: np.ndarray,
    ap: np.ndarray,
    table: np.ndarray,
    est_src: np.ndarray,
    imu_src: np.ndarray,
    truth: np.ndarray,
    row0: int,
    cmd_hist: np.ndarray,
    step0: int,
    dt: float,
    first_len: int,
    max_steps: int,
    max_blocks: int,
    soft_max_steps: int,
    pending0: int,
    steps_per_sample: int,
    wind_every: int,
    wind_gusts: bool,
    next_action_t_s: float,
) -> tuple[int, int, int, int]:
    """Blocks of physics steps back to back from step ``step0`` (time ``step0 * dt``, as the simulator counts
    it), the first of ``first_len`` steps (the simulator ran the autopilot's update before it), at most
    ``max_blocks`` blocks and ``max_steps`` steps, and no block started after ``soft_max_steps`` (a bound on
    one call that, unlike ``max_steps``, shortens no block: the blocks are those of stepping block by
    block). Returns the steps and blocks run, the largest sub-step count used and the sub-steps run.

    Within a block the control vector is held except the attitude loop's inputs: the autopilot's attitude
    and rate estimates are the truth plus noise at every step, from ``est_src`` (``sim.kernel.noise``). At the
    end of a block the IMU sample when it completes (``pending0``: steps of it done before the call; its
    noise from ``imu_src``) and always the autopilot's estimate (its noise from ``est_src``'s window), into
    the state. Before each later block the autopilot's update runs here (``ap``: ``sim.kernel.autopilot.A_*``;
    a position-loop tick when due, the reference from the waypoint ``table``), or the call ends where Python
    has something to do: an update that needs it (``updates_held``), a wind update with gusts (every
    ``wind_every`` steps), a scenario action (at ``next_action_t_s``), a contact episode that ends, noise
    running low. ``model`` and ``state`` are the packed arrays of ``sim.kernel.packing``. Writes one truth row
    per step (``truth[row0 + k]``) and, while it has rows, the commanded rotor speeds to ``cmd_hist``."""
    P, inertia, inertia_inv, rotor_pos, spin, Minv, pts, O, S = unpack_model(model)
    (X, CS, E, C, f_app_ned, m_app_b, wind_ned, Y, omega_cmd, m_cmd_b, imu_acc, gyro_bias, accel_bias, sample,
     est) = unpack_state(model, state)
    n = rotor_pos.shape[0]
    qe = np.empty(4)
    att = np.zeros(3)
    est_rows = np.zeros((EST_MAX_ROWS, 3))
    imu_rows = np.zeros((4, 3))
    R = np.empty((3, 3))
    R2 = np.empty((3, 3))
    W = np.empty(step_scratch_len(Minv.shape[0]))
    att_sigma = S[S_EST_ATT]
    rate_sigma = S[S_EST_RATE]
    imu_noisy = S[S_IMU_NOISY] > 0.0
    ticks = int(ap[A_TICKS])
    inv = 1.0 / dt
    max_sub = 1
    total_sub = 0
    k = 0
    b = 0
    pending = pending0
    while b < max_blocks and k < max_steps and (b == 0 or k < soft_max_steps):
        i = step0 + k
        t0 = i * dt
        nb = first_len
        if b > 0:
            # would Python have anything to do at this block's start?
            if wind_gusts and i % wind_every == 0:
                break
            if next_action_t_s <= t0 + 1e-12:
                break
            ends = False
            for j in range(E.shape[0]):
                ends = ends or episode_ends(E, j, t0)
            if ends or not noise_for_block(est_src, imu_src) or not updates_held(ap, est, t0):
                break
            # the autopilot's update at t0
            ap[A_LAST_T] = t0
            if ticks != TICKS_NONE and tick_due(ap[A_NEXT_TICK], t0):
                position_tick(ap, C, table, est, t0)
            nb = block_len(steps_per_sample, pending, i, dt, max_steps - k, wind_every,
                           next_event_t(ap[A_NEXT_TICK], ap[A_PERIOD], t0), next_action_t_s)
        plan = estimate_plan(S, gyro_bias)
        # the attitude loop's noise for the block: its attitude rows, then its rate rows
        za = take(est_src, 3 * nb if att_sigma != 0.0 else 0)
        zr = take(est_src, 3 * nb if rate_sigma != 0.0 else 0)
        for s in range(nb):
            if att_sigma != 0.0:
                for a in range(3):
                    att[a] = za[3 * s + a] * att_sigma
            noisy_quat(X[X_Q : X_Q + 4], att, qe)
            for a in range(4):
                C[C_EST_Q + a] = qe[a]
            for a in range(3):
                C[C_EST_W + a] = X[X_W + a] + gyro_bias[a] + (zr[3 * s + a] * rate_sigma if rate_sigma != 0.0 else 0.0)
            t = t0 + s * dt
            step(P, inertia, inertia_inv, rotor_pos, spin, Minv, pts, O, X, CS, E, C, f_app_ned, m_app_b, wind_ned,
                 t, dt, Y, omega_cmd, m_cmd_b, R, R2, W)
            row = truth[row0 + k + s]
            row[0] = t + dt
            for a in range(13):
                row[1 + a] = X[a]
            for a in range(3):
                row[14 + a] = Y[Y_FEXT_NED + a] * inv
                row[17 + a] = Y[Y_MEXT_B + a] * inv
                row[20 + a] = Y[Y_FDRAG_NED + a] * inv
            for a in range(n):
                row[23 + a] = X[X_ROT + a]
                row[23 + n + a] = omega_cmd[a]
            if k + s < cmd_hist.shape[0]:
                for a in range(n):
                    cmd_hist[k + s, a] = omega_cmd[a]
            for a in range(3):
                imu_acc[a] += Y[Y_DV_B + a]
                imu_acc[3 + a] += Y[Y_DTHETA_B + a]
            ns = int(Y[Y_NSUB])
            total_sub += ns
            if ns > max_sub:
                max_sub = ns
        pending += nb
        if pending >= steps_per_sample:
            pending = 0
            if imu_noisy:
                window_rows(imu_src, 4, imu_rows)
            imu_sample(S, X, imu_acc, accel_bias, gyro_bias, imu_rows, sample)
        window_rows(est_src, plan_rows(plan), est_rows)
        estimate(S, X, gyro_bias, plan, est_rows, est)
        k += nb
        b += 1
    return k, b, max_sub, total_sub
