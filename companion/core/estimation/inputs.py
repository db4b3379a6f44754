"""Input wrench models (docs/THEORY.md, "Rotor output map and input wrench") and the zero-order-hold streams.

Control wrench in body axes ``w = [f_b; m_b] = B u``, ``u_i = Omega_i^2``
(paper Section II-A). Two sources:

(b) motor outputs: normalised 0..1 in autopilot output order (the rotor order
    of :class:`VehicleParams`, or ``vehicle.motor_order`` when given) ->
    ``Omega_cmd = rotor_map.omega_from_output(s, ...)`` (idle speed is the floor for any
    positive output; 0 or below, as a disarmed autopilot reports, is a stopped rotor).
(a) thrust setpoint: collective thrust ``T`` -> one virtual rotor with
    ``Omega_cmd = sqrt(T / (N k_f))`` and ``B = [0, 0, -N k_f, 0, 0, 0]^T``, so
    the same motor-lag model applies. The torque of the autopilot's attitude
    loop is not known from a setpoint.

Zero-order hold by timestamp: a command sampled at ``t_j`` is in effect on
``[t_j, t_{j+1})``. Samples whose timestamp is ahead of the IMU wait in a queue,
so the estimate does not depend on the order in which streams arrive, only on
their timestamps.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Generic, TypeVar

import numpy as np

from companion.core import rotor_map
from companion.core.estimation.enums import InputModel
from companion.core.frames import FloatArray
from companion.core.vehicle import VehicleParams

T = TypeVar("T")
Wrench6 = tuple[float, float, float, float, float, float]  # (f_b x,y,z N; m_b x,y,z N m)
ZERO6: Wrench6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

TORQUE_ROWS = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])


def motor_allocation(vehicle: VehicleParams, thrust_scale: float = 1.0) -> FloatArray:
    """``B`` (6 x N) of the rotors, scaled (true wrench = scale x model)."""
    return thrust_scale * vehicle.allocation_matrix()


def setpoint_allocation(vehicle: VehicleParams, thrust_scale: float = 1.0) -> FloatArray:
    """``B`` (6 x 1) of the virtual collective rotor of a thrust setpoint."""
    B = np.zeros((6, 1))
    B[2, 0] = -thrust_scale * vehicle.n_rotors * vehicle.k_f
    return B


def allocations(
    vehicle: VehicleParams, model: InputModel, thrust_scale: float = 1.0
) -> tuple[FloatArray | None, FloatArray | None]:
    """``(B_motors, B_setpoint)`` for an input model, rows masked to what each stream provides."""
    if model is InputModel.MOTOR_OUTPUTS:
        return motor_allocation(vehicle, thrust_scale), None
    if model is InputModel.SETPOINT:
        return None, setpoint_allocation(vehicle, thrust_scale)
    return (
        motor_allocation(vehicle, thrust_scale) * TORQUE_ROWS[:, None],
        setpoint_allocation(vehicle, thrust_scale),
    )


def motor_commands(vehicle: VehicleParams, outputs: tuple[float, ...]) -> tuple[float, ...] | None:
    """Commanded rotor speeds (rad/s) of normalised outputs; None if too few outputs.

    Callers check finiteness first. Outputs above 1 saturate; 0 or below mean stopped (disarmed).
    """
    return MotorMap(vehicle).commands(outputs)


class MotorMap:
    """:func:`motor_commands` with the vehicle's constants bound (the per-sample push path)."""

    __slots__ = ("_fac", "_n", "_need", "_om_max", "_om_min", "_order")

    def __init__(self, vehicle: VehicleParams) -> None:
        self._fac = float(vehicle.thrust_model_factor)
        self._om_max = float(vehicle.omega_max_rad_s)
        self._om_min = float(vehicle.omega_min_rad_s)
        self._n = vehicle.n_rotors
        self._order = tuple(vehicle.motor_order) if vehicle.motor_order else None
        self._need = (max(self._order) + 1) if self._order else self._n

    @property
    def fac(self) -> float:
        """The output curve in use (PX4 THR_MDL_FAC)."""
        return self._fac

    def set_fac(self, fac: float) -> None:
        """Map outputs with another curve from now on (a learned thrust model)."""
        if not 0.0 <= fac <= 1.0:
            raise ValueError(f"thrust model factor must be within [0, 1], got {fac!r}")
        self._fac = float(fac)

    def commands(self, outputs: tuple[float, ...]) -> tuple[float, ...] | None:
        if len(outputs) < self._need:
            return None
        vals = [outputs[j] for j in self._order] if self._order else outputs[: self._n]
        return rotor_map.omegas_from_outputs(vals, self._fac, self._om_min, self._om_max)


