"""Streams on the simulator's clock: requested rates are met (measured from the tlog's
HIGHRES_IMU time_usec) at --speed 1 and 4, the IMU values on the wire are the sensor
model's output, and the tlog is readable by pymavlink and mavlogdump.py."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest

from sim.scenario import load_scenario
from sim.simulator import SimImuSample, Simulator
from tests.integration.sim_mavlink_support import MavClient, SimProcess, mav, url_port

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

SEED = 7
IMU_HZ = 250.0


async def record(tmp_path: Path, speed: float, duration_s: float) -> tuple[Path, float]:
    """Run the ground scenario, ask for HIGHRES_IMU at 250 Hz, return (tlog, wall seconds of the run)."""
    tlog = tmp_path / f"speed{speed:g}.tlog"
    sim = SimProcess(tmp_path / f"sim{speed:g}.log", mavlink="udpin:127.0.0.1:0", speed=speed,
                     extra=["--duration", str(duration_s), "--tlog", str(tlog), "--seed", str(SEED)])
    async with sim:
        assert sim.url is not None and sim.t_ready_wall is not None
        client = await MavClient().connect(url_port(sim.url))
        try:
            # no need to wait for a heartbeat: the first datagram makes us a peer, the ACK answers
            client.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            assert await client.set_rate(mav.MAVLINK_MSG_ID_HIGHRES_IMU, IMU_HZ) == mav.MAV_RESULT_ACCEPTED
            code = await sim.wait(timeout_s=duration_s / speed + 30.0)
            wall = time.monotonic() - sim.t_ready_wall
        finally:
            client.close()
    assert code == 0, sim.log_tail()
    return tlog, wall


def read_tlog(path: Path) -> list[tuple[float, object]]:
    m = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        msg = m.recv_match()
        if msg is None:
            break
        out.append((msg._timestamp, msg))
    return out


def imu_rate_hz(msgs: list[tuple[float, object]]) -> tuple[float, list[object]]:
    imu = [m for _, m in msgs if m.get_type() == "HIGHRES_IMU"]
    t = np.array([m.time_usec for m in imu], dtype=float) * 1e-6
    # skip the first 0.5 s after the request took effect (the request lands between two samples)
    steady = t[t > t[0] + 0.5]
    rate = (len(steady) - 1) / (steady[-1] - steady[0])
    return rate, imu


def model_imu(duration_s: float) -> dict[int, SimImuSample]:
    """The sensor model's output for the same scenario and seed, in process."""
    sim = Simulator(load_scenario("ground"), seed=SEED, record_truth=False)
    out: dict[int, SimImuSample] = {}
    sim.imu_listeners.append(lambda s: out.__setitem__(round(s.t_s * 1e6), s))
    for _ in range(round(duration_s / sim.dt_s)):
        sim.step()
    return out


@pytest.mark.parametrize(("speed", "duration_s"), [(1.0, 4.0), (4.0, 12.0)])
def test_highres_imu_rate_and_values(speed: float, duration_s: float, tmp_path: Path) -> None:
    # GIVEN the simulator at this speed, HIGHRES_IMU requested at 250 Hz
    tlog, wall = asyncio.run(record(tmp_path, speed, duration_s))
    msgs = read_tlog(tlog)

    # THEN the rate on the simulator's clock is within 5 % of the request
    rate, imu = imu_rate_hz(msgs)
    assert rate == pytest.approx(IMU_HZ, rel=0.05)
    # and the run was paced, never faster than --speed (upper bound loose: a shared, loaded machine)
    assert 0.95 * duration_s / speed <= wall <= 2.0 * duration_s / speed + 2.0
    # PX4's default ATTITUDE stream (100 Hz) is on the same clock
    att = np.array([m.time_boot_ms for _, m in msgs if m.get_type() == "ATTITUDE"], dtype=float) * 1e-3
    assert (len(att) - 1) / (att[-1] - att[0]) == pytest.approx(100.0, rel=0.05)
    # the tlog's own timestamps follow the simulator's clock too
    ts = np.array([t for t, m in msgs if m.get_type() == "HIGHRES_IMU"])
    tu = np.array([m.time_usec for m in imu], dtype=float) * 1e-6
    np.testing.assert_allclose(np.diff(ts), np.diff(tu), atol=2e-6)
    # what we received is in the log as well (our COMMAND_LONG from system 255)
    assert any(m.get_type() == "COMMAND_LONG" and m.get_srcSystem() == 255 for _, m in msgs)

    # AND the values on the wire are the sensor model's output (float32 on the wire)
    model = model_imu(duration_s)
    assert len(imu) > IMU_HZ * 1.0  # at least a second of samples (start-up on a loaded machine aside)
    # PX4 sends the mean of the IMU samples since its previous HIGHRES_IMU: the messages of the default
    # 50 Hz stream and the first one after the request span several samples; every later one is one sample
    one_sample_us = round(1e6 / IMU_HZ)
    single = [m for prev, m in pairwise(imu) if m.time_usec - prev.time_usec == one_sample_us]
    assert len(single) >= len(imu) - 3
    for m in single:
        s = model[m.time_usec]
        wire = np.array([m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro], dtype=np.float32)
        ref = np.concatenate([s.accel_b, s.gyro_b]).astype(np.float32)
        np.testing.assert_array_equal(wire, ref)

    if speed == 4.0:
        # AND mavlogdump.py reads the log
        tool = Path(sys.executable).parent / "mavlogdump.py"
        out = subprocess.run([sys.executable, str(tool), "--types", "HEARTBEAT,COMMAND_ACK", str(tlog)],
                             capture_output=True, text=True, timeout=60, env=dict(os.environ, MAVLINK20="1"))
        assert out.returncode == 0, out.stderr
        assert "HEARTBEAT" in out.stdout and "COMMAND_ACK" in out.stdout
