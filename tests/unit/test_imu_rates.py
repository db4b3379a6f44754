"""The IMU stream study's driver and its key facts (docs/IMU_RATES.md), on a small fast case."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.evaluate.fig7 import fig7_scenario
from companion.evaluate.imu_rates import (
    K_FORCE,
    SENSOR_RATE_HZ,
    RateHarness,
    StreamKind,
    combos,
    run_estimation,
    run_impact,
)
from sim.scenario import parse_scenario

SEEDS = range(6)


@pytest.mark.parametrize(("rate", "kind", "window"), [(250.0, "mean", 4), (250.0, "decimated", 1),
                                                       (50.0, "window", 5), (1000.0, "decimated", 1)])
def test_stream_is_formed_from_the_1khz_samples(rate: float, kind: str, window: int) -> None:
    sc = parse_scenario(fig7_scenario("straight", 1.0, 0, "icm42688", SENSOR_RATE_HZ))
    h = RateHarness(sc, stream_hz=rate, kind=kind)
    assert h.sim.imu.rate_hz == SENSOR_RATE_HZ and h.window == window
    sensor: list[tuple[float, np.ndarray]] = []
    h.sim.imu_listeners.append(lambda s: sensor.append((s.t_s, np.concatenate([s.accel_b, s.gyro_b]))))
    fed = []
    step = h.pipeline.step
    h.pipeline.step = lambda imu: (fed.append(imu), step(imu))[1]  # type: ignore[method-assign]
    h.run(0.2)
    k = round(SENSOR_RATE_HZ / rate)
    assert len(fed) == len(sensor) // k == h.messages
    for j, imu in enumerate(fed):
        block = sensor[j * k:(j + 1) * k]
        assert imu.t_s == pytest.approx(block[-1][0], abs=1e-12)
        want = np.mean([v for _, v in block[k - window:]], axis=0)
        assert np.allclose([*imu.accel_b, *imu.gyro_b], want, rtol=0, atol=1e-9)


def test_combos_run_each_stream_once() -> None:
    cs = combos()
    assert (1000.0, "mean") in cs and (1000.0, "decimated") not in cs
    assert (250.0, "window") not in cs and (100.0, "window") in cs and len(cs) == len(set(cs))


def test_interval_mean_catches_every_impact_decimated_loses_them() -> None:
    mean = [run_impact("icm42688", 250.0, StreamKind.MEAN.value, 1.0, s) for s in SEEDS]
    dec = [run_impact("icm42688", 250.0, StreamKind.DECIMATED.value, 1.0, s) for s in SEEDS]
    # the interval mean: every 1 m/s impact, right normal, impulse and contact point
    for r in mean:
        assert r.detected, r
        assert r.normal_error_deg < 2.0
        assert 0.9 < r.impulse_ratio < 1.1
        assert r.contact_point_error_m < 0.02
        assert r.delay_s <= 1.0 / 250.0 + r.pulse_s + 1e-6
    # decimated: a ~1 ms pulse is seen by one sample in four or not at all -- missed impacts, and the impulse
    # of a seen one off by up to 4x
    assert all(0.5e-3 < r.pulse_s < 1.5e-3 for r in dec)
    missed = sum(not r.detected for r in dec)
    wrong = sum(r.detected and not 0.8 < r.impulse_ratio < 1.25 for r in dec)
    assert missed >= 1
    assert missed + wrong >= len(dec) // 2
    assert max(r.impulse_ratio for r in dec if r.detected) > 1.25
    # and the line of action moves with the impulse's error
    assert min(r.contact_point_error_m for r in dec if r.detected) > max(r.contact_point_error_m for r in mean)
    # no false alarms either way, and the autopilot's velocity still carries the impulse
    assert all(r.extra_events == 0 for r in mean + dec)
    assert all(0.9 < r.velocity_impulse_ratio < 1.12 for r in mean + dec)


@pytest.mark.parametrize("kind", ["mean", "decimated"])
def test_estimation_at_50hz_keeps_its_time_constant(kind: str) -> None:
    r = run_estimation("force-step", 50.0, kind, duration_s=7.0)  # the 1 N x step (2-6 s) only
    assert r.rate_hz == 50.0
    assert math.isfinite(r.tau_fx_s)
    assert abs(r.tau_fx_s * K_FORCE - 1.0) < 0.05
    assert r.steady_fx_err < 0.005
    assert r.hover_force_rms_n < 0.005
    assert r.collision_events == 0