def setpoint_command(vehicle: VehicleParams, thrust_n: float) -> tuple[float]:
    """Speed (rad/s) of the virtual collective rotor for a thrust in N (>= 0)."""
    return (math.sqrt(max(0.0, thrust_n) / (vehicle.n_rotors * vehicle.k_f)),)


def motor_commands_batch(vehicle: VehicleParams, outputs: FloatArray) -> FloatArray:
    """Vectorised :func:`motor_commands`: (M, n_outputs) -> (M, N) rad/s (inputs finite, wide enough)."""
    order = list(vehicle.motor_order) if vehicle.motor_order else list(range(vehicle.n_rotors))
    s = outputs[:, order]
    rel = rotor_map.rel_thrust(np.clip(s, 0.0, 1.0), vehicle.thrust_model_factor)
    # rotor_map.omega_from_output, elementwise: idle floor for a positive output, 0 or below stopped
    omega = np.maximum(vehicle.omega_min_rad_s, vehicle.omega_max_rad_s * np.sqrt(rel))
    return np.where(s <= 0.0, 0.0, omega)


def setpoint_command_batch(vehicle: VehicleParams, thrust_n: FloatArray) -> FloatArray:
    return np.sqrt(np.maximum(0.0, thrust_n) / (vehicle.n_rotors * vehicle.k_f))[:, None]


