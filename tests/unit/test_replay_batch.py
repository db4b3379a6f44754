"""The replay's batch engine (companion/replay/batchrun.py, core/estimation/batch.py) against the streaming
Pipeline the daemon runs: on a real PX4 log and on the simulator's .tlog, estimator by estimator and event by
event; .tlog arrival order (late samples, queues) and the fall-back to streaming."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.estimation import CalibrationApply, EstimatorKind, make_estimator
from companion.core.estimation.batch import estimate_batch
from companion.core.estimation.calibration import ThrustScaleCalibrator
from companion.core.estimation.params import EstimatorParams
from companion.core.pipeline import Pipeline, PipelineConfig
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs
from companion.core.supervision.events import CollisionEvent, Event, event_to_dict
from companion.replay.batchrun import per_sample_params, segments_from_aligned, segments_from_tlog, streaming_only
from companion.replay.driver import REPLAY_GATING, ReplayOptions, read_log, replay_data, replay_log
from companion.replay.logdata import TlogSamples
from companion.replay.outputs import write_outputs
from companion.replay.streams import align, iter_samples
from companion.replay.tlog import read_tlog
from companion.replay.vehicles import resolve_vehicle
from tests.replay_support import write_sim_tlog

DATA = Path(__file__).resolve().parents[1] / "data" / "logs"
FORCE_TOL_N = 1e-9  # batch vs streaming estimates: rounding only
TORQUE_TOL_N_M = 1e-9
POINT_TOL_M = 0.01  # the tolerances for events, if the last bits ever flip a comparison
INPUTS = (AttitudeSample, MotorOutputs, LocalPosition)


@pytest.fixture(scope="module")
def sim_tlog(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("tlog") / "wall.tlog"
    write_sim_tlog(p, 4.5)
    return p


def _streaming(kind: EstimatorKind, vehicle, params, samples) -> tuple[list, list]:
    """The streaming estimator fed in the given order; its estimates per IMU sample and its calibrator events."""
    est = make_estimator(kind, vehicle, params)
    out, cal = [], []
    for s in samples:
        if isinstance(s, ImuSample):
            out.append(est.step(s))
            cal.extend(est.drain_events())
        elif isinstance(s, INPUTS):
            est.push(s)
    return out, cal


def _assert_same_estimates(batch, stream: list, cal_stream: list | None = None) -> None:
    acc = np.array([o is not None for o in stream])
    np.testing.assert_array_equal(batch.accepted, acc)
    np.testing.assert_array_equal(batch.valid, [bool(o and o.valid) for o in stream])
    z3 = (0.0, 0.0, 0.0)
    np.testing.assert_allclose(batch.force_ned, [o.force_ned if o else z3 for o in stream], rtol=0, atol=FORCE_TOL_N)
    np.testing.assert_allclose(batch.torque_b, [o.torque_b if o else z3 for o in stream], rtol=0,
                               atol=TORQUE_TOL_N_M)
    np.testing.assert_array_equal(batch.dt_s, [o.dt_s if o else 0.0 for o in stream])
    np.testing.assert_array_equal(batch.q_ned_b, [o.q_ned_b if o else (0.0,) * 4 for o in stream])
    if cal_stream is not None:
        assert [(e.kind, e.t_s, e.n_samples) for e in batch.calibration] == \
            [(e.kind, e.t_s, e.n_samples) for e in cal_stream]
        np.testing.assert_allclose([e.thrust_scale for e in batch.calibration],
                                   [e.thrust_scale for e in cal_stream], rtol=1e-9)


def test_batch_estimators_equal_streaming_on_a_real_log() -> None:
    # GIVEN a real PX4 flight (SITL: take-off, hover, landing) with its inputs resampled onto the IMU clock
    data = read_log(DATA / "sample_px4_events.ulg")
    vehicle, _, _ = resolve_vehicle(None, data)
    al = align(data, data.motors)
    (seg,) = segments_from_aligned(al)
    user = replace(PipelineConfig().estimator_params, gating=REPLAY_GATING, thrust_scale=1.06)
    per_sample = per_sample_params(Pipeline(vehicle, PipelineConfig(EstimatorKind.HYBRID, user)))
    for params in (user, per_sample):
        # WHEN the pipeline's estimators run in batch and in streaming form
        b = estimate_batch(EstimatorKind.HYBRID, vehicle, params, seg.inputs)
        s, cal = _streaming(EstimatorKind.HYBRID, vehicle, params, iter_samples(al))
        # THEN the same steps are accepted, the estimates agree to rounding, the calibrator finds the same windows
        _assert_same_estimates(b, s, cal)
    assert sum(1 for e in cal if e.kind.value == "thrust_scale") == 0  # the per-sample estimator runs none
    b = estimate_batch(EstimatorKind.HYBRID, vehicle, user, seg.inputs)
    assert {e.kind.value for e in b.calibration} == {"thrust_scale", "accel_offset"}


def _reordered(tl: TlogSamples, late_every: int) -> list[object]:
    """The .tlog's samples with every ``late_every``-th attitude and motor sample arriving after the IMU
    sample of its own time (late: the streaming estimator takes it one step later)."""
    out: list[object] = []
    held: list[object] = []
    k = 0
    for s in tl.samples:
        if isinstance(s, AttitudeSample | MotorOutputs):
            k += 1
            if k % late_every == 0:
                held.append(s)
                continue
        out.append(s)
        if isinstance(s, ImuSample) and held:
            out.extend(held)
            held = []
    return out + held


@pytest.mark.parametrize("late_every", [0, 7])
def test_batch_estimators_equal_streaming_on_the_simulators_tlog(sim_tlog: Path, late_every: int) -> None:
    # GIVEN the wall scenario as a .tlog (1 kHz IMU, rigid impacts), in arrival order, with late samples or not
    vehicle = load_vehicle("paper-quad")
    tl = read_tlog(sim_tlog, vehicle)
    samples = _reordered(tl, late_every) if late_every else tl.samples
    pipe = Pipeline(vehicle, PipelineConfig())
    segs = segments_from_tlog(samples, pipe.estimator.params)
    assert segs is not None and len(segs) == 1
    if late_every:
        assert np.count_nonzero(segs[0].inputs.att_from_t_s != segs[0].inputs.att_t_s) > 100
    for kind, params in ((EstimatorKind.HYBRID, pipe.estimator.params), (EstimatorKind.HYBRID, per_sample_params(pipe)),
                         (EstimatorKind.MOMENTUM, pipe.estimator.params)):
        b = estimate_batch(kind, vehicle, params, segs[0].inputs)
        s, cal = _streaming(kind, vehicle, params, samples)
        _assert_same_estimates(b, s, cal)


def _assert_same_events(a: list[Event], b: list[Event], imu_period_s: float) -> None:
    assert [e.type for e in a] == [e.type for e in b]
    for x, y in zip(a, b):
        assert abs(x.t_s - y.t_s) <= imu_period_s + 1e-9
        if isinstance(x, CollisionEvent):
            np.testing.assert_allclose(x.contact_point_b, y.contact_point_b, atol=POINT_TOL_M)


@pytest.mark.parametrize("which", ["ulog", "tlog-paper-quad", "tlog-default"])
def test_batch_replay_equals_streaming_replay(which: str, sim_tlog: Path, tmp_path: Path) -> None:
    log = DATA / "sample_px4_events.ulg" if which == "ulog" else sim_tlog
    opts = ReplayOptions(vehicle="paper-quad" if which == "tlog-paper-quad" else None)
    a = replay_log(log, replace(opts, engine="batch"))
    b = replay_log(log, replace(opts, engine="streaming"))
    assert a.ok and b.ok
    assert a.summary["engine"] == "batch"
    # THEN the same events (count, types, times within one IMU period, contact points within 1 cm) ...
    period = 1.0 / a.summary["samples"]["imu_rate_hz"]
    _assert_same_events(a.events, b.events, period)
    assert any(isinstance(e, CollisionEvent) for e in a.events) == (which != "ulog")
    # ... the same wrench rows and detection signal, to rounding, and the same summary
    np.testing.assert_allclose(a.wrench, b.wrench, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.detection, b.detection, rtol=0, atol=1e-9)
    sa = {k: v for k, v in a.summary.items() if k != "engine"}
    sb = {k: v for k, v in b.summary.items() if k != "engine"}
    # the in-flight thrust-model learner (gated by the supervisor) is a streaming feature; its reports can set
    # the calibrator's final status there
    sa["calibration"] = {k: v for k, v in sa["calibration"].items() if k != "status"}
    sb["calibration"] = {k: v for k, v in sb["calibration"].items() if k != "status"}
    assert sa == sb
    # and the events' every field (the live schema) to rounding
    for x, y in zip(a.events, b.events):
        _assert_close(event_to_dict(x), event_to_dict(y))
    write_outputs(a, tmp_path / "a")
    write_outputs(b, tmp_path / "b")
    assert (tmp_path / "a" / "wrench.csv").read_text().count("\n") == len(b.wrench) + 1


def _assert_close(x: object, y: object) -> None:
    if isinstance(x, dict):
        assert isinstance(y, dict) and x.keys() == y.keys()
        for k in x:
            _assert_close(x[k], y[k])
    elif isinstance(x, list):
        assert isinstance(y, list) and len(x) == len(y)
        for u, v in zip(x, y):
            _assert_close(u, v)
    elif isinstance(x, float) and isinstance(y, float):
        assert x == pytest.approx(y, rel=1e-6, abs=1e-9)
    else:
        assert x == y


def test_tlog_with_late_samples_replays_in_batch(sim_tlog: Path) -> None:
    # GIVEN the .tlog's samples with late attitude and motor samples (as a real link delivers them)
    vehicle = load_vehicle("paper-quad")
    tl = read_tlog(sim_tlog, vehicle)
    late = TlogSamples(tl.path, _reordered(tl, 5), tl.data)
    opts = ReplayOptions(vehicle="paper-quad")
    a = replay_data(sim_tlog, late, opts)
    b = replay_data(sim_tlog, late, replace(opts, engine="streaming"))
    # THEN the batch engine takes them as the streaming pipeline does: the same events
    assert a.summary["engine"] == "batch"
    _assert_same_events(a.events, b.events, 1e-3)
    np.testing.assert_allclose(a.wrench, b.wrench, rtol=0, atol=1e-9)


def test_tlog_the_batch_form_cannot_reproduce_falls_back_to_streaming(sim_tlog: Path) -> None:
    # GIVEN a .tlog whose IMU stops for 0.4 s while attitude and motor outputs keep coming (the streaming
    # estimator's queue of samples ahead of the IMU overflows: 400 > max_pending = 256)
    vehicle = load_vehicle("paper-quad")
    tl = read_tlog(sim_tlog, vehicle)
    imu_t = [s.t_s for s in tl.samples if isinstance(s, ImuSample)]
    cut = [s for s in tl.samples if not (isinstance(s, ImuSample) and 2.0 <= s.t_s < 2.4)]
    assert len(imu_t) - sum(isinstance(s, ImuSample) for s in cut) == 400
    assert segments_from_tlog(cut, Pipeline(vehicle, PipelineConfig()).estimator.params) is None
    res = replay_data(sim_tlog, TlogSamples(tl.path, cut, tl.data), ReplayOptions(vehicle="paper-quad"))
    # THEN it replays through the streaming pipeline, and says so
    assert res.ok
    assert res.summary["engine"].startswith("streaming (")


def test_calibrator_continues_across_segments() -> None:
    # GIVEN a calibrator handed to two batch calls (a reboot between them) THEN its landed reference carries over
    data = read_log(DATA / "sample_px4_events.ulg")
    vehicle, _, _ = resolve_vehicle(None, data)
    (seg,) = segments_from_aligned(align(data, data.motors))
    params = replace(PipelineConfig().estimator_params, gating=REPLAY_GATING, thrust_scale=1.06)
    cal = ThrustScaleCalibrator(params.calibration, vehicle.mass_kg, params.thrust_scale)
    first = estimate_batch(EstimatorKind.HYBRID, vehicle, params, seg.inputs, calibrator=cal)
    assert cal.landed_reference and first.calibration
    cal.reset_phase()
    again = estimate_batch(EstimatorKind.HYBRID, vehicle, params, seg.inputs, calibrator=cal)
    assert again.calibration_status is cal.status
    assert [e.t_s for e in again.calibration] == [e.t_s for e in first.calibration]


def test_tlog_frames_are_pymavlinks(sim_tlog: Path, tmp_path: Path) -> None:
    from pymavlink import mavutil

    from companion.link._mav import MAVLink
    from companion.replay.tlog import iter_tlog_frames

    def with_mavutil(p: Path) -> list:
        conn = mavutil.mavlink_connection(str(p), dialect="common", robust_parsing=True)
        out = []
        while (m := conn.recv_msg()) is not None:
            if m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN"):
                out.append(m.get_msgbuf())
        conn.close()
        return out

    raw = sim_tlog.read_bytes()
    bad = tmp_path / "garbage.tlog"
    bad.write_bytes(raw[: len(raw) // 2] + bytes(range(256)) * 4 + raw[len(raw) // 2 : -7])
    for p in (sim_tlog, bad):
        # GIVEN a .tlog (and one with garbage inside and a cut last frame) WHEN framed by the replay's reader
        ours = [m for m in iter_tlog_frames(p.read_bytes(), MAVLink(None))]
        # THEN the same messages as pymavlink's own tlog reader, byte for byte (garbage can pass for a frame of
        # an unknown message to both), and the bad stretches counted
        assert [m.get_msgbuf() for m in ours if m is not None and not m.get_type().startswith("UNKNOWN")] == \
            with_mavutil(p)
        assert (None in ours) == (p is bad)


def test_late_motor_output_after_a_rejected_imu_sample_falls_back(sim_tlog: Path) -> None:
    # GIVEN an IMU sample both estimators reject (out of range) with a motor-output sample that arrived after it,
    # stamped at its time (late): the streaming estimator applies it from its last accepted step, not from there
    vehicle = load_vehicle("paper-quad")
    tl = read_tlog(sim_tlog, vehicle)
    out: list[object] = []
    pending: MotorOutputs | None = None
    for s in tl.samples:
        if isinstance(s, MotorOutputs) and abs(s.t_s - 2.5) < 5e-4:
            pending = s
            continue
        if isinstance(s, ImuSample) and pending is not None and s.t_s >= pending.t_s:
            out.append(ImuSample(s.t_s, (1e6, 0.0, 0.0), s.gyro_b))
            out.append(pending)
            pending = None
            continue
        out.append(s)
    assert pending is None
    res = replay_data(sim_tlog, TlogSamples(tl.path, out, tl.data), ReplayOptions(vehicle="paper-quad"))
    ref = replay_data(sim_tlog, TlogSamples(tl.path, out, tl.data), ReplayOptions(vehicle="paper-quad",
                                                                                 engine="streaming"))
    # THEN the batch engine notices after its estimates and the log replays through the streaming pipeline
    assert res.ok
    assert res.summary["engine"] == "streaming (a motor-output sample arrived late after a rejected IMU sample)"
    assert [e.type for e in res.events] == [e.type for e in ref.events]
    assert res.summary["samples"]["rejected_steps"].get("out_of_range", 0) >= 1


def test_a_learned_thrust_model_applied_in_flight_needs_the_streaming_engine() -> None:
    # GIVEN the default parameters (calibrator on, learner on, apply = auto) THEN only streaming follows them
    p = EstimatorParams()
    assert p.calibration.apply is CalibrationApply.AUTO and p.calibration.learning.enabled
    assert streaming_only(p) is not None
    # WHEN the learned model is only reported, or the learner or the calibrator is off THEN the batch form can
    for cal in (replace(p.calibration, apply=CalibrationApply.REPORT),
                replace(p.calibration, learning=replace(p.calibration.learning, enabled=False)),
                replace(p.calibration, enabled=False)):
        assert streaming_only(replace(p, calibration=cal)) is None
