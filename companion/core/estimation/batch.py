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
calibration events are a streaming feature. The Kalman kind has no vectorised
form: ``estimate_batch`` runs the streaming filter over the merged samples.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from companion.core.estimation.discrete import linear_recurrence, lowpass_batch
from companion.core.estimation.enums import EstimatorKind, RejectReason
from companion.core.estimation.factory import make_estimator, parse_kind
from companion.core.estimation.inputs import allocations, motor_commands_batch, setpoint_command_batch
from companion.core.estimation.outputs import EstimatorStats
from companion.core.estimation.params import EstimatorParams
from companion.core.frames import G_M_S2, FloatArray, quat_to_rot_batch
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs, ThrustSetpoint
from companion.core.vehicle import VehicleParams

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
REASONS: tuple[RejectReason, ...] = tuple(RejectReason)
_CODE = {r: i for i, r in enumerate(REASONS)}
ACCEPTED = -1  # reject_code of a sample that produced an estimate
_E3 = np.array([0.0, 0.0, 1.0])


def _f(a: npt.ArrayLike | None, shape: tuple[int, ...], name: str) -> FloatArray:
    arr = np.asarray(a if a is not None else np.zeros((0, *shape[1:])), dtype=float)
    if arr.ndim != len(shape) or any(s >= 0 and s != d for s, d in zip(shape, arr.shape)):
        raise ValueError(f"BatchInputs.{name} must have shape {shape} (-1: any), got {arr.shape}")
    return arr


@dataclass(frozen=True)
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


@dataclass(frozen=True)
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


def _held(stream_t: FloatArray, t: FloatArray, max_age: float) -> tuple[IntArray, BoolArray]:
    """Index of the sample in effect at each ``t`` (ZOH, latest with ts <= t) and its freshness."""
    j = np.searchsorted(stream_t, t, side="right") - 1
    ok = j >= 0
    jj = np.where(ok, j, 0)
    if stream_t.size:
        age = t - stream_t[jj]
        ok &= (age >= 0.0) & (age <= max_age)
    else:
        ok[:] = False
    return jj, ok


def _channel_mean(
    T: FloatArray, s_t: FloatArray, cmd: FloatArray, B: FloatArray, lag: bool, tau_up: float, tau_down: float
) -> tuple[FloatArray, FloatArray]:
    """Mean control wrench over each ``(T_{k-1}, T_k]`` (M-1, 6) and the wrench at ``T_0`` (6,).

    ``cmd`` (S, n) commanded speeds stamped ``s_t``; ZOH; optional exact motor lag
    with the rotors settled on the command in effect at ``T_0``.
    """
    j_start = int(np.searchsorted(s_t, T[0], side="right") - 1)
    w_start = B @ (cmd[j_start] ** 2)
    if T.shape[0] < 2:
        return np.zeros((0, 6)), w_start
    lag = lag and (tau_up > 0.0 or tau_down > 0.0)
    inner = s_t[(s_t > T[0]) & (s_t <= T[-1])]
    G = np.union1d(T, inner) if inner.size else T
    pos = np.searchsorted(G, T)
    h = np.diff(G)
    jc = np.searchsorted(s_t, G[:-1], side="right") - 1
    oc = cmd[jc]  # (L, n) command on each sub-interval
    if not lag:
        U = oc * oc * h[:, None]
    else:
        om0 = cmd[j_start]
        up = np.ones(oc.shape, dtype=bool)  # first guess: spinning up everywhere
        tu = tau_up if tau_up > 0.0 else 0.0
        td = tau_down if tau_down > 0.0 else 0.0
        for _ in range(60):
            tau = np.where(up, tu, td)
            dec = np.where(tau > 0.0, h[:, None] / np.where(tau > 0.0, tau, 1.0), 1e3)
            a_end = np.exp(-dec)
            om_end = linear_recurrence(dec, (1.0 - a_end) * oc, om0)  # Omega at G[1:]
            om = np.vstack([om0[None, :], om_end[:-1]])  # Omega at the start of each sub-interval
            d = om - oc
            new_up = d < 0.0
            flip = (new_up != up) & (np.abs(d) > 1e-9 * (1.0 + np.abs(oc)))
            up = new_up
            if not flip.any():
                break
        tau = np.where(up, tu, td)
        d = om - oc
        safe = np.where(tau > 0.0, tau, 1.0)
        q = -np.expm1(-h[:, None] / safe)
        e = 1.0 - q
        U_lag = oc * oc * h[:, None] + 2.0 * oc * d * tau * q + 0.5 * d * d * tau * q * (1.0 + e)
        U = np.where((tau > 0.0) & (d != 0.0), U_lag, oc * oc * h[:, None])
    U_int = np.add.reduceat(U, pos[:-1], axis=0)  # (M-1, n)
    dt = np.diff(T)
    return (U_int @ B.T) / dt[:, None], w_start


