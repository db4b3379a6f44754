"""The pipeline over a whole log at once: both of the Pipeline's estimators in their batch form
(:func:`companion.core.estimation.batch.estimate_batch`), then the Pipeline's own supervisor stepped
sample by sample over the per-sample estimates, exactly as :meth:`Pipeline.step` steps it.

The parts come from a :class:`~companion.core.pipeline.Pipeline` built for the run (its user estimator's
kind and parameters, its per-sample estimator's parameters, its supervisor), so nothing of the pipeline is
defined twice here. The batch form gives the streaming form's estimates when every input sample is in
effect by its timestamp (docs/REPLAY.md, "Batch and streaming"):

- ULog / DataFlash: the inputs resampled onto the IMU clock come in timestamp order, each before the IMU
  sample of its time, so this always holds (:func:`segments_from_aligned`);
- .tlog: samples in arrival order, as the daemon got them. :func:`segments_from_tlog` gives a sample that
  arrived after an IMU sample stamped at or after its own time (a late sample) the time the streaming
  form takes it from (just after that IMU sample; its age still counts from its timestamp), and checks
  that no stream's queue could have overflowed and that a late motor output followed an accepted step;
  otherwise the driver replays that log through the streaming Pipeline (the same result, at the
  streaming cost).

An autopilot reboot splits the log into segments; the pipeline is reset between them, as the daemon
resets it (the calibrator keeps its state across the reset, as the streaming estimator's does).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from companion.core.estimation import CalibrationApply, CalibrationEvent, EstimatorKind, RejectReason
from companion.core.estimation.batch import REASONS, BatchInputs, BatchResult, estimate_batch
from companion.core.estimation.calibration import ThrustScaleCalibrator
from companion.core.estimation.outputs import EstimatorStats
from companion.core.estimation.params import EstimatorParams
from companion.core.pipeline import Pipeline, PipelineConfig
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs
from companion.core.supervision.events import Event
from companion.core.supervision.supervisor import FlightPhase
from companion.core.vehicle import VehicleParams
from companion.replay.logdata import REBOOT, FloatArray
from companion.replay.streams import Aligned

IntArray = npt.NDArray[np.int64]
_GAP_CODE = REASONS.index(RejectReason.GAP)
SUPERVISE_CHUNK = 8192  # supervisor samples per chunk (converted to tuples together; a progress report each)


@dataclass(frozen=True, slots=True)
class Segment:
    """One stretch of a log between autopilot reboots, as batch inputs plus what the supervisor is given."""

    inputs: BatchInputs
    # the positions the pipeline holds (finite ones, in the order it got them) and, per IMU sample, the index
    # of the latest one it holds at that sample (-1: none yet): Pipeline.position
    pos_t_s: FloatArray  # (P,)
    pos_ned: FloatArray  # (P, 3)
    vel_ned: FloatArray  # (P, 3)
    pos_idx: IntArray  # (N,)
    # .tlog: the IMU sample after which each late motor-output sample arrived. The streaming form applies
    # such a sample from its last accepted step, the batch form from that IMU sample: the same if that
    # sample was accepted (checked after the run, see run_batch)
    late_motor_after: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@dataclass(slots=True)
class RunResult:
    events: list[Event]
    rows: FloatArray  # (n, 7): t_s, force_ned, torque_ned of the user estimator's valid estimates
    detection: FloatArray  # (m, 3): t_s, max_i |band-passed force_i| (N), airborne 0/1, per supervised sample
    calibration: list[CalibrationEvent]
    stats: EstimatorStats
    calibration_status: str


def segments_from_aligned(al: Aligned) -> list[Segment]:
    """ULog / DataFlash: the aligned inputs (one segment; every position up to an IMU time is held at it)."""
    t = al.t_s
    pos = al.position
    if pos is not None and len(pos):
        pt, pv = pos.t_s, pos.values
        fin = np.isfinite(pt) & np.all(np.isfinite(pv), axis=1)
        pt, pv = pt[fin], pv[fin]
    else:
        pt, pv = np.zeros(0), np.zeros((0, 6))
    inputs = BatchInputs(imu_t_s=t, accel_b=al.imu[:, :3], gyro_b=al.imu[:, 3:], att_t_s=t[al.q_ok],
                         q_ned_b=al.q[al.q_ok], motor_t_s=t[al.u_ok], motor_outputs=al.u[al.u_ok], pos_t_s=pt,
                         vel_ned=pv[:, 3:6], pos_ned=pv[:, :3])
    pos_idx = (np.searchsorted(pt, t, side="right") - 1).astype(np.int64)
    return [Segment(inputs, pt, pv[:, :3], pv[:, 3:6], pos_idx)]


def segments_from_tlog(samples: Sequence[object], params: EstimatorParams) -> list[Segment] | None:
    """A .tlog's decoded samples (arrival order, REBOOT markers) as segments; None when the arrival order
    makes the streaming result differ from the timestamp order the batch form assumes (see the module doc)."""
    out: list[Segment] = []
    cur: list[object] = []
    for s in [*samples, REBOOT]:
        if s == REBOOT:
            if cur:
                seg = _tlog_segment(cur, params)
                if seg is None:
                    return None
                out.append(seg)
            cur = []
        else:
            cur.append(s)
    return out


class NotBatchable(Exception):
    """The batch form would not reproduce the streaming pipeline on this log (one-line reason)."""


def _tlog_segment(samples: list[object], params: EstimatorParams) -> Segment | None:
    imu: list[ImuSample] = []
    att: list[AttitudeSample] = []
    mot: list[MotorOutputs] = []
    pos: list[LocalPosition] = []
    held: list[LocalPosition] = []  # finite positions, as Pipeline.push keeps them
    pos_idx: list[int] = []
    # per input stream: how many IMU samples had arrived before each input sample
    arr_att: list[int] = []
    arr_mot: list[int] = []
    arr_pos: list[int] = []
    isfinite = math.isfinite
    for s in samples:
        tp = type(s)
        if tp is ImuSample:
            imu.append(s)  # type: ignore[arg-type]
            pos_idx.append(len(held) - 1)
        elif tp is AttitudeSample:
            att.append(s)  # type: ignore[arg-type]
            arr_att.append(len(imu))
        elif tp is MotorOutputs:
            mot.append(s)  # type: ignore[arg-type]
            arr_mot.append(len(imu))
        elif tp is LocalPosition:
            p: LocalPosition = s  # type: ignore[assignment]
            pos.append(p)
            arr_pos.append(len(imu))
            if all(isfinite(x) for x in (p.t_s, *p.pos_ned, *p.vel_ned)):
                held.append(p)
    if not imu:
        return None
    inputs = BatchInputs.from_samples(imu, att, mot, pos)
    g = params.gating
    t_imu = inputs.imu_t_s
    a2 = np.einsum("ij,ij->i", inputs.accel_b, inputs.accel_b)
    w2 = np.einsum("ij,ij->i", inputs.gyro_b, inputs.gyro_b)
    gated = np.isfinite(t_imu) & (a2 <= g.max_accel_m_s2**2) & (w2 <= g.max_gyro_rad_s**2)
    t_ok = t_imu[gated]
    if t_ok.size > 1 and np.any(np.diff(t_ok) < 0.0):
        return None  # time went back without a confirmed reboot: the streaming form's TIME_BACKWARDS
    eff: list[FloatArray] = []
    late_motor = np.zeros(0, dtype=np.int64)
    for ts, arr in ((inputs.att_t_s, arr_att), (inputs.motor_t_s, arr_mot), (inputs.pos_t_s, arr_pos)):
        got = _effective(np.asarray(ts, dtype=float), np.asarray(arr, dtype=np.int64), t_imu, gated, g.max_pending)
        if got is None:
            return None
        eff.append(got[0])
        if ts is inputs.motor_t_s:
            late_motor = got[1]
    inputs = replace(inputs, att_from_t_s=eff[0], motor_from_t_s=eff[1], pos_from_t_s=eff[2])
    hp = np.array([(p.t_s, *p.pos_ned, *p.vel_ned) for p in held], dtype=float).reshape(-1, 7)
    return Segment(inputs, hp[:, 0], hp[:, 1:4], hp[:, 4:7], np.asarray(pos_idx, dtype=np.int64), late_motor)


def _effective(ts: FloatArray, arrived_after: IntArray, t_imu: FloatArray, gated: npt.NDArray[np.bool_],
               max_pending: int) -> tuple[FloatArray, IntArray] | None:
    """When each sample of a stream takes effect in the streaming form, and the IMU sample each late one
    arrived after; None when that form's queue does something the batch form does not model.

    A sample stamped at or before an IMU sample that arrived before it is late: the streaming form takes
    it at its next step, so it is in effect from just after that IMU sample's time (its age still counts
    from its timestamp). Finite timestamps must be non-decreasing in arrival order, and the queue of
    samples ahead of the IMU must never reach ``max_pending`` (where the streaming form folds samples)."""
    eff = ts.copy()
    fin = np.isfinite(ts)
    tsf, arr = ts[fin], arrived_after[fin]
    if tsf.size == 0:
        return eff, np.zeros(0, dtype=np.int64)
    if np.any(np.diff(tsf) < 0.0):
        return None
    # the latest IMU time that had arrived before each input sample (IMU times are non-decreasing here)
    t_before = np.where(arr > 0, t_imu[np.maximum(arr - 1, 0)], -np.inf)
    t_before = np.where(np.isfinite(t_before), t_before, -np.inf)
    late = tsf <= t_before
    ef = np.where(late, np.nextafter(t_before, np.inf), tsf)
    if np.any(np.diff(ef) < 0.0):
        return None
    eff[fin] = ef
    # queue length just before each IMU sample that consumes (passes the gate): inputs that arrived before it
    # minus those the previous one took (in effect by its time)
    k = np.flatnonzero(gated)
    if k.size == 0:
        ok = ef.size < max_pending
    else:
        arrived = np.searchsorted(arr, k, side="right")  # inputs with arrived_after <= k: before IMU k
        taken_prev = np.concatenate(([0], np.searchsorted(ef, t_imu[k[:-1]], side="right")))
        ok = bool(np.all(arrived - taken_prev < max_pending))
    return (eff, (arr[late] - 1).astype(np.int64)) if ok else None


def streaming_only(params: EstimatorParams) -> str | None:
    """Why the batch form cannot reproduce the streaming Pipeline with these parameters (None: it can).

    A pipeline that applies a thrust model its calibrator learned in flight changes both estimators'
    models in the middle of a run; the batch form runs one model over the whole log."""
    cal = params.calibration
    if cal.enabled and cal.apply is CalibrationApply.AUTO and cal.learning.enabled:
        return "the configuration applies a thrust model learned in flight (calibration apply = auto)"
    return None


def per_sample_params(pipe: Pipeline) -> EstimatorParams:
    """The per-sample estimator's parameters, as the Pipeline built them; its calibrator's events are never
    read (Pipeline.step drains the user estimator's only), so none is run."""
    p = pipe.raw.params
    return replace(p, calibration=replace(p.calibration, enabled=False))


def estimate_segments(kind: EstimatorKind, vehicle: VehicleParams, params: EstimatorParams,
                      segments: list[Segment]) -> list[BatchResult]:
    """One estimator over every segment, its calibrator carried across them (status, landed reference), as
    a streaming estimator's is across the reset at a reboot."""
    calib = ThrustScaleCalibrator(params.calibration, vehicle.mass_kg, params.thrust_scale) \
        if params.calibration.enabled else None
    out = []
    for i, seg in enumerate(segments):
        if i and calib is not None:
            calib.reset_phase()
        out.append(estimate_batch(kind, vehicle, params, seg.inputs, calibrator=calib))
    return out


def run_batch(vehicle: VehicleParams, config: PipelineConfig, segments: list[Segment],
              progress: Callable[[float], None] | None = None, n_total: int = 0,
              user_results: list[BatchResult] | None = None) -> RunResult:
    """The pipeline over the segments. ``user_results``: the user estimator's results over them, if already
    computed with ``config``'s kind and parameters (:func:`estimate_segments`)."""
    pipe = Pipeline(vehicle, config)
    up = config.estimator_params
    rp = per_sample_params(pipe)
    users = user_results if user_results is not None else estimate_segments(config.estimator, vehicle, up, segments)
    events: list[Event] = []
    rows: list[FloatArray] = []
    det: list[FloatArray] = []
    cal: list[CalibrationEvent] = []
    stats: list[EstimatorStats] = []
    status = "unknown"
    running = False
    n_seen = 0
    for i, (seg, user) in enumerate(zip(segments, users)):
        if i:  # an autopilot reboot: Pipeline.reset
            pipe.reset()
        raw = estimate_batch(EstimatorKind.HYBRID, vehicle, rp, seg.inputs)
        _check_late_motors(seg, user, raw)
        st = user.stats
        if i and running:  # the reset ended a run (StreamingEstimator._reset_run counts it)
            st = replace(st, resets=st.resets + 1)
        running = bool(user.accepted.any() or user.stats.resets)
        stats.append(st)
        cal.extend(user.calibration)
        status = user.calibration_status.value
        ok = user.valid
        rows.append(np.column_stack([user.t_s[ok], user.force_ned[ok], user.torque_ned[ok]]))
        n_seen = _supervise(pipe, raw, seg, events, det, progress, n_seen, n_total)
    return RunResult(events, np.vstack(rows) if rows else np.zeros((0, 7)),
                     np.vstack(det) if det else np.zeros((0, 3)), cal, _sum_stats(stats), status)


def _check_late_motors(seg: Segment, *results: BatchResult) -> None:
    """A late motor-output sample is applied from the estimator's last accepted step (streaming) or from the
    IMU sample it arrived after (batch): the same when that sample was accepted, or when no run had started
    yet (the run's start takes the command in effect). Raises NotBatchable otherwise."""
    if seg.late_motor_after.size == 0:
        return
    for r in results:
        started = np.cumsum(r.accepted | (r.reject_code == _GAP_CODE)) > 0
        k = seg.late_motor_after
        if not np.all(r.accepted[k] | ~started[k]):
            raise NotBatchable("a motor-output sample arrived late after a rejected IMU sample")


def _supervise(pipe: Pipeline, raw: BatchResult, seg: Segment, events: list[Event],
               det: list[FloatArray], progress: Callable[[float], None] | None, n_seen: int,
               n_total: int) -> int:
    """Pipeline.step's supervisor call for every per-sample estimate that is valid with dt > 0, in chunks of
    SUPERVISE_CHUNK samples (the per-sample tuples of one chunk at a time: bounded memory on long logs)."""
    assert raw.dt_s is not None and raw.q_ned_b is not None
    idx_all = np.flatnonzero(raw.valid & (raw.dt_s > 0.0))
    ptup = list(zip(*seg.pos_ned.T.tolist())) if seg.pos_t_s.size else []
    vtup = list(zip(*seg.vel_ned.T.tolist())) if seg.pos_t_s.size else []
    pts = seg.pos_t_s.tolist()
    sv = pipe.supervisor
    step = sv.step
    phases = sv.phases
    band_passed = type(sv).detection_signal_ned.fget  # type: ignore[attr-defined]
    is_air = FlightPhase.AIRBORNE
    extend = events.extend
    for c0 in range(0, idx_all.size, SUPERVISE_CHUNK):
        idx = idx_all[c0 : c0 + SUPERVISE_CHUNK]
        t = raw.t_s[idx].tolist()
        dt = raw.dt_s[idx].tolist()
        f = list(zip(*raw.force_ned[idx].T.tolist()))
        m = list(zip(*raw.torque_b[idx].T.tolist()))
        q = list(zip(*raw.q_ned_b[idx].T.tolist()))
        pj = seg.pos_idx[idx].tolist()
        signal: list[tuple[float, float, float]] = []  # after each step: the band-passed force (18), the phase
        airborne: list[bool] = []
        add_sig, add_air = signal.append, airborne.append
        for ti, dti, fi, mi, qi, j in zip(t, dt, f, m, q, pj):
            if j >= 0:
                ev = step(ti, dti, fi, mi, qi, ptup[j], vtup[j], pts[j])
            else:
                ev = step(ti, dti, fi, mi, qi, None, None, None)
            if ev:
                extend(ev)
            add_sig(band_passed(sv))
            add_air(phases.phase is is_air)
        sv.drain_detections()  # as Pipeline.step does (a replay starts no reflex)
        sig = np.abs(np.array(signal, dtype=float)).max(axis=1)  # max_i |s_i|, what (18) compares with f_c
        det.append(np.column_stack([raw.t_s[idx], sig, np.array(airborne, dtype=float)]))
        n_seen += len(t)
        if progress is not None and n_total:
            progress(min(0.99, n_seen / n_total))
    return n_seen


def _sum_stats(stats: list[EstimatorStats]) -> EstimatorStats:
    if len(stats) == 1:
        return stats[0]
    first = stats[0]

    def total(name: str) -> int:
        return sum(int(getattr(s, name)) for s in stats)

    def by_reason(name: str) -> dict[RejectReason, int]:
        out = dict(getattr(first, name))
        for s in stats[1:]:
            for k, v in getattr(s, name).items():
                out[k] = out.get(k, 0) + v
        return out

    return EstimatorStats(steps=total("steps"), accepted=total("accepted"), resets=total("resets"),
                          rejected_steps=by_reason("rejected_steps"), rejected_inputs=by_reason("rejected_inputs"),
                          renormalised_quaternions=total("renormalised_quaternions"),
                          late_inputs=total("late_inputs"), dropped_inputs=total("dropped_inputs"))
