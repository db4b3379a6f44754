"""A .tlog recorded by ``companion sim --mavlink ... --tlog`` (the simulator as a PX4-like autopilot on a
loopback UDP port, default stream rates: HIGHRES_IMU at 50 Hz) replays and finds the wall."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.core.supervision.events import CollisionEvent
from companion.replay.driver import ReplayOptions, replay_log

pytestmark = pytest.mark.integration


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_sim_mavlink_tlog_replays_and_detects_the_wall(tmp_path: Path) -> None:
    # GIVEN the wall scenario served over MAVLink (nobody listening on the loopback port) and recorded
    tlog = tmp_path / "wall.tlog"
    cmd = [sys.executable, "-m", "companion.cli", "sim", "--scenario", "wall", "--mavlink",
           f"udpout:127.0.0.1:{_free_udp_port()}", "--tlog", str(tlog), "--duration", "4.5", "--speed", "5"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    # WHEN it is replayed with the scenario's vehicle
    res = replay_log(tlog, ReplayOptions(vehicle="paper-quad"))
    assert res.ok, res.reason
    assert res.summary["samples"]["imu_rate_hz"] == pytest.approx(50.0, rel=0.05)
    coll = [e for e in res.events if isinstance(e, CollisionEvent)]
    # THEN the first impact (3.246 s in the simulator's own run, here within one 20 ms IMU period) is on the
    # front arm tip (0.27, 0, 0) against a wall facing -x
    assert coll, res.summary["event_counts"]
    c = coll[0]
    assert abs(c.t_s - 3.246) <= 0.02 + 1e-6
    np.testing.assert_allclose(c.contact_point_b, (0.27, 0.0, 0.0), atol=0.02)
    assert c.plane_normal_ned[0] < -0.95
    assert 0.7 < c.approach_speed_m_s < 1.3