# ---------------------------------------------------------------- estimate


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
        self.q = qn[good]
        _check_sorted(self.att_t, "attitude")
        self.R = quat_to_rot_batch(self.q) if self.q.shape[0] else np.zeros((0, 3, 3))

        B_m, B_s = allocations(vehicle, p.input_model, p.thrust_scale)
        self.channels: list[tuple[FloatArray, FloatArray, FloatArray]] = []  # (t, cmd, B)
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
            in_row = np.arange(width)[None, :] < given[:, None]
            fin = np.isfinite(mt) & np.all(np.isfinite(mo) | ~in_row, axis=1)
            need = (max(vehicle.motor_order) + 1) if vehicle.motor_order else vehicle.n_rotors
            wide = given >= need
            self._count(RejectReason.NON_FINITE, ~fin)
            self._count(RejectReason.WRONG_SIZE, fin & ~wide)
            keep = fin & wide
            mt = mt[keep]
            mo = np.nan_to_num(mo[keep][:, : max(width, need)]) if width >= need else np.zeros((0, need))
            _check_sorted(mt, "motor output")
            cmd = motor_commands_batch(vehicle, mo) if mt.size else np.zeros((0, vehicle.n_rotors))
            self.channels.append((mt, cmd, B_m))
        if B_s is not None:
            st = np.asarray(inp.setpoint_t_s if inp.setpoint_t_s is not None else np.zeros(0), dtype=float)
            th = np.asarray(inp.thrust_n if st.size else np.zeros(0), dtype=float)
            fin = np.isfinite(st) & np.isfinite(th)
            rng = fin & (th >= -1e-6) & (th <= g.max_thrust_factor * vehicle.thrust_max_n)
            self._count(RejectReason.NON_FINITE, ~fin)
            self._count(RejectReason.OUT_OF_RANGE, fin & ~rng)
            st, th = st[rng], th[rng]
            _check_sorted(st, "setpoint")
            self.channels.append((st, setpoint_command_batch(vehicle, th), B_s))
        # position
        pt = np.asarray(inp.pos_t_s if inp.pos_t_s is not None else np.zeros(0), dtype=float)
        pv = np.asarray(inp.vel_ned if pt.size else np.zeros((0, 3)), dtype=float).reshape(-1, 3)
        pp = np.asarray(inp.pos_ned if (pt.size and inp.pos_ned is not None) else np.zeros((pt.size, 3)), dtype=float)
        fin = np.isfinite(pt) & np.all(np.isfinite(pv), axis=1) & np.all(np.isfinite(pp), axis=1)
        rng = fin & (np.sum(pv * pv, axis=1) <= g.max_speed_m_s**2)
        self._count(RejectReason.NON_FINITE, ~fin)
        self._count(RejectReason.OUT_OF_RANGE, fin & ~rng)
        self.pos_t = pt[rng]
        self.vel = pv[rng]
        _check_sorted(self.pos_t, "position")

    def _count(self, reason: RejectReason, mask: BoolArray) -> None:
        self.rej_inputs[reason] += int(np.count_nonzero(mask))


