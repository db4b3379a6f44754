"""One log through the one Pipeline: read, pick the vehicle, calibrate the thrust scale from the
log's own hover / landed windows, replay, collect what summary.json reports.

The replay at the prior thrust scale is also the calibration pass (its estimator's calibrator
finds the hover windows); a second replay runs only if they move the scale. Each replay is the
batch engine (:mod:`companion.replay.batchrun`: both estimators over whole arrays, the supervisor
per sample) or, for a .tlog whose arrival order the batch form cannot reproduce and with
``engine="streaming"``, the streaming Pipeline sample by sample, as the daemon runs it.
Everything is a function of the file's bytes and the options: no clocks, no randomness.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.config.vehicle import load_vehicle
from companion.core.estimation import (
    CalibrationApply,
    CalibrationEvent,
    CalibrationKind,
    CalibrationParams,
    EstimatorKind,
    EstimatorParams,
    GatingParams,
    make_estimator,
)
from companion.core.estimation.batch import BatchResult
from companion.core.pipeline import Pipeline, PipelineConfig
from companion.core.samples import (
    AttitudeSample,
    AutopilotStateSample,
    ImuSample,
    LandedState,
    LandedStateSample,
    LocalPosition,
    MotorOutputs,
    ThrustSetpoint,
)
from companion.core.supervision.events import CollisionEvent, Event, LandingEvent, TakeoffEvent
from companion.core.supervision.supervisor import FlightPhase, Supervisor, SupervisorParams
from companion.core.vehicle import VehicleParams
from companion.replay.batchrun import (
    NotBatchable,
    RunResult,
    Segment,
    estimate_segments,
    run_batch,
    segments_from_aligned,
    segments_from_tlog,
    streaming_only,
)
from companion.replay.config import ReplayConfig
from companion.replay.logdata import (
    LOG_SUFFIXES,
    REBOOT,
    ImuSemantics,
    LogData,
    LogError,
    LogFormat,
    Stream,
    TlogSamples,
)
from companion.replay.streams import align, iter_samples
from companion.replay.vehicles import NoVehicle, default_vehicle, resolve_vehicle

log = logging.getLogger(__name__)

ULOG_MAGIC = b"ULog\x01\x12\x35"
DATAFLASH_MAGIC = b"\xa3\x95"

# Replay defaults for vehicles nobody described: real IMUs vibrate, and the default vehicle's geometry
# and mass are guesses, so the thresholds scale with the weight (the paper's 0.6 N is ~11 % of its
# 0.55 kg quad's weight and its contact threshold 0.4 N ~7 %).
COLLISION_THRESHOLD_WEIGHT_FRAC = 0.11
CONTACT_THRESHOLD_WEIGHT_FRAC = 0.07
REPLAY_GATING = GatingParams(max_age_attitude_s=0.15, max_age_input_s=0.15, max_age_position_s=0.3)
MIN_AIRBORNE_BEFORE_HOVER_S = 2.0
PRIOR_CONFIRMED_TOL = 0.01  # hover windows within 1 % of the prior: the replay at the prior stands
RELAXED_CALIBRATION = CalibrationParams(hover_window_s=0.5, max_accel_m_s2=1.0, max_rate_rad_s=0.4,
                                        max_speed_m_s=1.5)
WIDE_CALIBRATION = replace(RELAXED_CALIBRATION, min_hover_thrust_ratio=0.2, max_hover_thrust_ratio=5.0,
                           max_landed_thrust_ratio=0.1)


ENGINES = ("batch", "streaming")


@dataclass(frozen=True, slots=True)
class ReplayOptions:
    vehicle: str | None = None
    config: ReplayConfig | None = None  # the daemon's configuration file, if given
    # "batch": whole arrays where the batch form reproduces the streaming one (the default); "streaming": the
    # Pipeline sample by sample, as the daemon runs it (the reference the batch engine is tested against)
    engine: str = "batch"

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"ReplayOptions.engine must be one of {ENGINES}, got {self.engine!r}")

    @property
    def vehicle_spec(self) -> str | None:
        """--vehicle, else the vehicle the configuration file names (else None: the replay's default)."""
        if self.vehicle:
            return self.vehicle
        vp = self.config.vehicle_path if self.config is not None else None
        return str(vp) if vp is not None else None


@dataclass(slots=True)
class ReplayResult:
    path: str
    ok: bool
    reason: str  # one line when not ok
    summary: dict[str, Any]
    events: list[Event] = field(default_factory=list)
    wrench: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # t_s, force_ned (3), torque_ned (3)
    # per IMU sample the supervisor saw: t_s, detection signal max_i |s_i| (N, (18)), airborne (0/1)
    detection: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    position: Stream | None = None


def detect_format(path: Path) -> LogFormat:
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    if path.stat().st_size == 0:
        raise LogError("empty file")
    with path.open("rb") as f:
        head = f.read(16)
    if head.startswith(ULOG_MAGIC):
        return LogFormat.ULOG
    if head.startswith(DATAFLASH_MAGIC):
        return LogFormat.DATAFLASH
    if path.suffix.lower() == ".tlog":
        return LogFormat.TLOG
    if path.suffix.lower() == ".ulg":
        raise LogError("not a ULog (bad magic)")
    if path.suffix.lower() == ".bin":
        raise LogError("not a DataFlash log (bad magic)")
    raise LogError("not a log: neither ULog nor DataFlash, and not named .tlog")


def read_log(path: Path, vehicle_spec: str | None = None) -> LogData | TlogSamples:
    fmt = detect_format(path)
    if fmt is LogFormat.ULOG:
        from companion.replay.ulog import read_ulog

        return read_ulog(path)
    if fmt is LogFormat.DATAFLASH:
        from companion.replay.dataflash import read_dataflash

        return read_dataflash(path)
    from companion.replay.tlog import read_tlog

    # the decoder maps PWM through the vehicle, so a .tlog needs its vehicle before reading
    vehicle = load_vehicle(vehicle_spec) if vehicle_spec else default_vehicle(4)[0]
    return read_tlog(path, vehicle)


# ---------------------------------------------------------------------------------------------- helpers
InputSample = AttitudeSample | MotorOutputs | LocalPosition | ThrustSetpoint


def _feed(samples: Iterable[object], push: Callable[[InputSample], object], step: Callable[[ImuSample], Any],
          reset: Callable[[], None]) -> None:
    """Push inputs and step on IMU samples, in order. The autopilot's armed state and land detector are kept
    for the summary only (the supervisor decides from the wrench); a reboot marker resets."""
    for s in samples:
        if isinstance(s, ImuSample):
            step(s)
        elif isinstance(s, AttitudeSample | MotorOutputs | LocalPosition | ThrustSetpoint):
            push(s)
        elif isinstance(s, AutopilotStateSample | LandedStateSample):
            continue
        elif s == REBOOT:
            reset()


def _signal(sv: Supervisor) -> float:
    """max_i |LPF_det(f_i) - LPF_base(f_i)|, the band-passed force the supervisor compares with f_c (18)."""
    s = sv.detection_signal_ned
    return max(abs(s[0]), abs(s[1]), abs(s[2]))


def _reset_pipeline(pipe: Pipeline) -> None:
    reset = getattr(pipe, "reset", None)
    if reset is not None:
        reset()
    else:  # an older Pipeline without reset(): its parts
        pipe.estimator.reset()
        pipe.raw.reset()
        pipe.supervisor.reset()


def _weighted_median(values: list[float], weights: list[float]) -> float:
    order = np.argsort(values, kind="stable")
    v = np.asarray(values)[order]
    w = np.asarray(weights)[order]
    c = np.cumsum(w)
    return float(v[int(np.searchsorted(c, 0.5 * c[-1]))])


def _transitions(st: Stream | None) -> tuple[list[float], list[float]]:
    """(take-off times, landing times) of a landed 0/1 stream."""
    if st is None or len(st) < 2:
        return [], []
    v = st.values[:, 0] > 0.5
    ch = np.flatnonzero(v[1:] != v[:-1]) + 1
    ups = [float(st.t_s[i]) for i in ch if not v[i]]
    downs = [float(st.t_s[i]) for i in ch if v[i]]
    return ups, downs


def _r(x: float, nd: int = 6) -> float | None:
    return round(float(x), nd) if math.isfinite(x) else None


def _vec(v: Iterable[float] | None, nd: int = 4) -> list[float | None] | None:
    return None if v is None else [_r(x, nd) for x in v]


# ----------------------------------------------------------------------------------------------- replay
def replay_log(path: str | Path, options: ReplayOptions | None = None,
               progress: Callable[[float], None] | None = None) -> ReplayResult:
    """Replay one log. Never raises for a bad log: ``ok`` False and ``reason`` say why."""
    opts = options or ReplayOptions()
    p = Path(path)
    summary: dict[str, Any] = {"log": p.name, "schema": 1}
    try:
        got = read_log(p, opts.vehicle_spec)
    except (LogError, OSError) as e:
        return _failed(p, summary, str(e))
    return replay_data(p, got, opts, progress)


def replay_data(p: Path, got: LogData | TlogSamples, opts: ReplayOptions,
                progress: Callable[[float], None] | None = None) -> ReplayResult:
    """Replay what a reader returned (tests build incomplete logs this way)."""
    summary: dict[str, Any] = {"log": p.name, "schema": 1}
    if isinstance(got, TlogSamples):
        data, stream = got.data, got.samples
    else:
        data, stream = got, None
    summary.update(format=data.format.value, autopilot=data.autopilot, imu_semantics=data.imu_semantics.value,
                   messages_read=data.messages_read, notes=list(data.notes), skipped=list(data.skipped))
    if data.imu is None or len(data.imu) < 2:
        return _failed(p, summary, "no IMU samples")
    if data.attitude is None or len(data.attitude) == 0:
        return _failed(p, summary, "no attitude samples")
    if data.motors is None or len(data.motors) == 0:
        return _failed(p, summary, "no motor outputs: " + (data.skipped[-1] if data.skipped else "none in the log"))
    try:
        vehicle, vdesc, is_default = resolve_vehicle(opts.vehicle_spec, data)
    except NoVehicle as e:
        return _failed(p, summary, str(e))
    motors = data.motors
    if data.motors_are_pwm:
        motors = Stream(motors.t_s, np.vectorize(vehicle.output_from_pwm)(motors.values))
    if motors.values.shape[1] < vehicle.n_rotors:
        return _failed(p, summary, f"{motors.values.shape[1]} motor outputs for a {vehicle.n_rotors}-rotor vehicle")

    cfg = opts.config
    live = cfg.service.to_pipeline_config() if cfg is not None else PipelineConfig()
    est_kind = live.estimator
    w = vehicle.weight_n
    sup = SupervisorParams()
    if is_default:  # a guessed vehicle: thresholds relative to its weight; a described one: the live defaults
        sup = replace(sup, f_c_n=(COLLISION_THRESHOLD_WEIGHT_FRAC * w,) * 3,
                      f_contact_n=CONTACT_THRESHOLD_WEIGHT_FRAC * w)
    if cfg is not None:  # what the file sets wins
        sup = replace(sup, **{k: getattr(live.supervisor, k) for k in cfg.set_under("supervisor")})
    # inputs resampled onto the IMU clock are always fresh; a .tlog is gated as live
    gating = GatingParams() if stream is not None else REPLAY_GATING
    if cfg is not None and any(k.startswith("estimator.gating.") for k in cfg.set_keys):
        gating = live.estimator_params.gating
    # the replay calibrates the thrust scale its own way (below): the in-flight learner's fit is reported only
    base_params = replace(live.estimator_params, gating=gating, thrust_scale=1.0,
                          calibration=replace(live.estimator_params.calibration, apply=CalibrationApply.REPORT))

    def samples() -> Iterable[object]:
        if stream is not None:
            return stream
        return iter_samples(al)

    al = align(data, motors) if stream is None else None
    segments: list[Segment] | None = None
    engine = "streaming (requested)"
    why_not = streaming_only(base_params)
    if opts.engine == "batch" and why_not is not None:
        engine = f"streaming ({why_not})"
    elif opts.engine == "batch":
        if al is not None:
            segments = segments_from_aligned(al)
        else:
            assert stream is not None
            segments = segments_from_tlog(stream, base_params)
        engine = "batch" if segments is not None else \
            "streaming (a .tlog whose input queues the batch form does not model)"

    # ---- thrust scale: the prior from the autopilot's hover thrust, then the log's hover windows
    prior = 1.0
    prior_src = "vehicle file"
    if is_default and data.hover_thrust_norm is not None:
        prior = w / (vehicle.thrust_max_n * vehicle.rel_thrust(data.hover_thrust_norm))
        prior_src = "autopilot hover thrust"
    prior = min(10.0, max(0.1, prior))
    calib: dict[str, Any] = {"prior_thrust_scale": _r(prior), "prior_source": prior_src}
    n_total = len(data.imu)

    user_cache: dict[float, list[BatchResult]] = {}  # batch: the user estimator's results by thrust scale

    def user_results(scale: float) -> list[BatchResult]:
        assert segments is not None
        if scale not in user_cache:
            user_cache[scale] = estimate_segments(est_kind, vehicle, replace(base_params, thrust_scale=scale),
                                                  segments)
        return user_cache[scale]

    def run(scale: float) -> RunResult:
        nonlocal segments, engine
        pc = PipelineConfig(est_kind, replace(base_params, thrust_scale=scale), sup)
        if segments is not None:
            try:
                return run_batch(vehicle, pc, segments, progress, n_total, user_results(scale))
            except NotBatchable as e:
                segments = None
                engine = f"streaming ({e})"
        return _run_pipeline(vehicle, pc, samples, progress, n_total)

    if cfg is not None and cfg.sets("estimator.thrust_scale"):
        scale = live.estimator_params.thrust_scale
        calib.update(method=f"fixed by {cfg.source}", thrust_scale=_r(scale))
        result = run(scale)
    elif not is_default:
        # a described vehicle flies with its own model, as the daemon would: the calibrator's hover windows
        # during the replay (windows_after) report how well it fits, nothing is applied
        scale = live.estimator_params.thrust_scale
        calib.update(method="vehicle file (reported, not applied: see windows_after)", thrust_scale=_r(scale))
        result = run(scale)
    else:
        # the replay at the prior is also the first calibration pass: its estimator's calibrator finds the
        # hover windows; a second replay only if they move the scale by more than PRIOR_CONFIRMED_TOL
        scale = prior
        # streaming: the whole replay at the prior. Batch: only its user estimator (the same calibrator events:
        # they do not depend on the supervisor), and the pipeline once the scale is settled
        first = run(prior) if segments is None else None
        evs = first.calibration if first is not None else [e for r in user_results(prior) for e in r.calibration]
        hover = [c for c in evs if c.kind is CalibrationKind.THRUST_SCALE]
        landed = [c for c in evs if c.kind is CalibrationKind.ACCEL_OFFSET]
        calib["landed_windows"] = len(landed)
        if landed:
            calib["accel_offset_n"] = _r(landed[-1].accel_offset_n, 4)
        found: float | None = None
        if hover:
            found = _clamp_scale(_weighted_median([c.thrust_scale for c in hover], [c.duration_s for c in hover]))
            calib.update(method="hover windows", hover_windows=len(hover),
                         hover_window_scales=[_r(c.thrust_scale, 4) for c in hover][:50],
                         hover_time_s=_r(sum(c.duration_s for c in hover), 3))
        elif _max_thrust_ratio(vehicle, motors, prior) < WIDE_CALIBRATION.min_hover_thrust_ratio:
            calib.update(method="prior only (the motors never came near hover thrust)", hover_windows=0)
        else:
            found, info = _calibrate(vehicle, base_params, prior, samples, data, segments)
            calib.update(info)
        calib["calibrated_thrust_scale"] = _r(found) if found is not None else None
        if found is not None and abs(found / prior - 1.0) > PRIOR_CONFIRMED_TOL:
            scale = found
        elif found is not None:
            calib["method"] += f" (within {PRIOR_CONFIRMED_TOL:.0%} of the prior: the prior stands)"
        result = first if first is not None and scale == prior else run(scale)
        calib["thrust_scale"] = _r(scale)
    summary["vehicle"] = {"name": vdesc, "mass_kg": vehicle.mass_kg, "n_rotors": vehicle.n_rotors,
                          "thrust_model_factor": vehicle.thrust_model_factor, "default": is_default}
    params = replace(base_params, thrust_scale=scale)
    events, rows, stats = result.events, result.rows, result.stats
    summary["engine"] = engine
    if progress is not None:
        progress(1.0)
    thrust_final = [c for c in result.calibration if c.kind is CalibrationKind.THRUST_SCALE]
    calib["windows_after"] = [{"t_s": _r(c.t_s, 4), "relative_scale": _r(c.relative_scale, 4),
                               "status": c.status.value} for c in thrust_final]
    calib["status"] = result.calibration_status
    summary["calibration"] = calib

    rej = {k.value: v for k, v in sorted(stats.rejected_steps.items(), key=lambda kv: kv[0].value) if v}
    rej_in = {k.value: v for k, v in sorted(stats.rejected_inputs.items(), key=lambda kv: kv[0].value) if v}
    summary["samples"] = {"imu": n_total, "accepted": stats.accepted, "valid_estimates": len(rows),
                          "rejected_steps": rej, "rejected_inputs": rej_in, "estimator_resets": stats.resets,
                          "t_first_s": _r(float(data.imu.t_s[0])), "t_last_s": _r(float(data.imu.t_s[-1])),
                          "imu_rate_hz": _r(1.0 / float(np.median(np.diff(data.imu.t_s))), 2)}
    for k, v in rej.items():
        summary["skipped"].append(f"estimator: {v} IMU samples rejected ({k})")
    if not len(rows):
        return _failed(p, summary, "no valid estimate: every IMU sample was rejected "
                                   f"({', '.join(rej) or 'warm-up only'})", events=events)
    summary.update(_event_summary(events, data))
    summary["settings"] = {"config": Path(cfg.source).name if cfg is not None else None,
                           "estimator": est_kind.value, "k_force_rad_s": params.k_i_force_rad_s,
                           "k_torque_rad_s": params.k_i_torque_rad_s, "thrust_scale": _r(scale),
                           "f_c_n": [_r(x) for x in sup.f_c_n], "f_contact_n": _r(sup.f_contact_n),
                           "k_detect_rad_s": sup.k_detect_rad_s, "k_baseline_rad_s": sup.k_baseline_rad_s,
                           "inputs_resampled_to_imu": stream is None,
                           "motor_filter_hz": data.imu_filter_hz if (
                               stream is None and data.imu_semantics is ImuSemantics.FILTERED) else None}
    det = result.detection
    air = det[:, 2] > 0.5
    summary["detection"] = {
        "signal_max_airborne_n": _r(float(det[air, 1].max()), 4) if air.any() else None,
        "airborne_s": _r(float(np.diff(det[:, 0])[air[1:]].sum()) if len(det) > 1 else 0.0, 2),
        "threshold_n": _r(min(sup.f_c_n), 4)}
    res = ReplayResult(str(p), True, "", summary, events, rows, det, data.position)
    summary["ok"] = True
    return res


def _run_pipeline(vehicle: VehicleParams, config: PipelineConfig, samples: Callable[[], Iterable[object]],
                  progress: Callable[[float], None] | None, n_total: int) -> RunResult:
    """The streaming engine: the Pipeline sample by sample, exactly as the daemon steps it."""
    pipe = Pipeline(vehicle, config)
    events: list[Event] = []
    rows: list[tuple[float, ...]] = []
    det_rows: list[tuple[float, float, float]] = []
    cal: list[CalibrationEvent] = []
    sv = pipe.supervisor
    n_seen = 0

    def step(imu: ImuSample) -> None:
        nonlocal n_seen
        out = pipe.step(imu)
        n_seen += 1
        if out.events:
            events.extend(out.events)
        if out.calibration:
            cal.extend(out.calibration)
        e = out.estimate
        if e is not None and e.valid:
            rows.append((e.t_s, *e.force_ned, *e.torque_ned))
        r = out.per_sample
        if r is not None and r.valid and r.dt_s > 0.0:
            det_rows.append((r.t_s, _signal(sv), 1.0 if sv.phase is FlightPhase.AIRBORNE else 0.0))
        if progress is not None and n_seen % 2000 == 0:
            progress(min(0.99, n_seen / max(1, n_total)))

    _feed(samples(), pipe.push, step, lambda: _reset_pipeline(pipe))
    return RunResult(events, np.array(rows, dtype=float).reshape(-1, 7), np.array(det_rows).reshape(-1, 3), cal,
                     pipe.estimator.stats, pipe.estimator.calibration_status.value)


def _clamp_scale(s: float) -> float:
    return min(10.0, max(0.1, s))


def _max_thrust_ratio(vehicle: VehicleParams, motors: Stream, scale: float) -> float:
    """The largest modelled thrust over the log, as a fraction of the weight."""
    u = np.clip(motors.values[:, : vehicle.n_rotors], 0.0, 1.0)
    f = vehicle.thrust_model_factor
    rel = f * u * u + (1.0 - f) * u
    omega = np.where(u > 0.0, np.maximum(vehicle.omega_min_rad_s, vehicle.omega_max_rad_s * np.sqrt(rel)), 0.0)
    thrust = scale * vehicle.k_f * np.sum(omega * omega, axis=1)
    return float(thrust.max() / vehicle.weight_n) if thrust.size else 0.0


def _calibration_pass(vehicle: VehicleParams, params: EstimatorParams,
                      samples: Callable[[], Iterable[object]], segments: list[Segment] | None,
                      kind: EstimatorKind = EstimatorKind.HYBRID) -> list[CalibrationEvent]:
    """The calibrator's events of an estimator over the log (batch form when the log allows it)."""
    if segments is not None:
        return [e for r in estimate_segments(kind, vehicle, params, segments) for e in r.calibration]
    est = make_estimator(kind, vehicle, params)
    evs: list[CalibrationEvent] = []
    n = 0

    def step(imu: ImuSample) -> None:
        nonlocal n
        est.step(imu)
        n += 1
        if n % 1000 == 0:  # the calibrator keeps a bounded queue
            evs.extend(est.drain_events())

    _feed(samples(), est.push, step, est.reset)
    evs.extend(est.drain_events())
    return evs


def _in_air(t0: float, t1: float, landed: Stream | None, position: Stream | None) -> bool:
    """The autopilot's land detector says in air over [t0, t1]; without one, the vehicle is > 0.5 m above
    the lowest height of the log."""
    if landed is not None and len(landed):
        i0 = int(np.searchsorted(landed.t_s, t0, side="right")) - 1
        i1 = int(np.searchsorted(landed.t_s, t1, side="right"))
        if i0 < 0 or not np.all(landed.values[i0:i1, 0] < 0.5):
            return False
        # a land detector clears "landed" at spool-up, and a ground run-up can fool it: only a hover well
        # after its take-off counts (in air from the log's start is fine)
        was_landed = np.flatnonzero(landed.values[: i0 + 1, 0] >= 0.5)
        if was_landed.size == 0:
            return True
        t_takeoff = float(landed.t_s[was_landed[-1] + 1])
        return t0 - t_takeoff >= MIN_AIRBORNE_BEFORE_HOVER_S
    if position is not None and len(position):
        m = (position.t_s >= t0) & (position.t_s <= t1)
        z_ground = float(np.max(position.values[:, 2]))
        return bool(m.any() and np.all(position.values[m, 2] < z_ground - 0.5))
    return False


def _calibrate(vehicle: VehicleParams, base: EstimatorParams, prior: float,
               samples: Callable[[], Iterable[object]], data: LogData,
               segments: list[Segment] | None) -> tuple[float | None, dict[str, Any]]:
    """When the replay at the prior found no 2 s hover window: 0.5 s windows, then, if the prior is so far off
    that no window passes the calibrator's thrust-ratio gate, a wide gate with the windows checked against
    the autopilot's land detector (or the height), so a vehicle resting on idle motors is not taken for
    hovering. (None, info) when nothing is found."""
    info: dict[str, Any] = {}
    for label, cp, check in (("short hover windows", RELAXED_CALIBRATION, False),
                             ("wide thrust gate, in-air windows", WIDE_CALIBRATION, True)):
        evs = _calibration_pass(vehicle, replace(base, thrust_scale=prior, calibration=cp), samples, segments)
        hover = [e for e in evs if e.kind is CalibrationKind.THRUST_SCALE]
        if check:
            hover = [e for e in hover if _in_air(e.t_s - e.duration_s, e.t_s, data.landed, data.position)]
        if hover:
            s = _clamp_scale(_weighted_median([e.thrust_scale for e in hover], [e.duration_s for e in hover]))
            info.update(method=label, hover_windows=len(hover),
                        hover_window_scales=[_r(e.thrust_scale, 4) for e in hover][:50],
                        hover_time_s=_r(sum(e.duration_s for e in hover), 3))
            return s, info
    info.update(method="prior only (no hover window in the log)", hover_windows=0)
    return None, info


def _event_summary(events: list[Event], data: LogData) -> dict[str, Any]:
    coll = [e for e in events if isinstance(e, CollisionEvent)]
    to = [e for e in events if isinstance(e, TakeoffEvent)]
    la = [e for e in events if isinstance(e, LandingEvent)]
    counts: dict[str, int] = {}
    for e in events:
        counts[e.type.value] = counts.get(e.type.value, 0) + 1
    ap_to, ap_la = _transitions(data.landed)
    out: dict[str, Any] = {
        "event_counts": dict(sorted(counts.items())),
        "collisions": [{"t_s": _r(e.t_s), "approach_speed_m_s": _r(e.approach_speed_m_s, 3),
                        "contact_point_b": _vec(e.contact_point_b), "plane_point_ned": _vec(e.plane_point_ned),
                        "plane_normal_ned": _vec(e.plane_normal_ned), "surface_class": e.surface_class.value,
                        "force_ned": _vec(e.force_ned, 3), "confidence": _r(e.confidence, 3)} for e in coll],
        "takeoffs": [{"t_s": _r(e.t_s), "t_detected_s": _r(e.t_detected_s)} for e in to],
        "landings": [{"t_s": _r(e.t_s), "t_detected_s": _r(e.t_detected_s), "consistent": e.consistent}
                     for e in la],
        "autopilot_land_detector": None if data.landed is None else {"takeoffs_s": [_r(t) for t in ap_to],
                                                                     "landings_s": [_r(t) for t in ap_la]},
    }
    return out


def _failed(p: Path, summary: dict[str, Any], reason: str, events: list[Event] | None = None) -> ReplayResult:
    summary["ok"] = False
    summary["reason"] = reason
    summary.setdefault("skipped", []).append(f"whole log: {reason}")
    return ReplayResult(str(p), False, reason, summary, events or [])


__all__ = ["LOG_SUFFIXES", "LandedState", "ReplayOptions", "ReplayResult", "TlogSamples", "detect_format",
           "read_log", "replay_data", "replay_log"]