class InputChannel:
    """One input-wrench stream: ZOH of commanded rotor speeds, optional exact motor lag.

    ``advance(t_prev, t)`` returns the control wrench averaged over ``(t_prev, t]``,
    body axes; ``start(t)`` the wrench of the command in effect at ``t``.
    """

    __slots__ = (
        "_cols",
        "_n",
        "_q_down",
        "_q_h",
        "_q_up",
        "_tau_down",
        "_tau_up",
        "dropped",
        "fac",
        "held_cmd",
        "held_t",
        "held_w",
        "lag",
        "late",
        "max_pending",
        "omega",
        "pending",
        "scale",
    )

    def __init__(self, B: FloatArray, tau_up_s: float, tau_down_s: float, lag: bool, max_pending: int) -> None:
        self._cols: tuple[Wrench6, ...] = tuple(
            (float(B[0, i]), float(B[1, i]), float(B[2, i]), float(B[3, i]), float(B[4, i]), float(B[5, i]))
            for i in range(B.shape[1])
        )
        self._n = B.shape[1]
        self._tau_up = float(tau_up_s)
        self._tau_down = float(tau_down_s)
        self.lag = lag and (self._tau_up > 0.0 or self._tau_down > 0.0)
        self.max_pending = max_pending
        self.pending: deque[tuple[float, tuple[float, ...], Wrench6]] = deque()
        self.late = 0
        self.dropped = 0
        self.held_t = -math.inf
        self.held_cmd: tuple[float, ...] = (0.0,) * self._n
        self.held_w: Wrench6 = ZERO6
        self.omega: list[float] = [0.0] * self._n
        self._q_h = math.nan  # the piece length _q_up / _q_down were computed for
        self._q_up = self._q_down = 1.0  # 1 - e^{-h/tau} up and down (1 for tau = 0)
        self.scale = 1.0  # a thrust-model scale applied on top of B (set_scale)
        self.fac = math.nan  # the output curve its rotor speeds were mapped through (motor outputs; remap_curve)

    def remap_curve(self, fac: float, omega_min_rad_s: float, omega_max_rad_s: float) -> None:
        """The speeds held, queued and in the lag state were mapped from outputs through ``self.fac``: map them
        again through ``fac`` (the outputs unchanged), so that a learned curve applies without a transient of
        the modelled motor lag; the wrenches are recomputed. Idempotent (a shared channel is remapped once)."""
        old = self.fac
        if fac == old or math.isnan(old):
            self.fac = fac
            return

        def remap(om: float) -> float:
            if not om > 0.0:
                return 0.0
            return rotor_map.omega_from_output(rotor_map.output_from_omega(om, old, omega_max_rad_s), fac,
                                               omega_min_rad_s, omega_max_rad_s)

        self.fac = fac
        self.omega = [remap(om) for om in self.omega]
        self.held_cmd = tuple(remap(om) for om in self.held_cmd)
        self.held_w = self.wrench_of(self.held_cmd)
        pend = []
        for t, cmd, _ in self.pending:
            c = tuple(remap(om) for om in cmd)
            pend.append((t, c, self.wrench_of(c)))
        self.pending = deque(pend)

    def set_scale(self, scale: float) -> None:
        """Multiply the allocation (and the held and queued wrenches) so that it is ``scale`` x the ``B`` it was
        built with: a learned thrust model applied in flight (idempotent; a shared channel is set once)."""
        if not (math.isfinite(scale) and scale > 0.0):
            raise ValueError(f"InputChannel scale must be a finite number > 0, got {scale!r}")
        k = scale / self.scale
        if k == 1.0:
            return
        self.scale = scale
        self._cols = tuple(tuple(x * k for x in c) for c in self._cols)  # type: ignore[misc]
        self.held_w = tuple(x * k for x in self.held_w)  # type: ignore[assignment]
        self.pending = deque((t, cmd, tuple(x * k for x in w)) for t, cmd, w in self.pending)  # type: ignore[misc]

    def clear(self) -> None:
        self.pending.clear()
        self.held_t = -math.inf
        self.held_cmd = (0.0,) * self._n
        self.held_w = ZERO6

    def wrench_of(self, cmd: tuple[float, ...]) -> Wrench6:
        """``B Omega^2`` of a speed vector."""
        fx = fy = fz = mx = my = mz = 0.0
        for col, om in zip(self._cols, cmd):
            u = om * om
            fx += col[0] * u
            fy += col[1] * u
            fz += col[2] * u
            mx += col[3] * u
            my += col[4] * u
            mz += col[5] * u
        return (fx, fy, fz, mx, my, mz)

    def copy(self) -> InputChannel:
        """An independent channel in the same state (queue, held command, rotor speeds, counters)."""
        c = object.__new__(InputChannel)
        for name in InputChannel.__slots__:
            setattr(c, name, getattr(self, name))
        c.pending = deque(self.pending)
        c.omega = list(self.omega)
        return c

    @property
    def config(self) -> tuple[float, float, bool, int]:
        """(tau_up_s, tau_down_s, lag, max_pending)."""
        return (self._tau_up, self._tau_down, self.lag, self.max_pending)

    @property
    def cols(self) -> tuple[Wrench6, ...]:
        """The allocation's columns (one wrench per rotor speed squared)."""
        return self._cols

    def push(self, t_s: float, cmd: tuple[float, ...]) -> tuple[float, tuple[float, ...], Wrench6]:
        """Queue a command sampled at ``t_s``; returns the queued entry (for :meth:`push_entry`)."""
        entry = (t_s, cmd, self.wrench_of(cmd))
        self.push_entry(entry)
        return entry

    def push_entry(self, entry: tuple[float, tuple[float, ...], Wrench6]) -> None:
        """Queue an entry :meth:`push` of a channel with the same columns returned."""
        pend = self.pending
        if len(pend) >= self.max_pending:  # fold the oldest into the held value (counted)
            self.held_t, self.held_cmd, self.held_w = pend.popleft()
            self.dropped += 1
        pend.append(entry)

    def time_at(self, t_s: float) -> float:
        """Timestamp of the sample in effect at ``t_s`` (-inf if none); consumes nothing."""
        ts = self.held_t
        for p in self.pending:
            if p[0] > t_s:
                break
            ts = p[0]
        return ts

    def start(self, t_s: float) -> Wrench6:
        """Begin a run at ``t_s``: take the command in effect, assume the rotors settled on it."""
        pend = self.pending
        while pend and pend[0][0] <= t_s:
            self.held_t, self.held_cmd, self.held_w = pend.popleft()
        self.omega = list(self.held_cmd)
        return self.held_w

    def advance(self, t_prev: float, t_s: float) -> Wrench6:
        """Mean control wrench over ``(t_prev, t_s]``; consumes the samples up to ``t_s``.

        The mean (not the value at ``t_s``) is what both estimator halves need: the
        momentum integrals integrate it, and a delta-velocity IMU reports the
        specific force averaged over the same interval.
        """
        pend = self.pending
        if not pend or pend[0][0] > t_s:  # the common case: one piece, the held command
            if not self.lag:
                return self.held_w
            return self._lag_piece(t_s - t_prev, self.held_cmd)
        if self.lag and (len(pend) == 1 or pend[1][0] > t_s):
            # one new sample in the interval, stamped at either end of it (a stream at the IMU rate): one piece
            ts = pend[0][0]
            if ts == t_s:  # the held command throughout; the new one holds from t_s on
                cmd = self.held_cmd
                self.held_t, self.held_cmd, self.held_w = pend.popleft()
                return self._lag_piece(t_s - t_prev, cmd)
            if ts == t_prev:  # the new command throughout
                self.held_t, self.held_cmd, self.held_w = pend.popleft()
                return self._lag_piece(t_s - t_prev, self.held_cmd)
        pieces = []
        tt = t_prev
        while pend and pend[0][0] <= t_s:
            ts, cmd, w = pend.popleft()
            if ts > tt:
                pieces.append((self.held_cmd, self.held_w, ts - tt))
                tt = ts
            elif ts < t_prev:
                self.late += 1  # arrived after the step it belonged to: applies from t_prev on
            self.held_t, self.held_cmd, self.held_w = ts, cmd, w
        if t_s > tt:
            pieces.append((self.held_cmd, self.held_w, t_s - tt))
        if not self.lag and len(pieces) == 1:
            return pieces[0][1]
        inv = 1.0 / (t_s - t_prev)

        if not self.lag:
            a0 = a1 = a2 = a3 = a4 = a5 = 0.0
            for _, w, h in pieces:
                a0 += w[0] * h
                a1 += w[1] * h
                a2 += w[2] * h
                a3 += w[3] * h
                a4 += w[4] * h
                a5 += w[5] * h
            return (a0 * inv, a1 * inv, a2 * inv, a3 * inv, a4 * inv, a5 * inv)

        # Exact first-order motor lag per rotor (discrete.lag_piece, inlined for speed).
        tau_up = self._tau_up
        tau_down = self._tau_down
        omega = self.omega
        cols = self._cols
        expm1 = math.expm1
        fx = fy = fz = mx = my = mz = 0.0  # integral of B Omega^2
        for i in range(self._n):
            om = omega[i]
            u_int = 0.0
            for cmd, _, h in pieces:
                oc = cmd[i]
                d = om - oc
                tau = tau_up if d < 0.0 else tau_down  # below the command: spinning up
                if d == 0.0 or tau <= 0.0:
                    u_int += oc * oc * h
                    om = oc
                elif h > 0.0:
                    q = -expm1(-h / tau)
                    e = 1.0 - q
                    u_int += oc * oc * h + 2.0 * oc * d * tau * q + 0.5 * d * d * tau * q * (1.0 + e)
                    om = oc + d * e
            omega[i] = om
            c = cols[i]
            fx += c[0] * u_int
            fy += c[1] * u_int
            fz += c[2] * u_int
            mx += c[3] * u_int
            my += c[4] * u_int
            mz += c[5] * u_int
        return (fx * inv, fy * inv, fz * inv, mx * inv, my * inv, mz * inv)

    def _q(self, h: float) -> tuple[float, float]:
        """``1 - e^{-h/tau}`` spinning up and down (1 for tau = 0), cached for the last ``h``."""
        if h != self._q_h:
            self._q_h = h
            self._q_up = -math.expm1(-h / self._tau_up) if self._tau_up > 0.0 else 1.0
            self._q_down = -math.expm1(-h / self._tau_down) if self._tau_down > 0.0 else 1.0
        return self._q_up, self._q_down

    def _lag_piece(self, h: float, cmd: tuple[float, ...]) -> Wrench6:
        """The lag integral of :meth:`advance` for a single piece of length ``h > 0`` under the command ``cmd``
        (the general path's arithmetic): the hot path when one command holds over the IMU interval."""
        tau_up = self._tau_up
        tau_down = self._tau_down
        q_up, q_down = self._q(h)
        omega = self.omega
        fx = fy = fz = mx = my = mz = 0.0
        for i, (oc, c) in enumerate(zip(cmd, self._cols)):
            om = omega[i]
            d = om - oc
            if d < 0.0:
                q, tau = q_up, tau_up
            else:
                q, tau = q_down, tau_down
            if d == 0.0 or tau <= 0.0:
                u_int = oc * oc * h
                omega[i] = oc
            else:
                e = 1.0 - q
                u_int = oc * oc * h + 2.0 * oc * d * tau * q + 0.5 * d * d * tau * q * (1.0 + e)
                omega[i] = oc + d * e
            fx += c[0] * u_int
            fy += c[1] * u_int
            fz += c[2] * u_int
            mx += c[3] * u_int
            my += c[4] * u_int
            mz += c[5] * u_int
        inv = 1.0 / h
        return (fx * inv, fy * inv, fz * inv, mx * inv, my * inv, mz * inv)