def estimate_batch(
    kind: EstimatorKind | str,
    vehicle: VehicleParams,
    params: EstimatorParams | None,
    inputs: BatchInputs,
) -> BatchResult:
    """Run an estimator over whole arrays; equal (to rounding) to the streaming form fed in time order."""
    k = parse_kind(kind)
    p = params if params is not None else EstimatorParams()
    if k is EstimatorKind.KALMAN:
        return _batch_by_streaming(k, vehicle, p, inputs)
    g = p.gating
    st = _Streams(vehicle, p, inputs)
    t = np.asarray(inputs.imu_t_s, dtype=float)
    acc = np.asarray(inputs.accel_b, dtype=float)
    gyr = np.asarray(inputs.gyro_b, dtype=float)
    N = t.shape[0]
    code = np.full(N, ACCEPTED, dtype=np.int64)

    # 1. IMU values (the chained comparison of the streaming form: NaN fails it)
    a2 = np.sum(acc * acc, axis=1)
    g2 = np.sum(gyr * gyr, axis=1)
    in_range = (a2 <= g.max_accel_m_s2**2) & (g2 <= g.max_gyro_rad_s**2)
    vals_finite = np.all(np.isfinite(acc), axis=1) & np.all(np.isfinite(gyr), axis=1)
    code[~in_range & vals_finite] = _CODE[RejectReason.OUT_OF_RANGE]
    code[~in_range & ~vals_finite] = _CODE[RejectReason.NON_FINITE]
    tfin = np.isfinite(t)
    code[in_range & ~tfin] = _CODE[RejectReason.NON_FINITE]
    ok = in_range & tfin
    io = np.flatnonzero(ok)
    to = t[io]
    _check_sorted(to, "IMU")

    # 2. freshness of every stream at each IMU time, first failing reason as the streaming form checks them
    ja, fa = _held(st.att_t, to, g.max_age_attitude_s)
    fresh = fa.copy()
    stale = np.full(io.shape[0], _CODE[RejectReason.STALE_ATTITUDE])
    for ct, _, _ in st.channels:
        _, fc = _held(ct, to, g.max_age_input_s)
        stale = np.where(fresh & ~fc, _CODE[RejectReason.STALE_INPUT], stale)
        fresh &= fc
    jp, fp = _held(st.pos_t, to, g.max_age_position_s)
    needs_vel = k is EstimatorKind.MOMENTUM
    if needs_vel:
        stale = np.where(fresh & ~fp, _CODE[RejectReason.STALE_VELOCITY], stale)
        fresh &= fp

    # 3. the dt / gap / run logic (see streaming.py), vectorised for non-decreasing time
    n = io.shape[0]
    idx = np.arange(n)
    last_fresh = np.maximum.accumulate(np.where(fresh, idx, -1)) if n else np.zeros(0, dtype=np.int64)
    prev_fresh = np.concatenate([[-1], last_fresh[:-1]]) if n else last_fresh
    has_prev = prev_fresh >= 0
    dtp = np.where(has_prev, to - to[np.maximum(prev_fresh, 0)], 0.0)
    gapc = has_prev & (dtp > g.max_gap_s)
    prev_in_stretch = np.concatenate([[False], (idx[:-1] > prev_fresh[1:])]) if n else has_prev
    prev_gapc = np.concatenate([[False], gapc[:-1]]) if n else gapc
    running = has_prev & ~(prev_in_stretch & prev_gapc)
    npd = running & (dtp <= 0.0)
    gap = running & ~npd & gapc
    start = fresh & (~running | gap)
    update = fresh & running & ~npd & ~gap
    rc = np.full(n, ACCEPTED, dtype=np.int64)
    rc[~fresh] = stale[~fresh]
    rc[npd] = _CODE[RejectReason.NON_POSITIVE_DT]
    rc[gap] = _CODE[RejectReason.GAP]
    code[io] = rc

    core = start | update  # samples that touch the estimator state
    ci = np.flatnonzero(core)
    seg = np.cumsum(start[ci]) - 1
    force = np.zeros((N, 3))
    torque_b = np.zeros((N, 3))
    drag_used = np.zeros(N, dtype=bool)
    valid = np.zeros(N, dtype=bool)
    R_all = np.tile(np.eye(3), (N, 1, 1))
    d_drag = np.asarray(vehicle.drag_lin_b, dtype=float)
    use_drag = p.drag and bool(np.any(d_drag != 0.0))
    r_imu = np.asarray(vehicle.imu_pos_b, dtype=float)
    lever = bool(np.any(r_imu != 0.0)) if p.lever_arm is None else p.lever_arm
    I = np.asarray(vehicle.inertia_kg_m2, dtype=float)
    m = vehicle.mass_kg
    bounds = np.flatnonzero(np.diff(seg)) + 1 if ci.size else np.zeros(0, dtype=np.int64)
    for a_, b_ in zip([0, *bounds.tolist()], [*bounds.tolist(), ci.size]):
        if b_ <= a_:
            continue
        sel = ci[a_:b_]  # positions in the IMU-ok list
        rows = io[sel]
        T = to[sel]
        R = st.R[ja[sel]]
        a = acc[rows]
        w = gyr[rows]
        dt = np.diff(T)
        vel = st.vel[jp[sel]] if st.vel.shape[0] else np.zeros((sel.size, 3))
        vfresh = fp[sel]
        drag_b = np.zeros((sel.size, 3))
        if use_drag:
            drag_b = np.where(vfresh[:, None], -d_drag * _rot_t(R, vel), 0.0)
        # lever arm: a_cm = a - w' x r - w x (w x r), w' from the gyro's backward difference
        if lever:
            wd = np.zeros_like(w)
            wd[1:] = np.diff(w, axis=0) / dt[:, None]
            rr = np.broadcast_to(r_imu, w.shape)
            a = a - _cross(wd, rr) - _cross(w, _cross(w, rr))
        avg = np.zeros((max(sel.size - 1, 0), 6))
        w0 = np.zeros(6)
        for ct, cmd, B in st.channels:
            mean, ws = _channel_mean(T, ct, cmd, B, p.motor_lag, vehicle.tau_up_s, vehicle.tau_down_s)
            avg += mean
            w0 += ws
        f_seg, t_seg = _core(k, p, m, I, T, dt, R, a, w, avg, w0, drag_b, vel, st.pos_t[jp[sel]] if needs_vel else T)
        force[rows] = f_seg
        torque_b[rows] = t_seg
        drag_used[rows] = vfresh & use_drag
        R_all[rows] = R
        valid[rows] = T - T[0] >= p.warmup_effective_s
        if gap[sel[0]]:  # a gap restart yields no estimate
            force[rows[0]] = 0.0
            torque_b[rows[0]] = 0.0
            valid[rows[0]] = False
            drag_used[rows[0]] = False
    accepted = code == ACCEPTED
    force[~accepted] = 0.0
    torque_b[~accepted] = 0.0
    drag_used &= accepted
    valid &= accepted
    nonfinite = accepted & ~(np.all(np.isfinite(force), axis=1) & np.all(np.isfinite(torque_b), axis=1))
    if nonfinite.any():  # cannot happen with gated inputs; never hand out non-finite values
        force[nonfinite] = 0.0
        torque_b[nonfinite] = 0.0
        code[nonfinite] = _CODE[RejectReason.NUMERIC]
        accepted &= ~nonfinite
        valid &= ~nonfinite
    torque_ned = _rot(R_all, torque_b)
    force_b = _rot_t(R_all, force)
    torque_ned[~accepted] = 0.0
    force_b[~accepted] = 0.0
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
    return BatchResult(k, t.copy(), force, torque_ned, torque_b, force_b, accepted, valid, drag_used, code, stats)


