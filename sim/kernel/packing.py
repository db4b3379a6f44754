"""The kernel's arrays packed into two contiguous float64 arrays: the *model* (what a run never changes:
the parameter vector, inertia, rotors, mixer, contact points, obstacles, the sensors' constants) and the
*state* (what the kernel and the simulator write: the vehicle state, friction anchors, contact episodes,
the control vector, the applied wrench and wind, the step outputs, the commands, the IMU accumulator and
biases, the last IMU sample and the autopilot's last estimate).

A compiled call then takes two arrays instead of twenty: numba's dispatch checks every argument's
type, about 0.13 µs per array, which at one call per 1 kHz IMU sample was a tenth of the step.

The model starts with a header (rotors, contact points, obstacles); the offsets of every part follow
from it. The functions here are ``register_jitable``: compiled into the kernel, and plain Python (numpy
views) for the simulator, with no compiled signature of their own to load at start-up.
"""

from __future__ import annotations

import numpy as np
from numba.extending import register_jitable

from sim.kernel.autopilot import C_LEN
from sim.kernel.contacts import E_LEN, O_LEN
from sim.kernel.layout import P_LEN, X_ROT, Y_LEN
from sim.kernel.sensors import S_LEN

M_N_ROTORS = 0
M_N_POINTS = 1
M_N_OBSTACLES = 2
M_HEADER_LEN = 3
CS_LEN = 4  # per contact point and obstacle: in contact (1/0), friction anchor (NED)
IMU_ACC_LEN = 6  # integrals of specific force (0:3) and body rate (3:6) over the IMU sample so far
EST_LEN = 13  # the autopilot's estimate: position, velocity, quaternion, rates (X's first 13 entries)


@register_jitable
def model_offsets(n_rot: int, n_pts: int, n_obs: int) -> tuple[int, int, int, int, int, int, int, int, int, int]:
    """Offsets of P, inertia, its inverse, rotor positions, spins, mixer, contact points, obstacles, sensor
    constants; length."""
    o_p = M_HEADER_LEN
    o_i = o_p + P_LEN
    o_iinv = o_i + 9
    o_rot = o_iinv + 9
    o_spin = o_rot + 3 * n_rot
    o_minv = o_spin + n_rot
    o_pts = o_minv + 4 * n_rot
    o_obs = o_pts + 3 * n_pts
    o_sens = o_obs + O_LEN * n_obs
    end = o_sens + S_LEN
    return o_p, o_i, o_iinv, o_rot, o_spin, o_minv, o_pts, o_obs, o_sens, end


@register_jitable
def state_offsets(
    n_rot: int, n_pts: int, n_obs: int
) -> tuple[int, int, int, int, int, int, int, int, int, int, int, int, int, int, int, int]:
    """Offsets of X, friction anchors, episodes, C, applied force, applied torque, wind, Y, rotor commands,
    commanded torque, IMU accumulator, gyro bias, accel bias, IMU sample, estimate; length."""
    o_x = 0
    o_cs = o_x + X_ROT + n_rot
    o_e = o_cs + CS_LEN * n_pts * n_obs
    o_c = o_e + E_LEN * n_obs
    o_fapp = o_c + C_LEN
    o_mapp = o_fapp + 3
    o_wind = o_mapp + 3
    o_y = o_wind + 3
    o_wcmd = o_y + Y_LEN
    o_mcmd = o_wcmd + n_rot
    o_imu = o_mcmd + 3
    o_bias = o_imu + IMU_ACC_LEN
    o_abias = o_bias + 3
    o_sample = o_abias + 3
    o_est = o_sample + 6
    end = o_est + EST_LEN
    return (o_x, o_cs, o_e, o_c, o_fapp, o_mapp, o_wind, o_y, o_wcmd, o_mcmd, o_imu, o_bias, o_abias, o_sample, o_est,
            end)


@register_jitable
def unpack_model(model: np.ndarray):  # type: ignore[no-untyped-def]
    """Views of the model: P, inertia, inertia_inv, rotor_pos, spin, Minv, pts, O, S."""
    n_rot = int(model[M_N_ROTORS])
    n_pts = int(model[M_N_POINTS])
    n_obs = int(model[M_N_OBSTACLES])
    o_p, o_i, o_iinv, o_rot, o_spin, o_minv, o_pts, o_obs, o_sens, end = model_offsets(n_rot, n_pts, n_obs)
    return (model[o_p:o_i], model[o_i:o_iinv].reshape((3, 3)), model[o_iinv:o_rot].reshape((3, 3)),
            model[o_rot:o_spin].reshape((n_rot, 3)), model[o_spin:o_minv], model[o_minv:o_pts].reshape((n_rot, 4)),
            model[o_pts:o_obs].reshape((n_pts, 3)), model[o_obs:o_sens].reshape((n_obs, O_LEN)), model[o_sens:end])


@register_jitable
def unpack_state(model: np.ndarray, state: np.ndarray):  # type: ignore[no-untyped-def]
    """Views of the state: X, CS, E, C, f_app_ned, m_app_b, wind_ned, Y, omega_cmd, m_cmd_b, imu_acc, gyro_bias,
    accel_bias, imu_sample, estimate."""
    n_rot = int(model[M_N_ROTORS])
    n_pts = int(model[M_N_POINTS])
    n_obs = int(model[M_N_OBSTACLES])
    (o_x, o_cs, o_e, o_c, o_fapp, o_mapp, o_wind, o_y, o_wcmd, o_mcmd, o_imu, o_bias, o_abias, o_sample, o_est,
     end) = state_offsets(n_rot, n_pts, n_obs)
    return (state[o_x:o_cs], state[o_cs:o_e].reshape((n_pts, n_obs, CS_LEN)), state[o_e:o_c].reshape((n_obs, E_LEN)),
            state[o_c:o_fapp], state[o_fapp:o_mapp], state[o_mapp:o_wind], state[o_wind:o_y], state[o_y:o_wcmd],
            state[o_wcmd:o_mcmd], state[o_mcmd:o_imu], state[o_imu:o_bias], state[o_bias:o_abias],
            state[o_abias:o_sample], state[o_sample:o_est], state[o_est:end])
