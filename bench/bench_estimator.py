"""Benchmark the wrench estimators: streaming cost per sample, batch throughput, and how both
compare with pymavlink decoding one HIGHRES_IMU frame, all in the same run.

Streaming: every IMU sample comes with an attitude and a motor-output sample (the worst
case: all streams at the IMU rate), a LocalPosition every 20th; the IMU ``step()`` and the
``push()`` calls are timed one by one (median and p99 over all samples; of ``--rounds``
interleaved rounds the one with the lowest median is kept). The samples hold plain Python floats,
as every driver hands them over (until 2026-12-16 they held numpy scalars, which cost ~1.7x).
Batch: ``estimate_batch`` over ``--batch-samples`` samples at 1 kHz (floor for the hybrid: 1 M samples/s).
The data are synthetic hover-like samples with noise (seeded); the cost does not depend
on the values. CPU time (process_time) is reported beside wall time for the batch: the
machines are shared, and wall time suffers most from it.

    .venv/bin/python bench/bench_estimator.py                 # table
    .venv/bin/python bench/bench_estimator.py --json out.json # and a JSON record
    .venv/bin/python bench/bench_estimator.py --check         # exit 1 if the hybrid batch floor is missed
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported (else MAVLink 1)

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from companion.config.vehicle import load_vehicle
from companion.core.estimation import (
    CalibrationParams,
    EstimatorKind,
    EstimatorParams,
    make_estimator,
)
from companion.core.estimation.batch import BatchInputs, estimate_batch
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs
from companion.core.vehicle import VehicleParams

G = 9.80665
BATCH_FLOOR_HZ = 1e6


@dataclass
class Streams:
    t: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    q: np.ndarray
    outputs: np.ndarray
    vel: np.ndarray


def synthetic(vehicle: VehicleParams, n: int, seed: int, dt: float = 1e-3) -> Streams:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    accel = np.tile([0.0, 0.0, -G], (n, 1)) + rng.normal(0.0, 0.3, (n, 3))
    gyro = rng.normal(0.0, 0.02, (n, 3))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    q[:, 1] = 0.02 * np.sin(2.0 * t)
    q /= np.linalg.norm(q, axis=1)[:, None]
    outputs = np.clip(vehicle.hover_thrust_norm + rng.normal(0.0, 0.02, (n, vehicle.n_rotors)), 0.0, 1.0)
    vel = rng.normal(0.0, 0.5, (n, 3))
    return Streams(t, accel, gyro, q, outputs, vel)


def pct(xs: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(xs), p))


def bench_streaming(
    vehicle: VehicleParams, kind: EstimatorKind, params: EstimatorParams, s: Streams, n: int
) -> dict[str, float]:
    # plain Python floats, as every driver hands them over (the MAVLink decoder's struct fields, replay's
    # tolist(), the harness's float()): arithmetic on numpy scalars costs several times more per operation
    t_l, acc_l, gyr_l, q_l = s.t.tolist(), s.accel.tolist(), s.gyro.tolist(), s.q.tolist()
    out_l, vel_l = s.outputs.tolist(), s.vel.tolist()
    imu = [ImuSample(t_l[k], tuple(acc_l[k]), tuple(gyr_l[k])) for k in range(n)]  # type: ignore[arg-type]
    att = [AttitudeSample(t_l[k], tuple(q_l[k])) for k in range(n)]  # type: ignore[arg-type]
    mot = [MotorOutputs(t_l[k], tuple(out_l[k])) for k in range(n)]
    pos = [LocalPosition(t_l[k], (0.0, 0.0, 0.0), tuple(vel_l[k])) for k in range(n)]  # type: ignore[arg-type]
    est = make_estimator(kind, vehicle, params)
    clock = time.perf_counter_ns
    t_step: list[float] = []
    t_att: list[float] = []
    t_mot: list[float] = []
    t_pos: list[float] = []
    gc.disable()
    try:
        for k in range(n):
            a = clock()
            est.push_attitude(att[k])
            b = clock()
            est.push_motors(mot[k])
            c = clock()
            if k % 20 == 0:  # LOCAL_POSITION_NED at 50 Hz
                est.push_position(pos[k])
            d = clock()
            r = est.step(imu[k])
            e = clock()
            if r is None and k > 0:
                raise RuntimeError(f"{kind.value}: step {k} rejected ({est.last_reject})")
            t_att.append((b - a) / 1e3)
            t_mot.append((c - b) / 1e3)
            if k % 20 == 0:
                t_pos.append((d - c) / 1e3)
            t_step.append((e - d) / 1e3)
    finally:
        gc.enable()
    warm = min(200, n // 10)
    t_step, t_att, t_mot = t_step[warm:], t_att[warm:], t_mot[warm:]
    total = [x + y + z for x, y, z in zip(t_step, t_att, t_mot)]
    return {
        "step_median_us": statistics.median(t_step),
        "step_p99_us": pct(t_step, 99),
        "push_attitude_median_us": statistics.median(t_att),
        "push_motors_median_us": statistics.median(t_mot),
        "push_position_median_us": statistics.median(t_pos),
        "per_sample_median_us": statistics.median(total),
        "per_sample_p99_us": pct(total, 99),
    }


def bench_batch(
    vehicle: VehicleParams, kind: EstimatorKind, params: EstimatorParams, s: Streams, repeats: int
) -> dict[str, float]:
    n = s.t.shape[0]
    inp = BatchInputs(
        imu_t_s=s.t,
        accel_b=s.accel,
        gyro_b=s.gyro,
        att_t_s=s.t,
        q_ned_b=s.q,
        motor_t_s=s.t,
        motor_outputs=s.outputs,
        pos_t_s=s.t[::20],
        vel_ned=s.vel[::20],
    )
    estimate_batch(kind, vehicle, params, inp)  # warm-up (page-in, caches)
    walls, cpus = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        r = estimate_batch(kind, vehicle, params, inp)
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
        if r.stats.accepted != n:
            raise RuntimeError(f"{kind.value}: batch rejected {n - r.stats.accepted} samples")
    return {
        "samples": n,
        "wall_s_best": min(walls),
        "samples_per_s_wall": n / min(walls),
        "samples_per_s_cpu": n / min(cpus),
    }


def bench_mavlink(n: int) -> dict[str, float]:
    """Cost of decoding one HIGHRES_IMU frame with pymavlink (common dialect, MAVLink 2)."""
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mavlink2.MAVLink_highres_imu_message(
        123456789, 0.1, -0.2, -9.8, 0.01, -0.02, 0.03, 0.2, 0.0, 0.4, 1013.0, 0.0, 12.0, 25.0, 0x1FFF, 0
    )
    frame = bytes(msg.pack(tx))
    rx = mavlink2.MAVLink(None)
    out = rx.parse_buffer(frame)
    assert out and out[0].get_type() == "HIGHRES_IMU" and abs(out[0].zacc + 9.8) < 1e-5, "decode check"
    clock = time.perf_counter_ns
    buf_t, char_t, pack_t = [], [], []
    for _ in range(n):
        a = clock()
        rx.parse_buffer(frame)
        b = clock()
        rx.parse_char(frame)
        c = clock()
        msg.pack(tx)
        d = clock()
        buf_t.append((b - a) / 1e3)
        char_t.append((c - b) / 1e3)
        pack_t.append((d - c) / 1e3)
    # the estimator's whole input for one sample: the IMU, the attitude it is rotated with, and the
    # motor outputs that give the control wrench (one of each at the IMU rate)
    att = mavlink2.MAVLink_attitude_quaternion_message(123456, 1.0, 0.0, 0.0, 0.0, 0.01, 0.02, 0.03, [0.0] * 4)
    act = mavlink2.MAVLink_actuator_output_status_message(123456789, 4, [0.22, 0.23, 0.22, 0.23] + [0.0] * 28)
    bundle = frame + bytes(att.pack(tx)) + bytes(act.pack(tx))
    got = rx.parse_buffer(bundle)
    assert got is not None and [m.get_type() for m in got] == ["HIGHRES_IMU", "ATTITUDE_QUATERNION",
                                                              "ACTUATOR_OUTPUT_STATUS"], "bundle decode check"
    bun_t = []
    for _ in range(n):
        a = clock()
        rx.parse_buffer(bundle)
        bun_t.append((clock() - a) / 1e3)
    return {
        "frame_bytes": len(frame),
        "parse_buffer_median_us": statistics.median(buf_t),
        "parse_char_median_us": statistics.median(char_t),
        "pack_median_us": statistics.median(pack_t),
        "input_bundle_decode_median_us": statistics.median(bun_t),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--vehicle", default="paper-quad", help="vehicle file name (configs/vehicles)")
    ap.add_argument("--stream-samples", type=int, default=20000, help="samples per streaming run")
    ap.add_argument("--kalman-samples", type=int, default=3000, help="samples for the (slow) Kalman run")
    ap.add_argument("--batch-samples", type=int, default=1_000_000, help="samples per batch run")
    ap.add_argument("--repeats", type=int, default=3, help="batch repetitions (best is reported)")
    ap.add_argument("--rounds", type=int, default=3, help="streaming rounds (the quietest is reported)")
    ap.add_argument("--mavlink-frames", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--check", action="store_true", help="exit 1 if the hybrid batch is below 1 M samples/s (CPU)")
    args = ap.parse_args(argv)

    vehicle = load_vehicle(args.vehicle)
    s_stream = synthetic(vehicle, args.stream_samples, args.seed)
    results: dict[str, object] = {
        "v": 1,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "vehicle": args.vehicle,
    }
    mav = bench_mavlink(args.mavlink_frames)
    results["mavlink_highres_imu_decode"] = mav

    configs: list[tuple[str, EstimatorKind, EstimatorParams]] = []
    no_cal = CalibrationParams(enabled=False)
    for kind in EstimatorKind:
        configs.append((kind.value, kind, EstimatorParams()))
    configs.append(("hybrid (no motor lag)", EstimatorKind.HYBRID, EstimatorParams(motor_lag=False)))
    configs.append(
        ("hybrid (no lag, no calib.)", EstimatorKind.HYBRID, EstimatorParams(motor_lag=False, calibration=no_cal))
    )

    stream: dict[str, dict[str, float]] = {}
    for _ in range(args.rounds):  # interleaved rounds; keep each config's quietest (lowest median)
        for name, kind, p in configs:
            n = args.kalman_samples if kind is EstimatorKind.KALMAN else args.stream_samples
            r = bench_streaming(vehicle, kind, p, s_stream, n)
            if name not in stream or r["step_median_us"] < stream[name]["step_median_us"]:
                stream[name] = r
    results["streaming"] = stream

    s_batch = synthetic(vehicle, args.batch_samples, args.seed + 1)
    batch: dict[str, dict[str, float]] = {}
    for name, kind, p in configs:
        if kind is EstimatorKind.KALMAN:
            continue  # no vectorised form: the batch call runs the streaming filter
        batch[name] = bench_batch(vehicle, kind, p, s_batch, args.repeats)
    results["batch"] = batch
    del s_batch

    dec = mav["parse_buffer_median_us"]
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, load {results['load_avg_1min']:.2f}, "
        f"Python {platform.python_version()}, numpy {np.__version__}, vehicle {args.vehicle}"
    )
    print(
        f"\npymavlink HIGHRES_IMU ({mav['frame_bytes']:.0f} B frame): parse_buffer {dec:.1f} us, "
        f"parse_char {mav['parse_char_median_us']:.1f} us, pack {mav['pack_median_us']:.1f} us (median)"
    )
    bun = mav["input_bundle_decode_median_us"]
    print(f"pymavlink decoding the estimator's input for one sample (HIGHRES_IMU + ATTITUDE_QUATERNION + "
          f"ACTUATOR_OUTPUT_STATUS): {bun:.1f} us (median)")
    print("\nstreaming, per sample (us)    step med   step p99   +att push  +mot push  all med  all p99  step/decode"
          "  all/input-decode")
    for name, r in stream.items():
        print(
            f"  {name:27s} {r['step_median_us']:9.2f} {r['step_p99_us']:10.2f} {r['push_attitude_median_us']:10.2f}"
            f" {r['push_motors_median_us']:10.2f} {r['per_sample_median_us']:8.2f} {r['per_sample_p99_us']:8.2f}"
            f" {r['step_median_us'] / dec:12.2f} {r['per_sample_median_us'] / bun:17.2f}"
        )
    print(f"\nbatch ({args.batch_samples} samples)          M samples/s (CPU)   (wall)   us/sample (CPU)")
    for name, r in batch.items():
        print(
            f"  {name:27s} {r['samples_per_s_cpu'] / 1e6:14.2f} {r['samples_per_s_wall'] / 1e6:10.2f}"
            f" {1e6 / r['samples_per_s_cpu']:14.3f}"
        )
    hyb = batch["hybrid"]["samples_per_s_cpu"]
    ok = hyb >= BATCH_FLOOR_HZ
    print(f"\nhybrid batch floor {BATCH_FLOOR_HZ / 1e6:.0f} M samples/s: {'met' if ok else 'MISSED'} ({hyb / 1e6:.2f})")
    results["hybrid_batch_floor_met"] = ok
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 1 if (args.check and not ok) else 0


if __name__ == "__main__":
    sys.exit(main())
