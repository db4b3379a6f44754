"""Synthetic sensor data for the estimator tests, from docs/THEORY.md (1)-(3), plus tests of the generator.

Independent of the estimators: RK4 on ``[r, v, q, w, Omega, int a_imu]`` with
the external wrench, control wrench (from motor outputs through the vehicle's
allocation and output map) and motor lag all held over each RK4 sub-step.
The IMU reports the specific force *averaged* over each sample interval (a
delta-velocity IMU, as docs/THEORY.md asks of the simulator) at the IMU position,
and the gyro / attitude / velocity *point-sampled* at the sample time. The
motor command computed at ``t_k`` is applied on ``(t_k, t_{k+1}]`` and reported
as a MotorOutputs sample stamped ``t_k``.

Other test modules import it as ``tests.unit.test_estimation_synth``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.frames import G_M_S2, quat_to_rot
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs, ThrustSetpoint
from companion.core.vehicle import VehicleParams

Vec = np.ndarray
WrenchFn = Callable[[float], Vec]


def _zero(t: float) -> Vec:
    return np.zeros(3)


def step_fn(t0: float, value: tuple[float, float, float]) -> WrenchFn:
    v = np.array(value, dtype=float)
    return lambda t: v if t > t0 else np.zeros(3)


@dataclass
class Scenario:
    vehicle: VehicleParams
    dt_s: float = 1e-3
    t_end_s: float = 1.0
    f_ext_ned: WrenchFn = _zero  # external force, NED, N
    m_ext_b: WrenchFn = _zero  # external torque, body, N m
    thrust_cmd_n: Callable[[float], float] | None = None  # modelled collective thrust; default hover
    torque_cmd_b: Callable[[float], Vec] | None = None  # extra commanded torque
    attitude_hold: bool = True  # PD attitude loop (6) to level
    true_thrust_scale: float = 1.0  # true rotor thrust/torque = scale x model
    motor_lag: bool = False  # simulate Omega' = (Omega_cmd - Omega)/tau
    accel_bias_b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    w0_b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    q0: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    v0_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    drag: bool = True
    max_substep_s: float = 1e-3
    c_att: float = 256.0  # paper Table II
    k_w: float = 32.0


@dataclass
class SynthData:
    vehicle: VehicleParams
    t: Vec  # (N,)
    accel_b: Vec  # (N, 3) interval-averaged specific force at the IMU
    gyro_b: Vec  # (N, 3)
    q: Vec  # (N, 4)
    vel_ned: Vec  # (N, 3)
    pos_ned: Vec  # (N, 3)
    outputs: Vec  # (N, n) command stamped t_k, applied on (t_k, t_k+1]
    thrust_cmd_n: Vec  # (N,) modelled collective thrust of that command
    f_ext_ned: Vec  # (N, 3) true external force over (t_k-1, t_k]
    m_ext_b: Vec  # (N, 3)
    extra: dict[str, Vec] = field(default_factory=dict)

    def imu(self, k: int) -> ImuSample:
        return ImuSample(float(self.t[k]), tuple(self.accel_b[k]), tuple(self.gyro_b[k]))  # type: ignore[arg-type]

    def attitude(self, k: int) -> AttitudeSample:
        return AttitudeSample(float(self.t[k]), tuple(self.q[k]))  # type: ignore[arg-type]

    def motors(self, k: int) -> MotorOutputs:
        return MotorOutputs(float(self.t[k]), tuple(float(x) for x in self.outputs[k]))

    def position(self, k: int) -> LocalPosition:
        return LocalPosition(float(self.t[k]), tuple(self.pos_ned[k]), tuple(self.vel_ned[k]))  # type: ignore[arg-type]

    def setpoint(self, k: int) -> ThrustSetpoint:
        return ThrustSetpoint(float(self.t[k]), tuple(self.q[k]), float(self.thrust_cmd_n[k]))  # type: ignore[arg-type]

    def samples(self, position_every: int = 1, setpoint: bool = False) -> Iterator[tuple[str, object]]:
        """All samples in timestamp order (inputs before the IMU sample of the same time)."""
        for k in range(len(self.t)):
            yield "attitude", self.attitude(k)
            yield "motors", self.motors(k)
            if setpoint:
                yield "setpoint", self.setpoint(k)
            if k % position_every == 0:
                yield "position", self.position(k)
            yield "imu", self.imu(k)


def _quat_mul(p: Vec, q: Vec) -> Vec:
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def simulate(sc: Scenario) -> SynthData:
    veh = sc.vehicle
    n = veh.n_rotors
    m = veh.mass_kg
    I = veh.inertia_kg_m2
    I_inv = np.linalg.inv(I)
    B = veh.allocation_matrix()
    B_ctrl_pinv = np.linalg.pinv(B[2:6])
    r_imu = np.asarray(veh.imu_pos_b, dtype=float)
    d_drag = np.asarray(veh.drag_lin_b, dtype=float) if sc.drag else np.zeros(3)
    taus = (veh.tau_up_s, veh.tau_down_s)
    hover_thrust = m * G_M_S2 / sc.true_thrust_scale

    N = round(sc.t_end_s / sc.dt_s) + 1
    t_arr = np.arange(N) * sc.dt_s
    nsub = max(1, math.ceil(sc.dt_s / sc.max_substep_s - 1e-9))
    h = sc.dt_s / nsub

    # state: r(3) v(3) q(4) w(3) Omega(n) int_a(3)
    def deriv(y: Vec, omega_cmd: Vec, f_e: Vec, m_e: Vec) -> Vec:
        v = y[3:6]
        q = y[6:10] / np.linalg.norm(y[6:10])
        w = y[10:13]
        om = y[13 : 13 + n]
        R = quat_to_rot(q)
        om_applied = om if sc.motor_lag else omega_cmd
        wrench = sc.true_thrust_scale * (B @ (om_applied**2))
        f_b, m_b = wrench[:3], wrench[3:]
        f_drag_b = -d_drag * (R.T @ v)
        acc = G_M_S2 * np.array([0.0, 0.0, 1.0]) + (R @ (f_b + f_drag_b) + f_e) / m  # (1)
        wdot = I_inv @ (-np.cross(w, I @ w) + m_b + m_e)  # (2)
        qdot = 0.5 * _quat_mul(q, np.array([0.0, *w]))  # (3)
        if sc.motor_lag:
            d = omega_cmd - om
            tau = np.where(d > 0, taus[0], taus[1])
            omdot = d / tau
        else:
            omdot = np.zeros(n)
        a_cm_b = (f_b + f_drag_b + R.T @ f_e) / m  # specific force at the CoM
        a_imu = a_cm_b + np.cross(wdot, r_imu) + np.cross(w, np.cross(w, r_imu))
        return np.concatenate([v, acc, qdot, wdot, omdot, a_imu])

    y = np.zeros(16 + n)
    y[3:6] = sc.v0_ned
    y[6:10] = sc.q0
    y[10:13] = sc.w0_b

    out = {
        k: np.zeros((N, s))
        for k, s in [("accel", 3), ("gyro", 3), ("q", 4), ("vel", 3), ("pos", 3), ("f", 3), ("m", 3), ("out", n)]
    }
    thrust_cmd = np.zeros(N)

    def command(tk: float, y: Vec) -> tuple[Vec, float]:
        q = y[6:10] / np.linalg.norm(y[6:10])
        w = y[10:13]
        R = quat_to_rot(q)
        T = hover_thrust if sc.thrust_cmd_n is None else sc.thrust_cmd_n(tk)
        m_des = np.zeros(3)
        if sc.attitude_hold:
            E = 0.5 * (R - R.T)  # R_d = I: e = 1/2 vee(R_d^T R - R^T R_d)
            e = np.array([E[2, 1], E[0, 2], E[1, 0]])
            m_des = I @ (-sc.k_w * w - sc.c_att * e) + np.cross(w, I @ w)  # (6)
        if sc.torque_cmd_b is not None:
            m_des = m_des + sc.torque_cmd_b(tk)
        u = B_ctrl_pinv @ np.concatenate([[-T], m_des])
        om = np.sqrt(np.clip(u, veh.omega_min_rad_s**2, veh.omega_max_rad_s**2))
        outputs = np.array([veh.output_from_omega(o) for o in om])
        om_model = np.array([veh.omega_from_output(s) for s in outputs])  # what the autopilot's output means
        return om_model, float(-(B @ om_model**2)[2])

    # initial rotor speeds settled on the first command
    om_cmd, T0 = command(0.0, y)
    y[13 : 13 + n] = om_cmd
    for k in range(N):
        tk = t_arr[k]
        if k > 0:
            y[16 + n - 3 :] = 0.0
            for j in range(nsub):
                ts = tk - sc.dt_s + j * h
                f_e = sc.f_ext_ned(ts + 0.5 * h)
                m_e = sc.m_ext_b(ts + 0.5 * h)
                k1 = deriv(y, om_cmd, f_e, m_e)
                k2 = deriv(y + 0.5 * h * k1, om_cmd, f_e, m_e)
                k3 = deriv(y + 0.5 * h * k2, om_cmd, f_e, m_e)
                k4 = deriv(y + h * k3, om_cmd, f_e, m_e)
                y = y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
                y[6:10] /= np.linalg.norm(y[6:10])
            out["accel"][k] = y[16 + n - 3 :] / sc.dt_s + np.asarray(sc.accel_bias_b)
            out["f"][k] = sc.f_ext_ned(tk - 0.5 * sc.dt_s)
            out["m"][k] = sc.m_ext_b(tk - 0.5 * sc.dt_s)
        else:
            R0 = quat_to_rot(y[6:10])
            f_b0 = sc.true_thrust_scale * (B @ om_cmd**2)[:3]
            out["accel"][k] = (f_b0 + R0.T @ sc.f_ext_ned(0.0)) / m + np.asarray(sc.accel_bias_b)
        out["gyro"][k] = y[10:13]
        out["q"][k] = y[6:10]
        out["vel"][k] = y[3:6]
        out["pos"][k] = y[0:3]
        om_cmd, T_model = command(tk, y)
        out["out"][k] = [veh.output_from_omega(o) for o in om_cmd]
        thrust_cmd[k] = T_model
    return SynthData(
        vehicle=veh,
        t=t_arr,
        accel_b=out["accel"],
        gyro_b=out["gyro"],
        q=out["q"],
        vel_ned=out["vel"],
        pos_ned=out["pos"],
        outputs=out["out"],
        thrust_cmd_n=thrust_cmd,
        f_ext_ned=out["f"],
        m_ext_b=out["m"],
    )


def at_rest(
    vehicle: VehicleParams,
    t_end_s: float,
    dt_s: float = 1e-3,
    q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
    outputs: float = -1.0,
    accel_bias_b: tuple[float, float, float] = (0.0, 0.0, 0.0),
    t0_s: float = 0.0,
) -> SynthData:
    """Resting on the ground: specific force -g R^T e3, no rotation, motors at ``outputs`` (-1: stopped)."""
    N = round(t_end_s / dt_s) + 1
    R = quat_to_rot(q)
    a = -G_M_S2 * R.T @ np.array([0.0, 0.0, 1.0]) + np.asarray(accel_bias_b)
    n = vehicle.n_rotors
    return SynthData(
        vehicle=vehicle,
        t=t0_s + np.arange(N) * dt_s,
        accel_b=np.tile(a, (N, 1)),
        gyro_b=np.zeros((N, 3)),
        q=np.tile(np.asarray(q, dtype=float), (N, 1)),
        vel_ned=np.zeros((N, 3)),
        pos_ned=np.zeros((N, 3)),
        outputs=np.full((N, n), outputs),
        thrust_cmd_n=np.zeros(N),
        f_ext_ned=np.tile([0.0, 0.0, -vehicle.weight_n], (N, 1)),
        m_ext_b=np.zeros((N, 3)),
    )


def concat(*parts: SynthData) -> SynthData:
    """Concatenate runs in time (each part's t shifted to follow the previous one)."""
    out = parts[0]
    for p in parts[1:]:
        shift = out.t[-1] + (out.t[1] - out.t[0]) - p.t[0]
        out = SynthData(
            vehicle=out.vehicle,
            t=np.concatenate([out.t, p.t + shift]),
            **{
                name: np.concatenate([getattr(out, name), getattr(p, name)])
                for name in (
                    "accel_b",
                    "gyro_b",
                    "q",
                    "vel_ned",
                    "pos_ned",
                    "outputs",
                    "thrust_cmd_n",
                    "f_ext_ned",
                    "m_ext_b",
                )
            },
        )
    return out


def run(est: object, data: SynthData, position_every: int = 1, setpoint: bool = False) -> list[object]:
    """Feed every sample in timestamp order; the list of step results (None where rejected)."""
    results: list[object] = []
    for kind, s in data.samples(position_every=position_every, setpoint=setpoint):
        if kind == "imu":
            results.append(est.step(s))  # type: ignore[attr-defined]
        else:
            est.push(s)  # type: ignore[attr-defined]
    return results


@pytest.fixture(scope="module")
def quad() -> VehicleParams:
    return load_vehicle("paper-quad")


# ------------------------------------------------------------- generator tests


def test_generator_hover_is_steady(quad: VehicleParams) -> None:
    # GIVEN hover thrust and no external wrench WHEN simulated THEN nothing moves
    d = simulate(Scenario(quad, dt_s=1e-3, t_end_s=0.5))
    np.testing.assert_allclose(d.accel_b, np.tile([0, 0, -G_M_S2], (len(d.t), 1)), atol=1e-9)
    np.testing.assert_allclose(d.vel_ned, 0.0, atol=1e-9)
    np.testing.assert_allclose(d.gyro_b, 0.0, atol=1e-12)


def test_generator_constant_force_gives_analytic_motion(quad: VehicleParams) -> None:
    # GIVEN a constant 1 N north force on a hovering vehicle without drag
    d = simulate(Scenario(quad, dt_s=1e-3, t_end_s=0.5, f_ext_ned=lambda t: np.array([1.0, 0, 0]), drag=False))
    # THEN x = 1/2 (F/m) t^2 and the accelerometer reads F/m along x (level attitude)
    np.testing.assert_allclose(d.pos_ned[:, 0], 0.5 * (1.0 / quad.mass_kg) * d.t**2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(d.accel_b[1:, 0], 1.0 / quad.mass_kg, rtol=1e-9)


def test_generator_torque_free_rotation_conserves_momentum(quad: VehicleParams) -> None:
    # GIVEN no control (thrust only) and an asymmetric spin WHEN simulated THEN |I w| is conserved
    d = simulate(Scenario(quad, t_end_s=0.5, attitude_hold=False, w0_b=(1.0, 0.5, 2.0), drag=False))
    L = np.einsum("ij,nj->ni", quad.inertia_kg_m2, d.gyro_b)
    L_ned = np.einsum("nij,nj->ni", np.array([quat_to_rot(q) for q in d.q]), L)
    np.testing.assert_allclose(L_ned, np.tile(L_ned[0], (len(d.t), 1)), atol=1e-10)