class HeldStream(Generic[T]):
    """ZOH of an attitude or velocity stream: the latest sample with ``t <= t_imu``."""

    __slots__ = ("_empty", "dropped", "held", "held_t", "max_pending", "pending", "seq")

    def __init__(self, max_pending: int, empty: T) -> None:
        self.max_pending = max_pending
        self.pending: deque[tuple[float, T]] = deque()
        self.held_t = -math.inf
        self.held: T = empty
        self._empty = empty
        self.seq = 0  # counts samples taken into the hold (detects new ones)
        self.dropped = 0

    def clear(self) -> None:
        self.pending.clear()
        self.held_t = -math.inf
        self.held = self._empty

    def push(self, t_s: float, payload: T) -> None:
        pend = self.pending
        if len(pend) >= self.max_pending:
            self.held_t, self.held = pend.popleft()
            self.seq += 1
            self.dropped += 1
        pend.append((t_s, payload))

    def copy(self) -> HeldStream[T]:
        """An independent stream in the same state."""
        c: HeldStream[T] = HeldStream(self.max_pending, self._empty)
        c.pending = deque(self.pending)
        c.held_t, c.held, c.seq, c.dropped = self.held_t, self.held, self.seq, self.dropped
        return c

    def advance_to(self, t_s: float) -> None:
        pend = self.pending
        while pend and pend[0][0] <= t_s:
            self.held_t, self.held = pend.popleft()
            self.seq += 1
