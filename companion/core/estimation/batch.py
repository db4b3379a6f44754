"""Batch form: whole numpy arrays, vectorised, for replay. Agrees with the streaming form.

``estimate_batch`` reproduces what the streaming estimator returns when every
sample is pushed in timestamp order (input samples before the IMU sample of the
same time): the same zero-order hold and freshness limits, the same rejections
and gap restarts, the same exact discretisations (the recurrences are solved by
prefix sums, discrete.linear_recurrence; the asymmetric motor lag by a
fixed-point iteration on the spin-up/spin-down direction). Differences are
rounding (~1e-12 relative).

Limits (documented, checked): each stream's timestamps must be non-decreasing
(split a log at autopilot reboots first, :func:`split_at_reboots`); the
streaming queue limit (``max_pending``) and NUMERIC resets are not modelled;
The thrust-scale calibrator (calibration.py) is run over the same sub-sampled
accepted samples as the streaming form runs it (:func:`_calibrate`), so the
calibration events agree too. The Kalman kind has no vectorised form:
``estimate_batch`` runs the streaming filter over the merged samples.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.signal import lfilter

from companion.core.estimation.calibration import ThrustScaleCalibrator
from companion.core.estimation.discrete import linear_recurrence, lowpass_batch
from companion.core.estimation.enums import CalibrationStatus, EstimatorKind, RejectReason
from companion.core.estimation.factory import make_estimator, parse_kind
from companion.core.estimation.inputs import allocations, motor_commands_batch, setpoint_command_batch
from companion.core.estimation.outputs import CalibrationEvent, EstimatorStats
from companion.core.estimation.params import EstimatorParams
from companion.core.estimation.streaming import CALIB_PERIOD_S
from companion.core.frames import G_M_S2, FloatArray, quat_to_rot_batch
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs, ThrustSetpoint
from companion.core.vehicle import VehicleParams

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
REASONS: tuple[RejectReason, ...] = tuple(RejectReason)
_CODE = {r: i for i, r in enumerate(REASONS)}
ACCEPTED = -1
_E3 = np.array([0.0, 0.0, 1.0])


def _f(a: npt.ArrayLike | None, shape: tuple[int, ...], name: str) -> FloatArray:
    arr = np.asarray(a if a is not None else np.zeros((0, *shape[1:])), dtype=float)
    if arr.ndim != len(shape) or any(s >= 0 and s != d for s, d in zip(shape, arr.shape)):
        raise ValueError(f"BatchInputs.{name} must have shape {shape} (-1: any), got {arr.shape}")
    return arr


@dataclass(frozen=True, slots=True)
class BatchInputs:
    """Every stream as arrays, each with its own timestamps (vehicle clock, s)."""

    imu_t_s: FloatArray  # (N,)
    accel_b: FloatArray  # (N, 3) m/s^2, specific force
    gyro_b: FloatArray  # (N, 3) rad/s
    att_t_s: FloatArray  # (Na,)
    q_ned_b: FloatArray  # (Na, 4) (w, x, y, z) body-to-NED
    motor_t_s: FloatArray | None = None  # (Nm,)
    motor_outputs: FloatArray | None = None  # (Nm, n_outputs) normalised 0..1, autopilot order
    motor_n_outputs: IntArray | None = None  # (Nm,) channels given per row (rest padding); None: all
    setpoint_t_s: FloatArray | None = None  # (Ns,)
    thrust_n: FloatArray | None = None  # (Ns,) N
    pos_t_s: FloatArray | None = None  # (Np,)
    vel_ned: FloatArray | None = None  # (Np, 3) m/s
    pos_ned: FloatArray | None = None  # (Np, 3) m (only checked for finiteness)
    # when each sample takes effect, if later than its timestamp (None: at its timestamp). A sample that
    # reached the streaming estimator after an IMU sample stamped at or after its own time (a late sample)
    # is only taken at the next step; its age still counts from its timestamp. Non-decreasing, >= the
    # timestamps.
    att_from_t_s: FloatArray | None = None  # (Na,)
    motor_from_t_s: FloatArray | None = None  # (Nm,)
    pos_from_t_s: FloatArray | None = None  # (Np,)

    def __post_init__(self) -> None:
        n = _f(self.imu_t_s, (-1,), "imu_t_s").shape[0]
        _f(self.accel_b, (n, 3), "accel_b")
        _f(self.gyro_b, (n, 3), "gyro_b")
        na = _f(self.att_t_s, (-1,), "att_t_s").shape[0]
        _f(self.q_ned_b, (na, 4), "q_ned_b")
        nm = _f(self.motor_t_s, (-1,), "motor_t_s").shape[0]
        if nm:
            _f(self.motor_outputs, (nm, -1), "motor_outputs")
        ns = _f(self.setpoint_t_s, (-1,), "setpoint_t_s").shape[0]
        if ns:
            _f(self.thrust_n, (ns,), "thrust_n")
        npos = _f(self.pos_t_s, (-1,), "pos_t_s").shape[0]
        for name, count in (("att_from_t_s", na), ("motor_from_t_s", nm), ("pos_from_t_s", npos)):
            if getattr(self, name) is not None:
                _f(getattr(self, name), (count,), name)
        if npos:
            _f(self.vel_ned, (npos, 3), "vel_ned")
            if self.pos_ned is not None:
                _f(self.pos_ned, (npos, 3), "pos_ned")

    @classmethod
    def from_samples(
        cls,
        imu: Sequence[ImuSample],
        attitude: Sequence[AttitudeSample],
        motors: Sequence[MotorOutputs] = (),
        position: Sequence[LocalPosition] = (),
        setpoint: Sequence[ThrustSetpoint] = (),
    ) -> BatchInputs:
        width = max((len(m.outputs) for m in motors), default=0)
        outs = np.zeros((len(motors), width))
        for i, m in enumerate(motors):
            outs[i, : len(m.outputs)] = m.outputs
        return cls(
            imu_t_s=np.array([s.t_s for s in imu], dtype=float),
            accel_b=np.array([s.accel_b for s in imu], dtype=float).reshape(-1, 3),
            gyro_b=np.array([s.gyro_b for s in imu], dtype=float).reshape(-1, 3),
            att_t_s=np.array([s.t_s for s in attitude], dtype=float),
            q_ned_b=np.array([s.q_ned_b for s in attitude], dtype=float).reshape(-1, 4),
            motor_t_s=np.array([s.t_s for s in motors], dtype=float),
            motor_outputs=outs,
            motor_n_outputs=np.array([len(m.outputs) for m in motors], dtype=np.int64),
            setpoint_t_s=np.array([s.t_s for s in setpoint], dtype=float),
            thrust_n=np.array([s.thrust_n for s in setpoint], dtype=float),
            pos_t_s=np.array([s.t_s for s in position], dtype=float),
            vel_ned=np.array([s.vel_ned for s in position], dtype=float).reshape(-1, 3),
            pos_ned=np.array([s.pos_ned for s in position], dtype=float).reshape(-1, 3),
        )


@dataclass(frozen=True, slots=True)
class BatchResult:
    """Per IMU sample. Rows that produced no estimate (``accepted`` False) hold zeros."""

    kind: EstimatorKind
    t_s: FloatArray  # (N,)
    force_ned: FloatArray  # (N, 3) N
    torque_ned: FloatArray  # (N, 3) N m
    torque_b: FloatArray  # (N, 3) N m
    force_b: FloatArray  # (N, 3) N
    accepted: BoolArray  # (N,) the streaming step returned a WrenchEstimate
    valid: BoolArray  # (N,) accepted and past warm-up
    drag_compensated: BoolArray  # (N,)
    reject_code: IntArray  # (N,) ACCEPTED (-1) or an index into REASONS
    stats: EstimatorStats
    covariance: FloatArray | None = None  # (N, 6, 6), Kalman only
    # the estimate's interval (s, 0 at the start of a run) and the attitude it used (w, x, y, z), as
    # WrenchEstimate.dt_s / q_ned_b (zeros where not accepted)
    dt_s: FloatArray | None = None  # (N,)
    q_ned_b: FloatArray | None = None  # (N, 4)
    calibration: tuple[CalibrationEvent, ...] = ()  # the thrust-scale calibrator's events, oldest first
    calibration_status: CalibrationStatus = CalibrationStatus.UNKNOWN  # after the last sample

    def reason(self, i: int) -> RejectReason | None:
        c = int(self.reject_code[i])
        return None if c == ACCEPTED else REASONS[c]


def split_at_reboots(t_s: npt.ArrayLike, backwards_tol_s: float = 0.1) -> list[slice]:
    """Slices of ``t_s`` between backwards jumps of more than ``backwards_tol_s`` (autopilot reboots)."""
    t = np.asarray(t_s, dtype=float)
    fin = np.flatnonzero(np.isfinite(t))
    cuts: list[int] = []
    start = 0
    while True:
        seg = fin[fin >= start]
        if seg.size < 2:
            break
        ts = t[seg]
        back = np.flatnonzero(ts[1:] < np.maximum.accumulate(ts)[:-1] - backwards_tol_s)
        if back.size == 0:
            break
        start = int(seg[back[0] + 1])
        cuts.append(start)
    bounds = [0, *cuts, t.shape[0]]
    return [slice(lo, hi) for lo, hi in itertools.pairwise(bounds)]


# ------------------------------------------------------------------ streams


def _check_sorted(t: FloatArray, name: str) -> None:
    if t.size > 1 and np.any(np.diff(t) < 0):
        raise ValueError(f"{name} timestamps must be non-decreasing; split the log at reboots (split_at_reboots)")


def _held(stream_t: FloatArray, t: FloatArray, max_age: float,
          stamp: FloatArray | None = None) -> tuple[IntArray, BoolArray]:
    """Index of the sample in effect at each ``t`` (ZOH, latest in effect at or before t) and its freshness.

    ``stream_t``: when each sample takes effect; ``stamp``: its timestamp, for the age (default the same)."""
    if stamp is None:
        stamp = stream_t
    if stream_t.shape == t.shape and np.array_equal(stream_t, t) and (stamp is stream_t or np.array_equal(stamp, t)):
        # stamped with the IMU (common)
        return np.arange(t.shape[0]), np.ones(t.shape[0], dtype=bool)
    j = np.searchsorted(stream_t, t, side="right") - 1
    ok = j >= 0
    jj = np.where(ok, j, 0)
    if stream_t.size:
        age = t - stamp[jj]
        ok &= (age >= 0.0) & (age <= max_age)
    else:
        ok[:] = False
    return jj, ok


_LAG_SUB = 4096  # pieces per fixed-point solve: small arrays stay in cache, regions converge separately


def _lag_speeds(oc: FloatArray, h: FloatArray, om0: FloatArray, tu: float, td: float) -> tuple[FloatArray, BoolArray]:
    """Rotor speeds (L+1, n) at the piece boundaries of the asymmetric first-order lag, and the directions.

    ``Omega_{i+1} = oc_i + (Omega_i - oc_i) e^{-h_i / tau_i}`` with ``tau_i = tu`` if
    ``Omega_i < oc_i`` else ``td`` (InputChannel.advance's rule). Linear once the
    directions are known: guess them, solve (discrete.linear_recurrence), re-derive,
    repeat until they agree (a few passes); done in sub-ranges for cache locality.
    """
    L, n = oc.shape
    hh = h[:, None]
    dec_u = hh / tu if tu > 0.0 else np.full_like(hh, 1e3)  # tau = 0: no lag
    dec_d = hh / td if td > 0.0 else np.full_like(hh, 1e3)
    a_u = np.exp(-dec_u)
    a_d = np.exp(-dec_d)
    span = np.maximum(dec_u, dec_d)[:, 0]
    # initial guess of the directions: a symmetric lag (one constant-coefficient C filter pass)
    tm = 0.5 * (tu + td)
    a_m = math.exp(-float(h.mean()) / tm) if tm > 0.0 else 0.0
    om = np.empty((L + 1, n))
    om[0] = om0
    up_all = np.empty(oc.shape, dtype=bool)
    for s0 in range(0, L, _LAG_SUB):
        s1 = min(s0 + _LAG_SUB, L)
        ocs = oc[s0:s1]
        ad = a_d[s0:s1]
        da = a_u[s0:s1] - ad  # selecting by arithmetic (x_d + up (x_u - x_d)) beats np.where here
        bd = (1.0 - ad) * ocs
        db = -da * ocs  # (1 - a_u) oc - (1 - a_d) oc
        x0 = om[s0]
        seg = om[s0 + 1 : s1 + 1]
        guess, _ = lfilter([1.0 - a_m], [1.0, -a_m], ocs, axis=0, zi=(a_m * x0)[None, :])
        up = up_all[s0:s1]
        up[0] = x0 < ocs[0]
        np.less(guess[:-1], ocs[1:], out=up[1:])
        new_up = np.empty_like(up)
        a_sel = np.empty(ocs.shape)
        b_sel = np.empty(ocs.shape)
        sp = span[s0:s1]
        for it in range(60):
            np.multiply(up, da, out=a_sel)
            a_sel += ad
            np.multiply(up, db, out=b_sel)
            b_sel += bd
            linear_recurrence(sp, b_sel, x0, a_sel, sp, out=seg)
            np.less(om[s0:s1], ocs, out=new_up)  # below the command: spinning up
            if np.array_equal(new_up, up):
                break
            # after a few passes only rounding can still flip pieces where the rotor sits on its
            # command; those do not matter (usually converged by then: not even checked)
            done = it >= 3 and not ((new_up != up) & (np.abs(om[s0:s1] - ocs) > 1e-9 * (1.0 + np.abs(ocs)))).any()
            up[...] = new_up
            if done:
                break
    return om, up_all


def _channel_mean(
    T: FloatArray,
    s_t: FloatArray,
    cmd: FloatArray,
    B: FloatArray,
    lag: bool,
    tau_up: float,
    tau_down: float,
    om0: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Mean control wrench over each ``(T_{k-1}, T_k]`` (len(T)-1, 6) and the rotor speeds at ``T[-1]``.

    ``cmd`` (S, n) commanded speeds stamped ``s_t`` (sorted, first at or before
    ``T[0]``), zero-order held; ``om0`` the rotor speeds at ``T[0]`` (motor lag only).
    """
    if s_t.shape[0] == T.shape[0] and np.array_equal(s_t, T):  # commands stamped at the IMU times
        G = T
        oc = cmd[:-1]
    else:
        inner = s_t[int(np.searchsorted(s_t, T[0], side="right")) : int(np.searchsorted(s_t, T[-1], side="right"))]
        G = T
        if inner.size:  # sub-interval boundaries: IMU times plus command times between them
            at = np.minimum(np.searchsorted(T, inner), T.shape[0] - 1)
            extra = inner[T[at] != inner]  # a command stamped at an IMU time adds no boundary
            if extra.size:
                G = np.union1d(T, extra)
        oc = cmd[np.searchsorted(s_t, G[:-1], side="right") - 1]  # (L, n) command on each sub-interval
    single = G is T  # one piece per IMU interval
    h = np.diff(G)
    if not (lag and (tau_up > 0.0 or tau_down > 0.0)):
        if single:  # the held command's wrench, exactly as the streaming form returns it
            return _mat_t(oc * oc, B), oc[-1]
        U = oc * oc * h[:, None]
        om_end = oc[-1]
    else:
        tu = max(tau_up, 0.0)
        td = max(tau_down, 0.0)
        om, up = _lag_speeds(oc, h, om0, tu, td)
        d = om[:-1] - oc
        hh = h[:, None]
        # int Omega^2 = h oc^2 + tau q d (2 oc + d (1 - q/2)), q = 1 - e^{-h/tau} (discrete.lag_piece);
        # tau = 0 or d = 0 leave h oc^2, as the streaming form does
        q_u = -np.expm1(-hh / tu) if tu > 0.0 else np.ones_like(hh)
        q_d = -np.expm1(-hh / td) if td > 0.0 else np.ones_like(hh)
        C = up * (tu * q_u - td * q_d)
        C += td * q_d
        K = up * (0.5 * (q_d - q_u))
        K += 1.0 - 0.5 * q_d
        U = oc * oc
        U *= hh
        inner_term = K * d
        inner_term += 2.0 * oc
        inner_term *= d
        inner_term *= C
        U += inner_term
        om_end = om[-1]
    if not single:
        pos = np.searchsorted(G, T)
        U = np.add.reduceat(U, pos[:-1], axis=0)
    W = _mat_t(U, B)
    W /= np.diff(T)[:, None]
    return W, om_end


# ---------------------------------------------------------------- estimate


def _take(a: FloatArray, idx: IntArray) -> FloatArray:
    """``a[idx]``, as a view when ``idx`` is a run of consecutive indices (the usual case)."""
    if idx.size and int(idx[-1]) - int(idx[0]) == idx.size - 1 and (idx.size < 3 or bool(np.all(np.diff(idx) == 1))):
        return a[int(idx[0]) : int(idx[-1]) + 1]
    return a[idx]


def _mat_t(x: FloatArray, M: FloatArray) -> FloatArray:
    """``x @ M.T`` for a small ``M`` without BLAS (its threads stall on a loaded 2-core machine).

    Rows of ``M`` that are all zero (f_x, f_y of a multirotor's allocation) are skipped.
    """
    out = np.zeros((x.shape[0], M.shape[0]))
    for r in range(M.shape[0]):
        row = M[r]
        nz = np.flatnonzero(row)
        if nz.size == 0:
            continue
        col = out[:, r]
        np.multiply(x[:, nz[0]], row[nz[0]], out=col)
        for j in nz[1:]:
            col += x[:, j] * row[j]
    return out


def _lowpass(k_rad_s: float, dt_s: FloatArray, u: FloatArray, x0: FloatArray) -> FloatArray:
    """discrete.lowpass_batch; a gain so high that ``1 - e^{-K dt}`` is 1 for every interval (the pipeline's
    per-sample estimator) passes ``u`` through (the streaming form's ``x + 1 (u - x)``, to rounding) instead of
    restarting the prefix products at every sample."""
    if dt_s.size and -math.expm1(-k_rad_s * float(dt_s.min())) == 1.0:
        return u.copy()
    return lowpass_batch(k_rad_s, dt_s, u, x0)


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


def _rot(R: FloatArray, v: FloatArray) -> FloatArray:
    return np.einsum("nij,nj->ni", R, v)


def _rot_t(R: FloatArray, v: FloatArray) -> FloatArray:
    return np.einsum("nji,nj->ni", R, v)


@dataclass(frozen=True, slots=True)
class _Channel:
    """An input-wrench stream: when each sample takes effect, raw values, allocation, raw -> commanded speeds,
    and the timestamps (for the age)."""

    t: FloatArray
    raw: FloatArray
    B: FloatArray
    to_cmd: Callable[[FloatArray], FloatArray]
    stamp: FloatArray

    def cmd(self, i0: int, i1: int) -> FloatArray:
        return self.to_cmd(self.raw[i0:i1])


def _from(from_t: npt.ArrayLike | None, t: FloatArray) -> FloatArray:
    """When each sample takes effect: ``from_t`` if given (never before its timestamp), else its timestamp."""
    if from_t is None:
        return t
    f = np.asarray(from_t, dtype=float)
    return np.where(f > t, f, t)


class _Streams:
    """Cleaned, validated input streams (rejected input samples removed and counted)."""

    def __init__(self, vehicle: VehicleParams, p: EstimatorParams, inp: BatchInputs) -> None:
        g = p.gating
        self.rej_inputs: dict[RejectReason, int] = dict.fromkeys(RejectReason, 0)
        self.renorm = 0
        # attitude
        t = np.asarray(inp.att_t_s, dtype=float)
        q = np.asarray(inp.q_ned_b, dtype=float).reshape(-1, 4)
        fin = np.isfinite(t) & np.all(np.isfinite(q), axis=1)
        n = np.sqrt(np.sum(q * q, axis=1))
        good = fin & (np.abs(n - 1.0) <= g.quat_norm_tol)
        self._count(RejectReason.NON_FINITE, ~fin)
        self._count(RejectReason.BAD_QUATERNION, fin & ~good)
        renorm = good & (np.abs(n - 1.0) > 1e-12)
        self.renorm = int(renorm.sum())
        qn = np.where(renorm[:, None], q / np.where(n > 0, n, 1.0)[:, None], q)
        self.att_t = t[good]
        self.att_from = _from(inp.att_from_t_s, t)[good]
        self.q = qn[good]
        _check_sorted(self.att_t, "attitude")
        _check_sorted(self.att_from, "attitude (in effect from)")

        B_m, B_s = allocations(vehicle, p.input_model, p.thrust_scale)
        self.channels: list[_Channel] = []
        if B_m is not None:
            mt = np.asarray(inp.motor_t_s if inp.motor_t_s is not None else np.zeros(0), dtype=float)
            mo = np.asarray(inp.motor_outputs, dtype=float) if mt.size else np.zeros((0, vehicle.n_rotors))
            width = mo.shape[1]
            given = (
                np.asarray(inp.motor_n_outputs, dtype=np.int64)
                if inp.motor_n_outputs is not None
                else np.full(mt.size, width, dtype=np.int64)
            )
            # streaming: NON_FINITE if the timestamp or any given channel is, then WRONG_SIZE if too few
            fin = np.isfinite(mt) & np.isfinite(mo.sum(axis=1))  # fast path; a NaN/Inf poisons the sum
            if not fin.all():  # look closer: padding beyond a row's length, or overflowing huge values
                in_row = np.arange(width)[None, :] < given[:, None]
                fin = np.isfinite(mt) & np.all(np.isfinite(mo) | ~in_row, axis=1)
            need = (max(vehicle.motor_order) + 1) if vehicle.motor_order else vehicle.n_rotors
            wide = given >= need
            self._count(RejectReason.NON_FINITE, ~fin)
            self._count(RejectReason.WRONG_SIZE, fin & ~wide)
            keep = fin & wide
            mf = _from(inp.motor_from_t_s if mt.size else None, mt)
            if not keep.all():
                mt, mo, mf = mt[keep], mo[keep], mf[keep]
            if width < need:
                mo = np.zeros((0, need))
            _check_sorted(mt, "motor output")
            _check_sorted(mf, "motor output (in effect from)")
            # commanded speeds are computed per block (Channel.cmd): no stream-sized temporaries
            self.channels.append(_Channel(mf, mo, B_m, lambda o: motor_commands_batch(vehicle, o), mt))
        if B_s is not None:
            st = np.asarray(inp.setpoint_t_s if inp.setpoint_t_s is not None else np.zeros(0), dtype=float)
            th = np.asarray(inp.thrust_n if st.size else np.zeros(0), dtype=float)
            fin = np.isfinite(st) & np.isfinite(th)
            rng = fin & (th >= -1e-6) & (th <= g.max_thrust_factor * vehicle.thrust_max_n)
            self._count(RejectReason.NON_FINITE, ~fin)
            self._count(RejectReason.OUT_OF_RANGE, fin & ~rng)
            st, th = st[rng], th[rng]
            _check_sorted(st, "setpoint")
            self.channels.append(_Channel(st, th, B_s, lambda x: setpoint_command_batch(vehicle, x), st))
        # position
        pt = np.asarray(inp.pos_t_s if inp.pos_t_s is not None else np.zeros(0), dtype=float)
        pv = np.asarray(inp.vel_ned if pt.size else np.zeros((0, 3)), dtype=float).reshape(-1, 3)
        pp = np.asarray(inp.pos_ned if (pt.size and inp.pos_ned is not None) else np.zeros((pt.size, 3)), dtype=float)
        fin = np.isfinite(pt) & np.all(np.isfinite(pv), axis=1) & np.all(np.isfinite(pp), axis=1)
        rng = fin & (np.sum(pv * pv, axis=1) <= g.max_speed_m_s**2)
        self._count(RejectReason.NON_FINITE, ~fin)
        self._count(RejectReason.OUT_OF_RANGE, fin & ~rng)
        self.pos_t = pt[rng]
        self.pos_from = _from(inp.pos_from_t_s if pt.size else None, pt)[rng]
        self.vel = pv[rng]
        _check_sorted(self.pos_t, "position")
        _check_sorted(self.pos_from, "position (in effect from)")

    def _count(self, reason: RejectReason, mask: BoolArray) -> None:
        self.rej_inputs[reason] += int(np.count_nonzero(mask))


_BLOCK = 65536  # samples per vectorised block: bounded temporaries, reused between blocks (fresh pages are slow)


def estimate_batch(
    kind: EstimatorKind | str,
    vehicle: VehicleParams,
    params: EstimatorParams | None,
    inputs: BatchInputs,
    calibrator: ThrustScaleCalibrator | None = None,
) -> BatchResult:
    """Run an estimator over whole arrays; equal (to rounding) to the streaming form fed in time order.

    ``calibrator``: the thrust-scale calibrator to continue (its status and landed reference carry over, as
    a streaming estimator's do across :meth:`~StreamingEstimator.reset`); by default a new one when
    ``params.calibration.enabled``. The Kalman kind's streaming fallback always runs its own.
    """
    k = parse_kind(kind)
    p = params if params is not None else EstimatorParams()
    if k is EstimatorKind.KALMAN:
        return _batch_by_streaming(k, vehicle, p, inputs)
    # huge or non-finite inputs are expected here: they are detected and rejected, not warned about
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _estimate_batch(k, vehicle, p, inputs, calibrator)


def _estimate_batch(k: EstimatorKind, vehicle: VehicleParams, p: EstimatorParams, inputs: BatchInputs,
                    calibrator: ThrustScaleCalibrator | None = None) -> BatchResult:
    g = p.gating
    st = _Streams(vehicle, p, inputs)
    t = np.asarray(inputs.imu_t_s, dtype=float)
    acc = np.asarray(inputs.accel_b, dtype=float)
    gyr = np.asarray(inputs.gyro_b, dtype=float)
    N = t.shape[0]
    code = np.full(N, ACCEPTED, dtype=np.int64)

    # 1. IMU values (the chained comparison of the streaming form: NaN fails it)
    in_range = (np.einsum("ij,ij->i", acc, acc) <= g.max_accel_m_s2**2) & (
        np.einsum("ij,ij->i", gyr, gyr) <= g.max_gyro_rad_s**2
    )
    if not in_range.all():
        vals_finite = np.all(np.isfinite(acc), axis=1) & np.all(np.isfinite(gyr), axis=1)
        code[~in_range & vals_finite] = _CODE[RejectReason.OUT_OF_RANGE]
        code[~in_range & ~vals_finite] = _CODE[RejectReason.NON_FINITE]
    tfin = np.isfinite(t)
    code[in_range & ~tfin] = _CODE[RejectReason.NON_FINITE]
    ok = in_range & tfin
    io = np.flatnonzero(ok)
    to = t[io]
    _check_sorted(to, "IMU")

    # 2. freshness of each stream at each IMU time; the first failing one names the reason
    ja, fresh = _held(st.att_from, to, g.max_age_attitude_s, st.att_t)
    stale = np.full(io.shape[0], _CODE[RejectReason.STALE_ATTITUDE])
    for ch in st.channels:
        _, fc = _held(ch.t, to, g.max_age_input_s, ch.stamp)
        stale[fresh & ~fc] = _CODE[RejectReason.STALE_INPUT]
        fresh &= fc
    jp, fp = _held(st.pos_from, to, g.max_age_position_s, st.pos_t)
    needs_vel = k is EstimatorKind.MOMENTUM
    if needs_vel:
        stale[fresh & ~fp] = _CODE[RejectReason.STALE_VELOCITY]
        fresh &= fp

    # 3. the dt / gap / run logic of StreamingEstimator.step, vectorised for non-decreasing time:
    # a sample is compared with the last fresh one; a stale sample more than max_gap_s after it
    # ends the run (GAP), so the next fresh sample starts a new run without a GAP of its own.
    n = io.shape[0]
    idx = np.arange(n)
    last_fresh = np.maximum.accumulate(np.where(fresh, idx, -1))
    prev_fresh = np.empty(n, dtype=np.int64)
    prev_fresh[:1] = -1
    prev_fresh[1:] = last_fresh[:-1]
    has_prev = prev_fresh >= 0
    dtp = np.where(has_prev, to - to[np.maximum(prev_fresh, 0)], 0.0)
    gapc = has_prev & (dtp > g.max_gap_s)
    stale_gap_before = np.zeros(n, dtype=bool)
    stale_gap_before[1:] = (idx[:-1] > prev_fresh[1:]) & gapc[:-1]
    running = has_prev & ~stale_gap_before
    npd = running & (dtp <= 0.0)
    gap = running & ~npd & gapc
    start = fresh & (~running | gap)
    update = fresh & running & ~npd & ~gap
    rc = np.where(fresh, ACCEPTED, stale)
    rc[npd] = _CODE[RejectReason.NON_POSITIVE_DT]
    rc[gap] = _CODE[RejectReason.GAP]
    code[io] = rc

    force = np.zeros((N, 3))
    torque_b = np.zeros((N, 3))
    torque_ned = np.zeros((N, 3))
    force_b = np.zeros((N, 3))
    valid = np.zeros(N, dtype=bool)
    drag_used = np.zeros(N, dtype=bool)
    dt_out = np.zeros(N)
    q_out = np.zeros((N, 4))
    calib = calibrator
    if calib is None and p.calibration.enabled:
        calib = ThrustScaleCalibrator(p.calibration, vehicle.mass_kg, p.thrust_scale)
    cal_events: list[CalibrationEvent] = []
    ctx = _Ctx(k, vehicle, p, st, acc, gyr)
    ci = np.flatnonzero(start | update)  # samples that touch the estimator state
    starts = np.flatnonzero(start[ci])
    for s0, s1 in zip(starts.tolist(), [*starts[1:].tolist(), ci.size]):
        sel = ci[s0:s1]  # one run, positions in the IMU-ok list
        run = _Run(ctx, to[sel], ja[sel], jp[sel], fp[sel])
        run_rows = io[sel]
        dt_out[run_rows[1:]] = np.diff(run.T)
        q_out[run_rows] = _take(st.q, run.ja)
        if calib is not None:
            if s0 > 0:  # a restart after a gap (StreamingEstimator._reset_run)
                calib.reset_phase()
            run.calib = _CalibFeed(calib, run.T, cal_events)
        for b0 in range(0, sel.size, _BLOCK):
            b1 = min(b0 + _BLOCK, sel.size)
            lo = max(b0 - 1, 0)  # one sample of overlap for the differences
            rows_i = io[sel[b0:b1]]
            rows: IntArray | slice = rows_i
            if rows_i[-1] - rows_i[0] == rows_i.size - 1:  # contiguous: slices are much cheaper
                rows = slice(int(rows_i[0]), int(rows_i[-1]) + 1)
            f_blk, m_blk, R_blk = run.block(lo, b0, b1, io[sel[lo:b1]])
            if run.calib is not None and f_blk.shape[0]:
                run.calib.feed(b0, b1, run.blk_a, _take(gyr, rows_i), _take(st.q, run.ja[b0:b1]), run.blk_thrust,
                               run.vfresh[b0:b1], _take(st.vel, run.jp[b0:b1]) if st.vel.shape[0] else None)
            force[rows] = f_blk
            torque_b[rows] = m_blk
            torque_ned[rows] = _rot(R_blk, m_blk)
            force_b[rows] = _rot_t(R_blk, f_blk)
            valid[rows] = run.T[b0:b1] - run.T[0] >= p.warmup_effective_s
            drag_used[rows] = run.vfresh[b0:b1] & ctx.use_drag
        if gap[sel[0]]:  # a gap restart yields no estimate
            r0 = io[sel[0]]
            force[r0] = torque_b[r0] = torque_ned[r0] = force_b[r0] = 0.0
            valid[r0] = drag_used[r0] = False
    accepted = code == ACCEPTED
    nonfinite = accepted & ~(np.all(np.isfinite(force), axis=1) & np.all(np.isfinite(torque_b), axis=1))
    if nonfinite.any():  # cannot happen with gated inputs; never hand out non-finite values
        for arr in (force, torque_b, torque_ned, force_b):
            arr[nonfinite] = 0.0
        code[nonfinite] = _CODE[RejectReason.NUMERIC]
        accepted &= ~nonfinite
    valid &= accepted
    drag_used &= accepted
    rej_steps = dict.fromkeys(RejectReason, 0)
    for c, cnt in zip(*np.unique(code[code != ACCEPTED], return_counts=True)):
        rej_steps[REASONS[int(c)]] = int(cnt)
    stats = EstimatorStats(
        steps=N,
        accepted=int(accepted.sum()),
        resets=int(np.count_nonzero(gap)),
        rejected_steps=rej_steps,
        rejected_inputs=st.rej_inputs,
        renormalised_quaternions=st.renorm,
        late_inputs=0,
        dropped_inputs=0,
    )
    dt_out[~accepted] = 0.0
    q_out[~accepted] = 0.0
    return BatchResult(k, t.copy(), force, torque_ned, torque_b, force_b, accepted, valid, drag_used, code, stats,
                       dt_s=dt_out, q_ned_b=q_out, calibration=tuple(cal_events),
                       calibration_status=calib.status if calib is not None else CalibrationStatus.UNKNOWN)


class _CalibFeed:
    """The thrust-scale calibrator of one run, fed as StreamingEstimator._finish feeds it: every update
    (not the start) adds its interval, and once the sum reaches CALIB_PERIOD_S the calibrator gets that
    sample (centre-of-mass specific force, rates, attitude, modelled thrust, speed) with the summed interval."""

    __slots__ = ("T", "acc_dt", "cal", "events")

    def __init__(self, cal: ThrustScaleCalibrator, T: FloatArray, events: list[CalibrationEvent]) -> None:
        self.cal = cal
        self.T = T
        self.events = events
        self.acc_dt = 0.0

    def feed(self, b0: int, b1: int, a_cm: FloatArray, gyro: FloatArray, q: FloatArray, thrust: FloatArray,
             vfresh: BoolArray, vel: FloatArray | None) -> None:
        """Run samples ``b0..b1-1`` (row 0 of the run is its start and feeds nothing); the arrays hold one
        row per sample of that range (``thrust``: the modelled thrust, the interval's mean)."""
        cal = self.cal
        T = self.T
        lo = max(b0, 1)
        if lo >= b1:
            return
        acc_dt = self.acc_dt
        picks: list[tuple[int, float]] = []
        for j, d in enumerate((T[lo:b1] - T[lo - 1 : b1 - 1]).tolist()):  # the running sum, as streaming adds it
            acc_dt += d
            if acc_dt >= CALIB_PERIOD_S:
                picks.append((j + lo - b0, acc_dt))
                acc_dt = 0.0
        self.acc_dt = acc_dt
        if not picks:
            return
        idx = [i for i, _ in picks]
        ts = T[b0:b1][idx].tolist()
        a = a_cm[idx].tolist()
        g = gyro[idx].tolist()
        Rs = quat_to_rot_batch(q[idx]).reshape(-1, 9).tolist()  # frames.rot_f's arithmetic, vectorised
        th = thrust[idx].tolist()
        if vel is not None:
            v = vel[idx].tolist()
            fresh = vfresh[idx].tolist()
        else:
            v = [[0.0, 0.0, 0.0]] * len(idx)
            fresh = [False] * len(idx)
        for (_, acc), ti, ai, gi, Ri, thi, vi, fr in zip(picks, ts, a, g, Rs, th, v, fresh):
            speed2 = vi[0] * vi[0] + vi[1] * vi[1] + vi[2] * vi[2] if fr else None
            cal.update(ti, acc, (ai[0], ai[1], ai[2]), (gi[0], gi[1], gi[2]), tuple(Ri), thi, speed2)
        if cal.events:
            self.events.extend(cal.events)
            cal.events.clear()


class _Ctx:
    """What every run of one batch call shares."""

    def __init__(
        self,
        kind: EstimatorKind,
        vehicle: VehicleParams,
        p: EstimatorParams,
        st: _Streams,
        acc: FloatArray,
        gyr: FloatArray,
    ) -> None:
        self.kind = kind
        self.p = p
        self.st = st
        self.acc = acc
        self.gyr = gyr
        self.m = vehicle.mass_kg
        self.I = np.asarray(vehicle.inertia_kg_m2, dtype=float)
        diag = np.diag(self.I)
        self.I_diag: FloatArray | None = diag.copy() if np.array_equal(self.I, np.diag(diag)) else None
        self.tau_up = vehicle.tau_up_s
        self.tau_down = vehicle.tau_down_s
        self.d_drag = np.asarray(vehicle.drag_lin_b, dtype=float)
        self.use_drag = p.drag and bool(np.any(self.d_drag != 0.0))
        self.r_imu = np.asarray(vehicle.imu_pos_b, dtype=float)
        self.lever = bool(np.any(self.r_imu != 0.0)) if p.lever_arm is None else p.lever_arm


class _Run:
    """One run (start .. next reset) processed block by block with the filter states carried."""

    def __init__(self, ctx: _Ctx, T: FloatArray, ja: IntArray, jp: IntArray, vfresh: BoolArray) -> None:
        self.c = ctx
        self.T = T
        self.ja = ja
        self.jp = jp
        self.vfresh = vfresh
        st = ctx.st
        self.vel_t = st.pos_t[jp] if st.pos_t.size else np.zeros(T.shape[0])
        # rotors settled on the command in effect at the start (InputChannel.start)
        self.om: list[FloatArray] = []
        self.w0 = np.zeros(6)
        for ch in st.channels:
            j0 = int(np.searchsorted(ch.t, T[0], side="right") - 1)
            c0 = ch.cmd(j0, j0 + 1)[0]
            self.om.append(c0)
            self.w0 += ch.B @ (c0**2)
        self.f = np.zeros(3)  # low-pass states: force (or LPF(r'')) and torque (or LPF(w'))
        self.tq = np.zeros(3)
        # momentum observer, translational: the window state of momentum.py
        self.carry = np.zeros(3)
        self.t_ref = float(self.vel_t[0])
        self.v_ref = st.vel[jp[0]].copy() if st.vel.shape[0] else np.zeros(3)
        self.pre = float(T[0] - self.vel_t[0])
        self.calib: _CalibFeed | None = None
        # the last block's centre-of-mass specific force and modelled thrust (mean over each interval; NaN at
        # the run's start), one row per block sample, for the calibrator
        self.blk_a = np.zeros((0, 3))
        self.blk_thrust = np.zeros(0)

    def block(self, lo: int, b0: int, b1: int, rows: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Force (NED), body torque and R of samples ``b0..b1-1``; ``lo`` is ``b0 - 1`` except at the start."""
        c = self.c
        st = c.st
        kind = c.kind
        m = c.m
        T = self.T[lo:b1]
        R = quat_to_rot_batch(_take(st.q, self.ja[lo:b1]))
        a = _take(c.acc, rows)
        w = _take(c.gyr, rows)
        dt = np.diff(T)
        nb = b1 - lo
        drag_b = np.zeros((nb, 3))
        vel = _take(st.vel, self.jp[lo:b1]) if st.vel.shape[0] else np.zeros((nb, 3))
        if c.use_drag:
            drag_b = np.where(self.vfresh[lo:b1, None], -c.d_drag * _rot_t(R, vel), 0.0)
        if c.lever:  # a_cm = a - w' x r - w x (w x r), w' from the gyro's backward difference
            wd = np.zeros_like(w)
            wd[1:] = np.diff(w, axis=0) / dt[:, None]
            if lo == b0:
                wd[0] = 0.0  # the start of a run has no previous sample
            rr = np.broadcast_to(c.r_imu, w.shape)
            a = a - _cross(wd, rr) - _cross(w, _cross(w, rr))
        avg = np.zeros((nb - 1, 6))
        for i, ch in enumerate(st.channels):
            if nb > 1:  # only the stream samples in effect during the block
                i0 = max(int(np.searchsorted(ch.t, T[0], side="right")) - 1, 0)
                i1 = int(np.searchsorted(ch.t, T[-1], side="right"))
                mean, self.om[i] = _channel_mean(
                    T, ch.t[i0:i1], ch.cmd(i0, i1), ch.B, c.p.motor_lag, c.tau_up, c.tau_down, self.om[i]
                )
                avg += mean
        force = np.zeros((nb, 3))
        torque = np.zeros((nb, 3))
        first = lo == b0  # the block starts the run: row 0 is the start (zero estimate)
        if self.calib is not None:
            self.blk_a = a if first else a[1:]
            self.blk_thrust = np.concatenate(([math.nan], -avg[:, 2])) if first else -avg[:, 2]
        if nb > 1:
            kf, km = c.p.k_i_force_rad_s, c.p.k_i_torque_rad_s
            mom = w * c.I_diag if c.I_diag is not None else _mat_t(w, c.I)  # p = I w
            cor = _cross(w, mom)  # w x (I w)
            if kind in (EstimatorKind.HYBRID, EstimatorKind.MOMENTUM):
                # (12) exact: mean external torque over each interval, then the exact low-pass
                ebar = np.diff(mom, axis=0) / dt[:, None] - avg[:, 3:] + 0.5 * (cor[1:] + cor[:-1])
                torque[1:] = _lowpass(km, dt, ebar, self.tq)
                self.tq = torque[-1].copy()
            if kind is EstimatorKind.HYBRID:
                f_raw = _rot(R[1:], m * a[1:] - avg[:, :3] - drag_b[1:])  # (11)
                force[1:] = _lowpass(kf, dt, f_raw, self.f)
                self.f = force[-1].copy()
            elif kind is EstimatorKind.MOMENTUM:
                force[1:] = self._momentum(T, dt, R, avg, drag_b, vel, lo, b1, first)
            elif kind is EstimatorKind.ACCELERATION:
                if first:  # start where the force estimate is zero
                    self.f = (R[0] @ (self.w0[:3] + drag_b[0])) / m + G_M_S2 * _E3
                rdd = _rot(R[1:], a[1:]) + G_M_S2 * _E3
                acc_f = _lowpass(kf, dt, rdd, self.f)
                self.f = acc_f[-1].copy()
                force[1:] = m * acc_f - m * G_M_S2 * _E3 - _rot(R[1:], avg[:, :3] + drag_b[1:])
                wd_f = _lowpass(km, dt, np.diff(w, axis=0) / dt[:, None], self.tq)
                self.tq = wd_f[-1].copy()
                Iwd = wd_f * c.I_diag if c.I_diag is not None else _mat_t(wd_f, c.I)
                torque[1:] = Iwd + 0.5 * (cor[1:] + cor[:-1]) - avg[:, 3:]
        if not first:
            return force[1:], torque[1:], R[1:]
        force[0] = 0.0
        torque[0] = 0.0
        return force, torque, R

    def _momentum(
        self,
        T: FloatArray,
        dt: FloatArray,
        R: FloatArray,
        avg: FloatArray,
        drag_b: FloatArray,
        vel: FloatArray,
        lo: int,
        b1: int,
        first: bool,
    ) -> FloatArray:
        """Translational momentum residual (momentum.py) over the block's intervals, state carried."""
        m = self.c.m
        vt = self.vel_t[lo:b1]
        # known force rate per interval: trapezoid of R f_b, gravity, drag at the newest attitude
        kr = 0.5 * _rot(R[1:] + R[:-1], avg[:, :3]) + m * G_M_S2 * _E3 + _rot(R[1:], drag_b[1:])
        span = dt.copy()
        if first:
            span[0] += self.pre  # the first interval of a run also covers (t_ref, t_start]
        contrib = kr * span[:, None]  # row i: interval ending at block sample i + 1
        nrow = contrib.shape[0]
        new = np.flatnonzero(vt[1:] != vt[:-1])  # rows whose end sample sees a new velocity sample
        out = np.empty((nrow, 3))
        if new.size == 0:
            self.carry = self.carry + contrib.sum(axis=0)
            out[:] = self.f
            return out
        over = (T[1:][new] - vt[1:][new])[:, None]
        carry_out = kr[new] * over
        carry_in = np.vstack([self.carry[None, :], carry_out[:-1]])
        lo_rows = np.concatenate([[0], new[:-1] + 1])
        padded = np.vstack([contrib, np.zeros((1, 3))])
        sums = np.add.reduceat(padded, np.concatenate([lo_rows, [new[-1] + 1]]), axis=0)[:-1]
        A = carry_in + sums - carry_out
        t_ref = np.concatenate([[self.t_ref], vt[1:][new[:-1]]])
        v_ref = np.vstack([self.v_ref[None, :], vel[1:][new[:-1]]])
        window = vt[1:][new] - t_ref
        pos_w = window > 0.0
        fbar = (m * (vel[1:][new] - v_ref) - A) / np.where(pos_w, window, 1.0)[:, None]
        dec = np.where(pos_w, self.c.p.k_i_force_rad_s * window, 0.0)
        alpha = -np.expm1(-dec)
        rho = linear_recurrence(dec, alpha[:, None] * np.where(pos_w[:, None], fbar, 0.0), self.f)
        which = np.searchsorted(new, np.arange(nrow), side="right") - 1  # ZOH between updates
        out[:] = self.f
        out[which >= 0] = rho[which[which >= 0]]
        tail = contrib[new[-1] + 1 :].sum(axis=0)
        self.carry = carry_out[-1] + tail
        self.t_ref = float(vt[1:][new[-1]])
        self.v_ref = vel[1:][new[-1]].copy()
        self.f = rho[-1].copy()
        return out


def _tup(a: npt.ArrayLike) -> tuple[float, ...]:
    return tuple(float(x) for x in np.asarray(a, dtype=float))


def _merged_samples(inp: BatchInputs) -> list[tuple[float, int, int, object]]:
    """Every sample as ``(t, is_imu, row, sample)`` in the streaming feed order."""
    ev: list[tuple[float, int, int, object]] = []
    for i, tt in enumerate(np.asarray(inp.att_t_s, dtype=float)):
        ev.append((float(tt), 0, i, AttitudeSample(float(tt), _tup(inp.q_ned_b[i]))))  # type: ignore[arg-type]
    if inp.motor_t_s is not None and inp.motor_outputs is not None:
        given = inp.motor_n_outputs
        for i, tt in enumerate(np.asarray(inp.motor_t_s, dtype=float)):
            row = _tup(inp.motor_outputs[i])
            if given is not None:
                row = row[: int(given[i])]
            ev.append((float(tt), 0, i, MotorOutputs(float(tt), row)))
    if inp.setpoint_t_s is not None and inp.thrust_n is not None:
        for i, tt in enumerate(np.asarray(inp.setpoint_t_s, dtype=float)):
            ev.append((float(tt), 0, i, ThrustSetpoint(float(tt), (1.0, 0.0, 0.0, 0.0), float(inp.thrust_n[i]))))
    if inp.pos_t_s is not None and inp.vel_ned is not None:
        pos = inp.pos_ned if inp.pos_ned is not None else np.zeros((len(inp.pos_t_s), 3))
        for i, tt in enumerate(np.asarray(inp.pos_t_s, dtype=float)):
            s = LocalPosition(float(tt), _tup(pos[i]), _tup(inp.vel_ned[i]))  # type: ignore[arg-type]
            ev.append((float(tt), 0, i, s))
    for i, tt in enumerate(np.asarray(inp.imu_t_s, dtype=float)):
        s_imu = ImuSample(float(tt), _tup(inp.accel_b[i]), _tup(inp.gyro_b[i]))  # type: ignore[arg-type]
        ev.append((float(tt), 1, i, s_imu))
    ev.sort(key=lambda e: (e[0] if math.isfinite(e[0]) else math.inf, e[1]))
    return ev


def _batch_by_streaming(
    kind: EstimatorKind, vehicle: VehicleParams, p: EstimatorParams, inp: BatchInputs
) -> BatchResult:
    """No vectorised form (the Kalman filter): the streaming estimator over the merged samples."""
    est = make_estimator(kind, vehicle, p)
    t = np.asarray(inp.imu_t_s, dtype=float)
    N = t.shape[0]
    force = np.zeros((N, 3))
    torque_b = np.zeros((N, 3))
    torque_ned = np.zeros((N, 3))
    force_b = np.zeros((N, 3))
    cov = np.zeros((N, 6, 6))
    accepted = np.zeros(N, dtype=bool)
    valid = np.zeros(N, dtype=bool)
    drag = np.zeros(N, dtype=bool)
    code = np.full(N, ACCEPTED, dtype=np.int64)
    dt_s = np.zeros(N)
    q = np.zeros((N, 4))
    cal: list[CalibrationEvent] = []
    for _, is_imu, i, s in _merged_samples(inp):
        if not is_imu:
            est.push(s)  # type: ignore[arg-type]
            continue
        r = est.step(s)  # type: ignore[arg-type]
        cal.extend(est.drain_events())
        if r is None:
            code[i] = _CODE[est.last_reject if est.last_reject is not None else RejectReason.NUMERIC]
            continue
        accepted[i] = True
        valid[i] = r.valid
        drag[i] = r.drag_compensated
        force[i], torque_b[i], torque_ned[i], force_b[i] = r.force_ned, r.torque_b, r.torque_ned, r.force_b
        dt_s[i], q[i] = r.dt_s, r.q_ned_b
        if r.covariance is not None:
            cov[i] = r.covariance
    return BatchResult(
        kind, t.copy(), force, torque_ned, torque_b, force_b, accepted, valid, drag, code, est.stats, cov,
        dt_s=dt_s, q_ned_b=q, calibration=tuple(cal), calibration_status=est.calibration_status,
    )