def _core(
    kind: EstimatorKind,
    p: EstimatorParams,
    m: float,
    I: FloatArray,
    T: FloatArray,
    dt: FloatArray,
    R: FloatArray,
    a: FloatArray,
    w: FloatArray,
    avg: FloatArray,
    w0: FloatArray,
    drag_b: FloatArray,
    vel: FloatArray,
    vel_t: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Force (NED) and body torque of one run (first row: the start), vectorised per kind."""
    M = T.shape[0]
    force = np.zeros((M, 3))
    torque = np.zeros((M, 3))
    if M < 2:
        return force, torque
    kf, km = p.k_i_force_rad_s, p.k_i_torque_rad_s
    mom = w @ I.T  # p = I w
    cor = _cross(w, mom)  # w x (I w)
    if kind in (EstimatorKind.HYBRID, EstimatorKind.MOMENTUM):
        # (12) exact: mean external torque over each interval, then the exact low-pass
        ebar = np.diff(mom, axis=0) / dt[:, None] - avg[:, 3:] + 0.5 * (cor[1:] + cor[:-1])
        torque[1:] = lowpass_batch(km, dt, ebar, np.zeros(3))
    if kind is EstimatorKind.HYBRID:
        # (11): f_raw = R (m a - f_b - f_drag_b)
        f_raw = _rot(R[1:], m * a[1:] - avg[:, :3] - drag_b[1:])
        force[1:] = lowpass_batch(kf, dt, f_raw, np.zeros(3))
    elif kind is EstimatorKind.MOMENTUM:
        force = _momentum_force(p, m, T, dt, R, avg, drag_b, vel, vel_t)
    elif kind is EstimatorKind.ACCELERATION:
        # (10) with filtered accelerations; start where the force estimate is zero
        acc0 = (R[0] @ (w0[:3] + drag_b[0])) / m + G_M_S2 * _E3
        rdd = _rot(R[1:], a[1:]) + G_M_S2 * _E3
        acc_f = lowpass_batch(kf, dt, rdd, acc0)
        force[1:] = m * acc_f - m * G_M_S2 * _E3 - _rot(R[1:], avg[:, :3] + drag_b[1:])
        wd = lowpass_batch(km, dt, np.diff(w, axis=0) / dt[:, None], np.zeros(3))
        torque[1:] = wd @ I.T + 0.5 * (cor[1:] + cor[:-1]) - avg[:, 3:]
    return force, torque


def _momentum_force(
    p: EstimatorParams,
    m: float,
    T: FloatArray,
    dt: FloatArray,
    R: FloatArray,
    avg: FloatArray,
    drag_b: FloatArray,
    vel: FloatArray,
    vel_t: FloatArray,
) -> FloatArray:
    """Translational momentum residual (momentum.py), updated at each new velocity sample."""
    M = T.shape[0]
    # known force rate per interval: trapezoid of R f_b, gravity, drag at the newest attitude
    kr = 0.5 * _rot(R[1:] + R[:-1], avg[:, :3]) + m * G_M_S2 * _E3 + _rot(R[1:], drag_b[1:])
    span = dt.copy()
    span[0] += T[0] - vel_t[0]
    contrib = kr * span[:, None]  # (M-1, 3), interval k -> row k-1
    new = np.flatnonzero(vel_t[1:] != vel_t[:-1]) + 1  # samples (>= 1) that see a new velocity sample
    force = np.zeros((M, 3))
    if new.size == 0:
        return force
    over = T[new] - vel_t[new]
    carry_out = kr[new - 1] * over[:, None]
    carry_in = np.vstack([np.zeros((1, 3)), carry_out[:-1]])
    starts = np.concatenate([[0], new[:-1]])  # interval rows (k - 1) from the previous update
    # rows starts[j] .. new[j]-1 (a zero row closes the last group: reduceat runs to the end)
    sums = np.add.reduceat(np.vstack([contrib, np.zeros((1, 3))]), np.concatenate([starts, [new[-1]]]), axis=0)[:-1]
    A = carry_in + sums - carry_out
    t_ref = np.concatenate([[vel_t[0]], vel_t[new[:-1]]])
    v_ref = np.vstack([vel[0:1], vel[new[:-1]]])
    window = vel_t[new] - t_ref
    pos_w = window > 0.0
    fbar = np.where(pos_w[:, None], (m * (vel[new] - v_ref) - A) / np.where(pos_w, window, 1.0)[:, None], 0.0)
    dec = np.where(pos_w, p.k_i_force_rad_s * window, 0.0)
    alpha = -np.expm1(-dec)
    rho = linear_recurrence(dec, alpha[:, None] * fbar, np.zeros(3))
    # ZOH between updates
    which = np.searchsorted(new, np.arange(M), side="right") - 1
    force[which >= 0] = rho[which[which >= 0]]
    return force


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
    for _, is_imu, i, s in _merged_samples(inp):
        if not is_imu:
            est.push(s)  # type: ignore[arg-type]
            continue
        r = est.step(s)  # type: ignore[arg-type]
        if r is None:
            code[i] = _CODE[est.last_reject if est.last_reject is not None else RejectReason.NUMERIC]
            continue
        accepted[i] = True
        valid[i] = r.valid
        drag[i] = r.drag_compensated
        force[i], torque_b[i], torque_ned[i], force_b[i] = r.force_ned, r.torque_b, r.torque_ned, r.force_b
        if r.covariance is not None:
            cov[i] = r.covariance
    return BatchResult(
        kind, t.copy(), force, torque_ned, torque_b, force_b, accepted, valid, drag, code, est.stats, cov
    )
