"""The vehicle model shared by the simulator and the companion.

A plain, immutable parameter object built once from a validated vehicle file
(``companion.config.vehicle``). Rotor geometry gives the allocation
``tau = B u`` with ``u_i = Omega_i^2`` (paper, Section II-A); the output map
turns the autopilot's normalised motor output (0..1, or PWM) into rotor speed.

Output map (PX4's THR_MDL_FAC model, defined once in ``companion.core.rotor_map``):
for a normalised output ``s`` in [0, 1] the rotor's relative thrust is
``rel(s) = fac s^2 + (1 - fac) s`` and its speed ``Omega = Omega_max sqrt(rel(s))``;
``fac = 0`` means thrust is linear in the output. Collective normalised thrust ``thrust_norm`` (MAVLink
SET_ATTITUDE_TARGET) is the output every motor would get with no attitude
torque, so the total thrust is ``N k_f Omega_max^2 rel(thrust_norm)`` newtons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.core import rotor_map
from companion.core.frames import G_M_S2, FloatArray


@dataclass(frozen=True, slots=True)
class ConvexHullModel:
    """A convex polytope ``{x : A x <= b}`` in body axes (m), with its vertices."""

    A: FloatArray  # (F, 3) outward unit normals
    b: FloatArray  # (F,) offsets, m
    vertices_b: FloatArray  # (V, 3), m

    @property
    def n_faces(self) -> int:
        return int(self.A.shape[0])

    def contains(self, p_b: FloatArray, tol_m: float = 1e-9) -> bool:
        return bool(np.all(self.A @ np.asarray(p_b, dtype=float) <= self.b + tol_m))


def hull_from_vertices(vertices_b: FloatArray, coplanar_tol: float = 1e-7) -> ConvexHullModel:
    """Faces of the convex hull of ``vertices_b``, coplanar triangles merged into one face.

    Every plane through three of the points that has all points on one side is a face (a vehicle's hull
    has a handful of vertices, so the O(n^4) enumeration costs well under a millisecond, and the
    simulator starts without scipy.spatial); the vertices are the points on three faces of independent
    normals, in input order (as Qhull reports them). ``ValueError`` for a flat or degenerate set.
    """
    v = np.asarray(vertices_b, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
        raise ValueError("a hull needs at least 4 vertices of 3 coordinates")
    if not np.all(np.isfinite(v)):
        raise ValueError("hull vertices must be finite")
    n = v.shape[0]
    scale = max(1.0, float(np.max(np.abs(v))))
    tol = 1e-9 * scale  # a point this close to a plane is on it (m)
    faces: list[FloatArray] = []  # [n, d] with n.x + d <= 0 inside
    for i in range(n):
        for j in range(i + 1, n):
            for k in range(j + 1, n):
                nrm = np.cross(v[j] - v[i], v[k] - v[i])
                length = float(np.linalg.norm(nrm))
                if length < 1e-12 * scale * scale:
                    continue  # collinear
                nrm = nrm / length
                dist = v @ nrm - float(nrm @ v[i])
                if np.all(dist <= tol):
                    eq = np.append(nrm, -float(nrm @ v[i]))
                elif np.all(dist >= -tol):
                    eq = np.append(-nrm, float(nrm @ v[i]))
                else:
                    continue
                if not any(np.allclose(eq, f, atol=coplanar_tol) for f in faces):
                    faces.append(eq)
    eqs = np.array(faces) if faces else np.zeros((0, 4))
    if eqs.shape[0] < 4:
        raise ValueError("the vertices do not span a solid (flat or degenerate set)")
    A = eqs[:, :3]
    b = -eqs[:, 3]
    on = np.abs(v @ A.T - b) <= tol  # (n, F): point i lies on face f
    vertex = [i for i in range(n) if np.linalg.matrix_rank(A[on[i]], tol=1e-9) == 3]
    return ConvexHullModel(A=A, b=b, vertices_b=v[vertex])


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Everything the dynamics, the allocation and the estimators need to know."""

    name: str
    mass_kg: float
    inertia_kg_m2: FloatArray  # (3, 3), body axes about the centre of mass
    rotor_pos_b: FloatArray  # (N, 3), m
    rotor_spin: FloatArray  # (N,), +1 spins clockwise seen from above (angular velocity along +z_b), -1 CCW
    k_f: float  # thrust coefficient, N/(rad/s)^2
    k_m: float  # moment constant (yaw moment / thrust), m
    omega_min_rad_s: float  # idle speed when armed
    omega_max_rad_s: float
    tau_up_s: float  # first-order motor time constant, spinning up
    tau_down_s: float  # and spinning down
    thrust_model_factor: float  # PX4 THR_MDL_FAC, 0..1
    pwm_min_us: float
    pwm_max_us: float
    hull: ConvexHullModel
    contact_points_b: FloatArray  # (P, 3) points the simulator tests against obstacles, m
    imu_pos_b: FloatArray  # (3,) accelerometer position relative to the centre of mass, m
    drag_lin_b: FloatArray  # (3,) linear body drag, N/(m/s): f_drag_b = -diag(d) v_b
    rotor_drag_coeff: float = 0.0  # N/(m/s) per (rad/s) of rotor speed, horizontal induced drag
    # (3,) where the aerodynamic force acts relative to the centre of mass (body), m (None: at it)
    drag_cp_b: FloatArray | None = None
    motor_order: tuple[int, ...] = field(default=())  # autopilot output index for each rotor

    # ------------------------------------------------------------------ derived
    @property
    def n_rotors(self) -> int:
        return int(self.rotor_pos_b.shape[0])

    @property
    def weight_n(self) -> float:
        return self.mass_kg * G_M_S2

    @property
    def thrust_max_per_rotor_n(self) -> float:
        return self.k_f * self.omega_max_rad_s**2

    @property
    def thrust_max_n(self) -> float:
        return self.n_rotors * self.thrust_max_per_rotor_n

    def allocation_matrix(self) -> FloatArray:
        """``B`` (6 x N): body wrench ``[f_b; m_b] = B u`` with ``u_i = Omega_i^2``.

        Thrust acts along -z_b. A rotor spinning clockwise seen from above (spin +1,
        angular velocity along +z_b) drags the body the other way: yaw moment -k_m T.
        """
        B = np.zeros((6, self.n_rotors))
        for i in range(self.n_rotors):
            px, py, pz = self.rotor_pos_b[i]
            t = self.k_f  # thrust per unit u along -z_b
            B[2, i] = -t
            # p x (0, 0, -t) = (-py t, px t, 0)
            B[3, i] = -py * t
            B[4, i] = px * t
            B[5, i] = -self.rotor_spin[i] * self.k_m * t
        return B

    # ------------------------------------------------------------ output mapping
    # companion.core.rotor_map holds the one definition (PX4's THR_MDL_FAC curve); these bind the vehicle's constants
    def rel_thrust(self, s: float) -> float:
        """Relative thrust (0..1) of a normalised output ``s`` (clipped to 0..1)."""
        return rotor_map.rel_thrust(min(1.0, max(0.0, s)), self.thrust_model_factor)

    def output_from_rel_thrust(self, rel: float) -> float:
        """Inverse of :meth:`rel_thrust`."""
        return rotor_map.output_from_rel_thrust(rel, self.thrust_model_factor)

    def omega_from_output(self, s: float) -> float:
        """Steady rotor speed (rad/s) for a normalised output: 0 (or less) is a stopped motor (disarmed);
        any positive output spins at least at the idle speed."""
        return rotor_map.omega_from_output(s, self.thrust_model_factor, self.omega_min_rad_s, self.omega_max_rad_s)

    def output_from_omega(self, omega_rad_s: float) -> float:
        return rotor_map.output_from_omega(omega_rad_s, self.thrust_model_factor, self.omega_max_rad_s)

    def output_from_pwm(self, pwm_us: float) -> float:
        return min(1.0, max(0.0, (pwm_us - self.pwm_min_us) / (self.pwm_max_us - self.pwm_min_us)))

    def pwm_from_output(self, s: float) -> float:
        return self.pwm_min_us + min(1.0, max(0.0, s)) * (self.pwm_max_us - self.pwm_min_us)

    def thrust_n_from_norm(self, thrust_norm: float) -> float:
        """Collective thrust (N) of a MAVLink normalised thrust (0..1)."""
        return self.thrust_max_n * self.rel_thrust(thrust_norm)

    def thrust_norm_from_n(self, thrust_n: float) -> float:
        return self.output_from_rel_thrust(thrust_n / self.thrust_max_n)

    @property
    def hover_thrust_norm(self) -> float:
        """PX4 MPC_THR_HOVER / ArduPilot MOT_THST_HOVER equivalent."""
        return self.thrust_norm_from_n(self.weight_n)

    @property
    def omega_hover_rad_s(self) -> float:
        return math.sqrt(self.weight_n / (self.n_rotors * self.k_f))
