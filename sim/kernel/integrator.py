"""One physics step, and a block of them: the order of the kernel's parts and the integration.

``step`` runs the simulated autopilot's attitude controller and mixer (``sim.kernel.autopilot``), the
motors (exact first-order lag, saturation) and the rigid body (``sim.kernel.vehicle``) with its
contacts (``sim.kernel.contacts``), integrated by velocity-Verlet (leapfrog) sub-steps: symplectic
for the position-dependent contact forces, so a stiff impact gains no energy; the rates' second half
kick is implicit in the gyroscopic term. ``run_blocks`` runs blocks of them with the control vector
held and writes the truth rows and the IMU integrals.

The per-step outputs Y (``sim.kernel.layout.Y_*``) are the step's integrals (trapezoid over the sub-steps).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim.kernel.autopilot import (
    ATT_SCRATCH_LEN,
    C_EST_Q,
    C_EST_W,
    C_MODE,
    C_THRUST,
    MODE_IDLE,
    MODE_OFF,
    attitude_control,
    mix,
)
from sim.kernel.contacts import substeps_needed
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
from sim.kernel.packing import unpack_model, unpack_state
from sim.kernel.rotation import mat3_vec_into, noisy_quat, quat_integrate
from sim.kernel.sensors import estimate, imu_sample
from sim.kernel.vehicle import DERIV_SCRATCH_LEN, rigid_body_derivatives, specific_force_at_imu

TAIL_IMU_SAMPLE = 16  # a block's tail: the IMU sample completes with this block
TAIL_EST_PLAN = 15  # a block's tail: the estimate's draw plan (sim.kernel.sensors.EST_*)
STEP_SCRATCH_LEN = 36  # floats of scratch a physics step needs besides the derivatives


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


@njit(cache=True)
def _steps_and_tail(P, inertia, inertia_inv, rotor_pos, spin, Minv, pts, O, S, X, CS, E, C, f_app_ned,
                    m_app_b, wind_ned, Y, omega_cmd, m_cmd_b, imu_acc, gyro_bias, accel_bias, sample, est,
                    t0, dt, nsteps, att_noise, rate_noise, truth, row0, cmd_hist, imu_noise, est_noise, tail,
                    qe, R, R2, W) -> int:
    """One block (see :func:`run_blocks`) on the unpacked views; returns the largest sub-step count."""
    n = rotor_pos.shape[0]
    inv = 1.0 / dt
    max_sub = 1
    for k in range(nsteps):
        noisy_quat(X[X_Q : X_Q + 4], att_noise[k], qe)
        for i in range(4):
            C[C_EST_Q + i] = qe[i]
        for i in range(3):
            C[C_EST_W + i] = X[X_W + i] + gyro_bias[i] + rate_noise[k, i]
        t = t0 + k * dt
        step(P, inertia, inertia_inv, rotor_pos, spin, Minv, pts, O, X, CS, E, C, f_app_ned, m_app_b, wind_ned,
             t, dt, Y, omega_cmd, m_cmd_b, R, R2, W)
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
    if tail & TAIL_IMU_SAMPLE:
        imu_sample(S, X, imu_acc, accel_bias, gyro_bias, imu_noise, sample)
    estimate(S, X, gyro_bias, tail & TAIL_EST_PLAN, est_noise, est)
    return max_sub


@njit(cache=True)
def run_blocks(
    model: np.ndarray,
    state: np.ndarray,
    step0: int,
    dt: float,
    block_steps: np.ndarray,
    att_noise: np.ndarray,
    rate_noise: np.ndarray,
    truth: np.ndarray,
    row0: int,
    cmd_hist: np.ndarray,
    imu_noise: np.ndarray,
    est_noise: np.ndarray,
    tails: np.ndarray,
    est_rows: int,
) -> int:
    """Blocks of physics steps back to back, the first starting at step ``step0`` (time ``step0 * dt``, as
    the simulator counts it), with the control vector held: block ``b`` has ``block_steps[b]`` steps.

    Within a block the control vector is held except the attitude loop's inputs: the autopilot's attitude
    and rate estimates are the truth plus the given noise at every step (``att_noise``, ``rate_noise``: one
    row per step, the blocks' rows one after the other). ``model`` and ``state`` are the packed arrays of
    ``sim.kernel.packing``. Writes one truth row per step (``truth[row0 + k]``), adds the IMU integrals to
    the state's IMU accumulator and the commanded rotor speeds to ``cmd_hist``. At the end of block ``b``,
    with ``TAIL_IMU_SAMPLE`` in ``tails[b]``, the IMU sample into the state's sample (4 rows of
    ``imu_noise`` per sample taken), and always the autopilot's estimate with the draw plan in the low
    bits of ``tails[b]`` (``sim.kernel.sensors.EST_*``; ``est_rows`` rows of ``est_noise`` per block). The
    state keeps the last sample and estimate. Returns the largest sub-step count used."""
    P, inertia, inertia_inv, rotor_pos, spin, Minv, pts, O, S = unpack_model(model)
    (X, CS, E, C, f_app_ned, m_app_b, wind_ned, Y, omega_cmd, m_cmd_b, imu_acc, gyro_bias, accel_bias, sample,
     est) = unpack_state(model, state)
    qe = np.empty(4)
    R = np.empty((3, 3))
    R2 = np.empty((3, 3))
    W = np.empty(step_scratch_len(Minv.shape[0]))
    max_sub = 1
    k0 = 0
    i_imu = 0
    for b in range(block_steps.shape[0]):
        nb = block_steps[b]
        tail = tails[b]
        ni = 4 if tail & TAIL_IMU_SAMPLE else 0
        ms = _steps_and_tail(P, inertia, inertia_inv, rotor_pos, spin, Minv, pts, O, S, X, CS, E, C, f_app_ned,
                             m_app_b, wind_ned, Y, omega_cmd, m_cmd_b, imu_acc, gyro_bias, accel_bias, sample, est,
                             (step0 + k0) * dt, dt, nb, att_noise[k0 : k0 + nb], rate_noise[k0 : k0 + nb], truth,
                             row0 + k0, cmd_hist[k0 : k0 + nb], imu_noise[i_imu : i_imu + ni],
                             est_noise[b * est_rows : (b + 1) * est_rows], tail, qe, R, R2, W)
        if ms > max_sub:
            max_sub = ms
        k0 += nb
        i_imu += ni
    return max_sub
