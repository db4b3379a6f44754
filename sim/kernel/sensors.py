"""The sensors' arithmetic, compiled: the IMU sample at the end of its interval (averages of the kernel's
integrals plus turn-on bias, white noise and the bias random walk) and the autopilot's state estimate
(the truth plus white noise, the attitude as a small body-frame rotation). ``sim.sensors`` holds the
models (profiles, sigmas, the noise sources); ``integrator.run`` calls these at the end of a block, so a
block costs one compiled call.

Sensor constants are a block of the packed model (``S_*``), their outputs part of the packed state.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.extending import register_jitable

from sim.kernel.layout import X_ROT
from sim.kernel.rotation import sum_squares4

# ---- sensor constants in the model
S_IMU_PERIOD = 0  # s
S_IMU_NOISY = 1  # 1: add biases, noise and the bias walk
S_IMU_RW_A = 2  # accel bias random walk per sample, m/s^2
S_IMU_RW_G = 3  # gyro bias random walk per sample, rad/s
S_IMU_SIG_STILL = 4  # 4..9 white-noise sigma per sample (accel x3, gyro x3), motors still
S_IMU_SIG_SPIN = 10  # 10..15 the same with the motors spinning (vibration added)
S_EST_POS = 16  # position noise sigma, m
S_EST_VEL = 17  # velocity noise sigma, m/s
S_EST_ATT_HALF = 18  # half the attitude noise sigma, rad
S_EST_RATE = 19  # rate noise sigma, rad/s
S_EST_ATT = 20  # attitude noise sigma, rad (the attitude loop's small rotation per step)
S_LEN = 21

ROTOR_SPINNING_RAD_S = 1.0  # above this the first rotor counts as spinning (vibration noise on)

# draw plan of an estimate: which parts take a row of noise (in this order)
EST_POS = 1
EST_VEL = 2
EST_ATT = 4
EST_RATES = 8
EST_MAX_ROWS = 4  # rows of noise an estimate takes at most


@register_jitable
def estimate_plan(S: np.ndarray, gyro_bias: np.ndarray) -> int:
    """Which parts of the next estimate take a row of noise (``EST_*``): those with a nonzero sigma; the rates
    also when the gyro has a bias (which they then carry)."""
    plan = EST_POS if S[S_EST_POS] != 0.0 else 0
    if S[S_EST_VEL] != 0.0:
        plan |= EST_VEL
    if S[S_EST_ATT] != 0.0:
        plan |= EST_ATT
    if S[S_EST_RATE] != 0.0 or gyro_bias[0] != 0.0 or gyro_bias[1] != 0.0 or gyro_bias[2] != 0.0:
        plan |= EST_RATES
    return plan


@register_jitable
def plan_rows(plan: int) -> int:
    """Rows of noise an estimate with draw plan ``plan`` takes."""
    return (plan & EST_POS) + ((plan & EST_VEL) >> 1) + ((plan & EST_ATT) >> 2) + ((plan & EST_RATES) >> 3)


@njit(cache=True)
def imu_sample(S: np.ndarray, X: np.ndarray, acc6: np.ndarray, accel_bias: np.ndarray, gyro_bias: np.ndarray,
               noise: np.ndarray, out6: np.ndarray) -> None:
    """The completed sample (accel 0:3, gyro 3:6) into ``out6``; resets ``acc6``. ``noise`` rows: accel
    noise, gyro noise, accel bias step, gyro bias step (used only for a noisy profile)."""
    period = S[S_IMU_PERIOD]
    for i in range(6):
        out6[i] = acc6[i] / period
        acc6[i] = 0.0
    if S[S_IMU_NOISY] <= 0.0:
        return
    sig = S_IMU_SIG_SPIN if X[X_ROT] > ROTOR_SPINNING_RAD_S else S_IMU_SIG_STILL
    for i in range(3):
        out6[i] += accel_bias[i]
        out6[3 + i] += gyro_bias[i]
    for i in range(3):
        out6[i] += S[sig + i] * noise[0, i]
        out6[3 + i] += S[sig + 3 + i] * noise[1, i]
    rw_a = S[S_IMU_RW_A]
    rw_g = S[S_IMU_RW_G]
    for i in range(3):
        accel_bias[i] = accel_bias[i] + rw_a * noise[2, i]
        gyro_bias[i] = gyro_bias[i] + rw_g * noise[3, i]


@register_jitable
def estimate(S: np.ndarray, X: np.ndarray, gyro_bias: np.ndarray, plan: int, noise: np.ndarray,
             out13: np.ndarray) -> None:
    """The autopilot's estimate of position, velocity, attitude and rates into ``out13`` (X's layout).
    ``plan``: the ``EST_*`` parts that take a row of ``noise`` (in that order); the others are the truth
    (the rates with the gyro bias when they draw). Compiled into the kernel's block; the simulator's first
    estimate runs it as Python (the same arithmetic)."""
    k = 0
    if plan & EST_POS:
        for i in range(3):
            out13[i] = X[i] + S[S_EST_POS] * noise[k, i]
        k += 1
    else:
        for i in range(3):
            out13[i] = X[i]
    if plan & EST_VEL:
        for i in range(3):
            out13[3 + i] = X[3 + i] + S[S_EST_VEL] * noise[k, i]
        k += 1
    else:
        for i in range(3):
            out13[3 + i] = X[3 + i]
    if plan & EST_ATT:
        h = S[S_EST_ATT_HALF]
        e0 = noise[k, 0] * h
        e1 = noise[k, 1] * h
        e2 = noise[k, 2] * h
        k += 1
        w, x, y, z = X[6], X[7], X[8], X[9]
        r = out13[6:10]
        # q ⊗ [1, e] (small body-frame rotation), renormalised
        r[0] = w - x * e0 - y * e1 - z * e2
        r[1] = x + w * e0 + y * e2 - z * e1
        r[2] = y + w * e1 - x * e2 + z * e0
        r[3] = z + w * e2 + x * e1 - y * e0
        nrm = math.sqrt(sum_squares4(r))
        for i in range(4):
            r[i] = r[i] / nrm
    else:
        for i in range(4):
            out13[6 + i] = X[6 + i]
    if plan & EST_RATES:
        for i in range(3):
            out13[10 + i] = X[10 + i] + gyro_bias[i] + S[S_EST_RATE] * noise[k, i]
    else:
        for i in range(3):
            out13[10 + i] = X[10 + i]
