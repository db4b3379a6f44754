"""Pieces of the realistic timing and of the pytest plugin that need no process: the take-off
profile's sqrt controller, the truth read back and summarised, the URLs a client is given."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from sim.autopilot import TakeoffProfile
from sim.harness import SimOptions, SimProcess, SimTruth
from sim.pytest_plugin import SimVehicle
from sim.truth import TRUTH_COLUMNS

PROFILE = TakeoffProfile(speed_up_m_s=2.5, accel_m_s2=1.0, pos_gain_1_s=1.0, spool_s=1.26)


def test_climb_speed_is_continuous_monotonic_and_limited() -> None:
    # GIVEN ArduPilot's defaults (PSC_POSZ_P 1/s, WPNAV_ACCEL_Z 1 m/s^2, WPNAV_SPEED_UP 2.5 m/s)
    e = np.linspace(0.0, 10.0, 2001)
    v = np.array([PROFILE.climb_speed(float(x)) for x in e])
    # THEN linear (P) near the target, sqrt-shaped beyond a / k^2 = 1 m, capped at the climb rate
    assert PROFILE.climb_speed(0.0) == 0.0 and PROFILE.climb_speed(-1.0) == 0.0
    assert PROFILE.climb_speed(0.5) == pytest.approx(0.5)
    assert PROFILE.climb_speed(1.5) == pytest.approx(math.sqrt(2.0 * 1.0 * (1.5 - 0.5)))
    assert np.all(np.diff(v) >= -1e-12)
    assert np.max(np.abs(np.diff(v))) < 0.01  # no jump at the switch-over
    assert v.max() == pytest.approx(2.5)


def test_shaped_reference_reaches_the_target_in_about_the_real_time() -> None:
    # GIVEN the reference kinematics alone at the position controller's 100 Hz (no vehicle lag)
    dt, z, v, t = 0.01, 0.0, 0.0, 0.0
    while z < 1.4:
        v_want = PROFILE.climb_speed(1.5 - z)
        v = min(max(v_want, v - PROFILE.accel_m_s2 * dt), v + PROFILE.accel_m_s2 * dt)
        z += v * dt
        t += dt
    # THEN the reference alone needs ~3.5 s for 1.4 m: with the spool-up and the vehicle's lag the
    # whole take-off takes the ~5.4 s of a real ArduCopter (measured in test_sim_mavlink_fidelity.py)
    assert 3.0 < t + PROFILE.spool_s < 6.0
    assert 2.5 < t < 4.5


def write_truth(d: Path, n: int = 50) -> None:
    d.mkdir(parents=True)
    cols = [*TRUTH_COLUMNS, "rotor_0_rad_s"]
    data = np.zeros((n, len(cols)))
    data[:, 0] = np.arange(1, n + 1) * 1e-3
    data[:, cols.index("pos_ned_z")] = -np.linspace(0.08, 1.5, n)
    data[:, cols.index("q_w")] = 1.0
    data[n // 2, cols.index("force_ext_ned_x")] = 30.0
    np.savetxt(d / "truth.csv", data, delimiter=",", header=",".join(cols), comments="", fmt="%.9g")
    (d / "contacts.jsonl").write_text(json.dumps({"obstacle": "wall", "t_start_s": 0.02, "t_end_s": 0.03,
                                                  "peak_force_n": 30.0, "impact_speed_m_s": 1.0}) + "\n")
    (d / "meta.json").write_text(json.dumps({"scenario": "wall", "seed": 3}))


def test_truth_is_read_back_and_summarised(tmp_path: Path) -> None:
    write_truth(tmp_path / "truth")
    tr = SimTruth.load(tmp_path / "truth")
    assert tr.pos_ned.shape == (50, 3) and tr.q_ned_b.shape == (50, 4) and tr.force_ext_ned.shape == (50, 3)
    assert tr.max_altitude_m == pytest.approx(1.5)
    assert tr.at(0.0205) == 20
    s = tr.summary()
    assert "wall seed 3" in s and "max altitude 1.50 m" in s and "max 30.0 N" in s and "contacts: 1" in s
    assert "wall: t=0.020..0.030 s, peak 30.0 N" in s


def test_client_urls_follow_the_vehicles_link(tmp_path: Path) -> None:
    for bound, mavsdk, pymav in (("udpin:127.0.0.1:40123", "udpout://127.0.0.1:40123", "udpout:127.0.0.1:40123"),
                                 ("udpout:127.0.0.1:14540", "udpin://127.0.0.1:14540", "udpin:127.0.0.1:14540")):
        opts = SimOptions(mavlink=bound, sysid=3, truth_dir=tmp_path)
        p = SimProcess(tmp_path / "sim.log", options=opts)
        p.url = bound  # as read from the ready line
        v = SimVehicle(process=p, options=opts, workdir=tmp_path)
        assert (v.mavsdk_url, v.pymavlink_url, v.port, v.sysid) == (mavsdk, pymav, int(bound.rsplit(":", 1)[1]), 3)


def test_options_become_the_simulators_arguments(tmp_path: Path) -> None:
    a = SimOptions(autopilot="ardupilot", speed=4, sysid=2, realistic=True, seed=5, arm_warmup_s=10,
                   signing_key_file=tmp_path / "k", truth_dir=tmp_path / "t").args()
    s = " ".join(a)
    assert "--autopilot ardupilot" in s and "--speed 4" in s and "--sysid 2" in s and "--realistic" in s
    assert "--seed 5" in s and "--arm-warmup 10" in s and f"--signing-key {tmp_path / 'k'}" in s
    assert "--fast" in " ".join(SimOptions(realistic=False).args())
    assert "--realistic" not in " ".join(SimOptions().args()) and "--sysid" not in " ".join(SimOptions().args())
