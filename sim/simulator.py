"""The simulator: the world, the vehicle, its sensors and its autopilot, stepped
at the physics rate, with a ground-truth record.

One ``Simulator`` is driven by every user: ``companion sim`` (headless, truth
files), the MAVLink endpoint (``sim.mavlink``), and ``companion evaluate``
(in-process, the companion's pipeline fed sample by sample).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.config.vehicle import load_vehicle
from companion.core import rotor_map
from companion.core.frames import G_M_S2, euler_to_quat, quat_to_rot
from companion.core.vehicle import VehicleParams
from sim.autopilot import Autopilot, EstimatedState, FlightMode
from sim.kernel import autopilot as autopilot_kernel
from sim.kernel import contacts, integrator, layout, packing
from sim.kernel import sensors as sensors_kernel
from sim.materials import Material, material
from sim.scenario import ActionKind, InitialState, Scenario
from sim.sensors import IMU_PROFILES, EstimateModel, ImuModel
from sim.trajectory import WaypointTrajectory
from sim.truth import TRUTH_COLUMNS, ContactEpisode, TruthRecorder
from sim.wind import WindModel

log = logging.getLogger(__name__)

WIND_RATE_HZ = 100.0
# added to the contact points' reach when a plane is skipped as out of it: far more than the rounding of a
# point's distance (~1e-16 of the positions), far less than any penetration
CONTACT_REACH_MARGIN_M = 1e-6
MAX_CALL_STEPS = 2000  # one compiled call starts no block after this many steps (nothing needing Python)


@dataclass(frozen=True, slots=True)
class SimImuSample:
    t_s: float
    accel_b: np.ndarray
    gyro_b: np.ndarray


class Simulator:
    def __init__(self, scenario: Scenario, *, seed: int | None = None, vehicle: VehicleParams | None = None,
                 record_truth: bool = True) -> None:
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else seed
        self.vehicle = vehicle if vehicle is not None else load_vehicle(scenario.vehicle)
        v = self.vehicle
        ph = scenario.physics
        self.dt_s = 1.0 / ph.rate_hz
        self.step_index = 0
        rng_imu, rng_est, rng_wind = (np.random.default_rng(s) for s in np.random.SeedSequence(self.seed).spawn(3))

        # ---- kernel parameters
        P = np.zeros(layout.P_LEN)
        P[layout.P_MASS] = v.mass_kg
        P[layout.P_G] = G_M_S2 if ph.gravity else 0.0
        P[layout.P_KF] = v.k_f
        P[layout.P_KM] = v.k_m
        P[layout.P_TAU_UP] = v.tau_up_s
        P[layout.P_TAU_DN] = v.tau_down_s
        P[layout.P_MOTOR_LAG] = 1.0 if ph.motor_lag else 0.0
        P[layout.P_THRUST_SCALE] = ph.thrust_scale
        P[layout.P_DRAG : layout.P_DRAG + 3] = v.drag_lin_b
        P[layout.P_ROTOR_DRAG] = v.rotor_drag_coeff
        if v.drag_cp_b is not None:
            P[layout.P_CP : layout.P_CP + 3] = v.drag_cp_b
        P[layout.P_OMEGA_MIN] = v.omega_min_rad_s
        P[layout.P_OMEGA_MAX] = v.omega_max_rad_s
        g = scenario.autopilot
        P[layout.P_ATT_C] = g.att_c
        P[layout.P_KW : layout.P_KW + 3] = g.att_kw
        P[layout.P_IMU : layout.P_IMU + 3] = v.imu_pos_b
        P[layout.P_MAX_SUB] = ph.max_substeps
        self.P = P
        self.inertia = np.ascontiguousarray(v.inertia_kg_m2, dtype=float)
        self.inertia_inv = np.linalg.inv(self.inertia)
        self.rotor_pos = np.ascontiguousarray(v.rotor_pos_b, dtype=float)
        self.spin = np.ascontiguousarray(v.rotor_spin, dtype=float)
        B = v.allocation_matrix()
        A = np.vstack([-B[2], B[3], B[4], B[5]]) * 1.0  # [T, m_x, m_y, m_z] = A u
        self.Minv = np.ascontiguousarray(np.linalg.pinv(A))
        self.pts = np.ascontiguousarray(v.contact_points_b, dtype=float)
        P[layout.P_REACH] = float(np.linalg.norm(self.pts, axis=1).max(initial=0.0)) + CONTACT_REACH_MARGIN_M

        # ---- world: ground first, then the scenario's obstacles
        self.obstacle_names = ["ground"]
        rows = [self._plane_row([0.0, 0.0, 0.0], [0.0, 0.0, -1.0], scenario.ground_material)]
        for ob in scenario.obstacles:
            self.obstacle_names.append(ob.name)
            if ob.type == "plane":
                assert ob.point_ned_m is not None and ob.normal_ned is not None
                rows.append(self._plane_row(ob.point_ned_m, ob.normal_ned, ob.material))
            else:
                assert ob.center_ned_m is not None and ob.size_m is not None
                rows.append(self._box_row(ob.center_ned_m, ob.size_m, ob.yaw_deg, ob.material))
            if ob.friction is not None:
                rows[-1][contacts.O_MU] = ob.friction
        self.O = np.ascontiguousarray(np.array(rows))
        self.CS = np.zeros((self.pts.shape[0], self.O.shape[0], 4))
        self.E = np.zeros((self.O.shape[0], contacts.E_LEN))

        # ---- state
        n = v.n_rotors
        self.X = np.zeros(layout.X_ROT + n)
        ini = scenario.initial
        q0 = euler_to_quat(0.0, 0.0, math.radians(ini.yaw_deg))
        self.X[layout.X_Q : layout.X_Q + 4] = q0
        self.X[layout.X_VEL : layout.X_VEL + 3] = ini.vel_ned_m_s
        pos = np.array(ini.pos_ned_m, dtype=float)
        if ini.state is InitialState.LANDED:
            pos[2] = self._resting_z(scenario.ground_material)
            self.X[layout.X_VEL : layout.X_VEL + 3] = 0.0
        self.X[layout.X_POS : layout.X_POS + 3] = pos
        self.C = np.zeros(autopilot_kernel.C_LEN)
        self.C[autopilot_kernel.C_QD] = 1.0
        self.Y = np.zeros(layout.Y_LEN)
        self.omega_cmd = np.zeros(n)
        self.m_cmd_b = np.zeros(3)
        self.f_app_ned = np.zeros(3)
        self.m_app_b = np.zeros(3)

        # ---- sensors, wind, autopilot
        profile = IMU_PROFILES[scenario.imu.profile]
        self.imu = ImuModel(profile, scenario.imu.rate_hz, self.dt_s, rng_imu)
        self.estimate_model = EstimateModel(profile, scenario.estimate, self.dt_s, rng_est)
        self.wind = WindModel(scenario.wind, 1.0 / WIND_RATE_HZ, rng_wind)
        self._wind_every = max(1, round(1.0 / (WIND_RATE_HZ * self.dt_s)))
        self.wind_ned = self.wind.mean_ned.copy()
        self._pack()
        self._est_rows = np.zeros((sensors_kernel.EST_MAX_ROWS, 3))  # the estimate's noise rows, for _estimate
        self.trajectory = WaypointTrajectory(scenario.reference.waypoints, scenario.reference.yaw_deg)
        self.autopilot = Autopilot(v, scenario.autopilot, self.trajectory)
        self.est = self._estimate()
        if ini.state is InitialState.HOVER:
            self.autopilot.set_hover_state(self.est)
            w_h = v.omega_hover_rad_s / math.sqrt(ph.thrust_scale)
            self.X[layout.X_ROT : layout.X_ROT + n] = w_h
            if not self.trajectory.empty and scenario.autostart:
                self.autopilot.mode = FlightMode.MISSION
        self._actions = sorted(scenario.reference.actions, key=lambda a: a.t_s) if scenario.autostart else []
        self._next_action = 0

        self.truth = TruthRecorder(n, capacity=int(scenario.duration_s / self.dt_s) + 2) if record_truth else None
        self.episodes: list[ContactEpisode] = []
        self.imu_listeners: list[Callable[[SimImuSample], None]] = []
        self.episode_listeners: list[Callable[[ContactEpisode], None]] = []
        self.pre_step_hooks: list[Callable[[Simulator], None]] = []  # before every step (forces 1-step blocks)
        self.step_listeners: list[Callable[[float, np.ndarray], None]] = []  # (t_start, omega_cmd) per step
        self._cmd_hist = np.zeros((integrator.MAX_BLOCK_STEPS, v.n_rotors))  # per step of a block (step listeners)
        self._scratch: np.ndarray | None = None
        self.last_imu: SimImuSample | None = None
        self.max_substeps_used = 1

    def _pack(self) -> None:
        """Move the kernel's arrays into the two packed arrays (``sim.kernel.packing``) and keep views of
        them under the same names: the kernel is then called with two arrays instead of twenty."""
        n_rot, n_pts, n_obs = self.rotor_pos.shape[0], self.pts.shape[0], self.O.shape[0]
        self.model = np.zeros(packing.model_offsets(n_rot, n_pts, n_obs)[-1])
        self.model[packing.M_N_ROTORS] = n_rot
        self.model[packing.M_N_POINTS] = n_pts
        self.model[packing.M_N_OBSTACLES] = n_obs
        *views, self._sensor_constants = packing.unpack_model(self.model)
        for view, a in zip(views, (self.P, self.inertia, self.inertia_inv, self.rotor_pos, self.spin, self.Minv,
                                   self.pts, self.O), strict=True):
            view[...] = a
        self.P, self.inertia, self.inertia_inv, self.rotor_pos, self.spin, self.Minv, self.pts, self.O = views
        self.imu.kernel_constants(self._sensor_constants)
        self.estimate_model.kernel_constants(self._sensor_constants)
        self.state = np.zeros(packing.state_offsets(n_rot, n_pts, n_obs)[-1])
        *views, acc6, gyro_bias, accel_bias, self._imu_sample, self._est = packing.unpack_state(self.model, self.state)
        for view, a in zip(views, (self.X, self.CS, self.E, self.C, self.f_app_ned, self.m_app_b, self.wind_ned,
                                   self.Y, self.omega_cmd, self.m_cmd_b), strict=True):
            view[...] = a
        self.X, self.CS, self.E, self.C, self.f_app_ned, self.m_app_b, self.wind_ned, self.Y, self.omega_cmd, \
            self.m_cmd_b = views
        self.imu.use_buffers(acc6, gyro_bias, accel_bias)

    # ----------------------------------------------------------------- world rows
    @staticmethod
    def _material_into(r: np.ndarray, m: Material) -> None:
        """The contact law's constants of material ``m`` into obstacle row ``r``."""
        r[contacts.O_K], r[contacts.O_ALPHA], r[contacts.O_MU] = m.k, m.alpha_s_m, m.mu
        r[contacts.O_NEXP], r[contacts.O_KT] = m.n, m.tangential_ratio

    @staticmethod
    def _plane_row(point: list[float], normal: list[float], mat_name: str) -> np.ndarray:
        m = material(mat_name)
        r = np.zeros(contacts.O_LEN)
        n = np.array(normal, dtype=float)
        r[contacts.O_TYPE] = 0
        r[contacts.O_P0 : contacts.O_P0 + 3] = point
        r[contacts.O_N : contacts.O_N + 3] = n / np.linalg.norm(n)
        Simulator._material_into(r, m)
        return r

    @staticmethod
    def _box_row(center: list[float], size: list[float], yaw_deg: float, mat_name: str) -> np.ndarray:
        m = material(mat_name)
        r = np.zeros(contacts.O_LEN)
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        r[contacts.O_TYPE] = 1
        r[contacts.O_P0 : contacts.O_P0 + 3] = center
        r[contacts.O_R : contacts.O_R + 9] = R.ravel()
        r[contacts.O_HALF : contacts.O_HALF + 3] = np.array(size) / 2.0
        Simulator._material_into(r, m)
        return r

    def _resting_z(self, mat_name: str) -> float:
        """CoM height at which the lowest contact points carry the weight (static equilibrium)."""
        m = material(mat_name)
        zmax = float(self.pts[:, 2].max())
        feet = int(np.sum(np.abs(self.pts[:, 2] - zmax) < 1e-9))
        depth = (self.vehicle.weight_n / feet / m.k) ** (1.0 / m.n) if self.scenario.physics.gravity else 0.0
        return -zmax + depth

    # ------------------------------------------------------------------- stepping
    @property
    def t_s(self) -> float:
        return self.step_index * self.dt_s

    def _estimate(self) -> EstimatedState:
        """The autopilot's estimate now (the compiled estimate, as at the end of every block)."""
        S = self._sensor_constants
        plan = sensors_kernel.estimate_plan(S, self.imu.gyro_bias)
        self.estimate_model.noise.rows(sensors_kernel.plan_rows(plan), self._est_rows)
        sensors_kernel.estimate(S, self.X, self.imu.gyro_bias, plan, self._est_rows, self._est)
        return self._last_estimate()

    def _last_estimate(self) -> EstimatedState:
        e = self._est.copy()  # one copy, four views
        return EstimatedState(self.t_s, e[0:3], e[3:6], e[6:10], e[10:13])

    def _run_actions(self) -> None:
        t = self.t_s
        ap = self.autopilot
        while self._next_action < len(self._actions) and self._actions[self._next_action].t_s <= t + 1e-12:
            a = self._actions[self._next_action]
            self._next_action += 1
            if a.action is ActionKind.ARM:
                res = ap.arm(t, self.est)
            elif a.action is ActionKind.DISARM:
                res = ap.disarm(t)
            elif a.action is ActionKind.TAKEOFF:
                if not ap.armed:
                    ap.arm(t, self.est)
                res = ap.takeoff(t, self.est, a.altitude_m)
            elif a.action is ActionKind.LAND:
                res = ap.land(t, self.est)
            elif a.action is ActionKind.MISSION:
                res = ap.set_mode(FlightMode.MISSION, t, self.est)
            else:
                res = ap.set_mode(FlightMode.HOLD, t, self.est)
            log.info("t=%.3f scenario action %s: %s", t, a.action.value, res.name)

    def _applied_wrench(self, t: float) -> None:
        if not self.scenario.applied:
            return  # the arrays stay zero
        self.f_app_ned[:] = 0.0
        self.m_app_b[:] = 0.0
        R = quat_to_rot(self.X[layout.X_Q : layout.X_Q + 4])
        for a in self.scenario.applied:
            if t < a.t_start_s or t >= a.t_end_s:
                continue
            w = 1.0
            if a.ramp_s > 0:
                w = min(1.0, (t - a.t_start_s) / a.ramp_s, (a.t_end_s - t) / a.ramp_s)
            f_ned = np.zeros(3)
            if a.force_ned_n is not None:
                f_ned = np.array(a.force_ned_n) * w
            elif a.force_b_n is not None:
                f_ned = R @ (np.array(a.force_b_n) * w)
            self.f_app_ned += f_ned
            f_b = R.T @ f_ned
            self.m_app_b += np.cross(np.array(a.point_b_m), f_b)
            if a.torque_b_nm is not None:
                self.m_app_b += np.array(a.torque_b_nm) * w
            elif a.torque_ned_nm is not None:
                self.m_app_b += R.T @ (np.array(a.torque_ned_nm) * w)

    def step(self) -> None:
        """Advance one physics step."""
        self.advance(1)

    @staticmethod
    def _attitude_dependent(a: Any) -> bool:
        """Does an applied wrench change with the attitude (body-fixed force, NED torque, lever arm)?"""
        return (a.force_b_n is not None or a.torque_ned_nm is not None
                or (a.force_ned_n is not None and any(x != 0.0 for x in a.point_b_m)))

    def _next_action_t(self) -> float:
        return self._actions[self._next_action].t_s if self._next_action < len(self._actions) else math.inf

    def _block_len(self, max_steps: int) -> int:
        """Steps until the next thing that needs Python: an IMU sample, a position-loop tick, a scenario
        action, a change of an applied wrench, a wind update (the control vector is held in between;
        ``integrator.block_len``, which the kernel runs for its later blocks)."""
        if self.pre_step_hooks:
            return 1
        i = self.step_index
        dt = self.dt_s
        t = i * dt
        for a in self.scenario.applied:
            if a.t_start_s - dt < t < a.t_end_s and (a.ramp_s > 0.0 or self._attitude_dependent(a)):
                return 1  # ramps, and wrenches that turn with the body, are evaluated at every step
            for edge in (a.t_start_s, a.t_end_s):
                if edge > t + 1e-12:
                    max_steps = min(max_steps, max(1, math.ceil((edge - t) / dt - 1e-9)))
        return integrator.block_len(self.imu.steps_per_sample, self.imu.pending_steps, i, dt, max_steps,
                                    self._wind_every, self.autopilot.next_event_t_s(t), self._next_action_t())

    def advance(self, max_steps: int = 1 << 30) -> int:
        """Advance by up to ``max_steps`` physics steps in one compiled call; returns the steps taken.

        The autopilot, the scenario and the listeners run at block boundaries, which fall on every IMU
        sample, position-loop tick, scenario action and applied-wrench edge; within a block only the
        attitude loop (at every step, on a fresh noisy estimate) and the physics run. When nothing needs
        Python at the IMU samples and ticks that follow (no listener, hook or applied wrench), the call runs
        on through them: the kernel runs the autopilot's updates there (``Autopilot.kernel_ticks``) and stops
        where Python has something to do (``integrator.run``), with the same result as block by block.
        """
        for hook in self.pre_step_hooks:
            hook(self)
        t0 = self.step_index * self.dt_s
        if self._next_action < len(self._actions):
            self._run_actions()
        ap = self.autopilot
        ap.update(self.est, self.C)
        if self.scenario.applied:
            self._applied_wrench(t0)
        if self.step_index % self._wind_every == 0:
            self.wind_ned[:] = self.wind.update()
        n = self._block_len(max_steps)
        chained = (max_steps > n and not (self.imu_listeners or self.step_listeners or self.pre_step_hooks
                                          or self.scenario.applied))
        if chained:
            ap.kernel_ticks(self.est)
        else:
            max_steps = n
        em = self.estimate_model
        imu = self.imu
        em.noise.ensure(integrator.EST_NOISE_RESERVE)
        imu.noise.ensure(integrator.IMU_NOISE_RESERVE)
        # a call starts no block after MAX_CALL_STEPS, and its last block may run MAX_BLOCK_STEPS past it
        rows, row0, cmd = self._block_buffers(min(max_steps, MAX_CALL_STEPS + integrator.MAX_BLOCK_STEPS))
        steps, blocks, max_sub, _ = integrator.run(
            self.model, self.state, ap.kernel_state, self.trajectory.table, em.noise.src, imu.noise.src, rows, row0,
            cmd, self.step_index, self.dt_s, n, max_steps, MAX_CALL_STEPS if chained else 1, MAX_CALL_STEPS,
            imu.pending_steps, imu.steps_per_sample, self._wind_every, self.wind.enabled, self._next_action_t())
        self.step_index += steps
        if self.truth is not None:
            self.truth.commit(steps)
        if max_sub > self.max_substeps_used:
            self.max_substeps_used = max_sub
        if blocks > 1:
            ap.from_kernel()
        if self.step_listeners:
            for k in range(steps):
                for f in self.step_listeners:
                    f(t0 + k * self.dt_s, cmd[k])
        self.close_episodes(self.t_s)
        if imu.add_steps(steps):
            s = self._imu_sample.copy()
            sample = SimImuSample((self.step_index - imu.pending_steps) * self.dt_s, s[0:3], s[3:6])
            self.last_imu = sample
            for on_imu in self.imu_listeners:
                on_imu(sample)
        self.est = self._last_estimate()
        return steps

    def _block_buffers(self, n: int) -> tuple[np.ndarray, int, np.ndarray]:
        """The rows the kernel writes ``n`` steps of truth into (the recorder's, or scratch without one), the
        first row's index, and the per-step motor command history (a block's rows)."""
        if self.truth is not None:
            rows, row0 = self.truth.block(n)
        else:
            if self._scratch is None or self._scratch.shape[0] < n:
                self._scratch = np.zeros((max(n, integrator.MAX_BLOCK_STEPS),
                                          len(TRUTH_COLUMNS) + 2 * self.vehicle.n_rotors))
            rows, row0 = self._scratch, 0
        return rows, row0, self._cmd_hist

    def close_episodes(self, t: float) -> None:
        """Record every contact episode whose last touch is more than ``contacts.EPISODE_MERGE_GAP_S`` before ``t``
        (the simulator does this after every block; callers that stop early pass a later ``t``)."""
        E = self.E
        for j in range(E.shape[0]):
            if contacts.episode_ends(E, j, t):
                ep = ContactEpisode.from_row(self.obstacle_names[j], E[j])
                E[j, contacts.E_ACTIVE] = 0.0
                self.episodes.append(ep)
                for f in self.episode_listeners:
                    f(ep)

    def finish(self) -> None:
        """Close any contact episode still open (e.g. resting on the ground at the end)."""
        E = self.E
        for j in range(E.shape[0]):
            if E[j, contacts.E_ACTIVE] > 0.0:
                ep = ContactEpisode.from_row(self.obstacle_names[j], E[j], open_at_end=True)
                E[j, contacts.E_ACTIVE] = 0.0
                self.episodes.append(ep)
                for f in self.episode_listeners:
                    f(ep)
        self.episodes.sort(key=lambda e: e.t_start_s)

    def run(self, duration_s: float | None = None) -> None:
        n = round((duration_s if duration_s is not None else self.scenario.duration_s) / self.dt_s)
        done = 0
        while done < n:
            done += self.advance(n - done)
        self.finish()

    # ------------------------------------------------------------- conveniences
    @property
    def pos_ned(self) -> np.ndarray:
        return self.X[layout.X_POS : layout.X_POS + 3].copy()

    @property
    def vel_ned(self) -> np.ndarray:
        return self.X[layout.X_VEL : layout.X_VEL + 3].copy()

    @property
    def q_ned_b(self) -> np.ndarray:
        return self.X[layout.X_Q : layout.X_Q + 4].copy()

    @property
    def omega_b(self) -> np.ndarray:
        return self.X[layout.X_W : layout.X_W + 3].copy()

    @property
    def rotor_speeds(self) -> np.ndarray:
        return self.X[layout.X_ROT :].copy()

    def motor_outputs(self) -> np.ndarray:
        """The normalised outputs (0..1) the autopilot commands, in output order."""
        if not self.autopilot.armed:
            return np.zeros(self.vehicle.n_rotors)
        return np.array([self.output_from_omega(w) for w in self.omega_cmd])

    def output_from_omega(self, omega_rad_s: float) -> float:
        """The normalised output that holds a simulated rotor at ``omega_rad_s``: the vehicle file's curve, or
        ``physics.thrust_model_factor`` when the scenario gives the real rotors another one."""
        fac = self.scenario.physics.thrust_model_factor
        if fac is None:
            return self.vehicle.output_from_omega(omega_rad_s)
        return rotor_map.output_from_omega(omega_rad_s, fac, self.vehicle.omega_max_rad_s)
