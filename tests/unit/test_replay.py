"""Log replay (companion/replay): real autopilot logs from tests/data/logs and a .tlog made from the
simulator's own MAVLink messages."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.core.supervision.events import CollisionEvent, EventType
from companion.replay.driver import ReplayOptions, replay_log
from companion.replay.outputs import write_outputs
from tests.replay_support import write_sim_tlog

DATA = Path(__file__).resolve().parents[1] / "data" / "logs"
REAL_LOGS = sorted(p for p in DATA.iterdir() if p.suffix.lower() in (".ulg", ".bin"))

# PX4's land detector vs the replay's supervisor (docs/REPLAY.md, "Take-off and landing"):
# PX4 clears `landed` when the take-off starts (spool-up and the MPC_TKO_RAMP_T = 3 s thrust ramp), while
# the replay's take-off is the moment the ground stops carrying the weight, so it comes later, by up to the
# ramp time. PX4 sets `landed` after its detector's hysteresis (LNDMC_TRIG_TIME = 1 s per stage: ground
# contact, maybe landed, landed), while the replay's landing time is the touchdown, so it comes earlier.
TAKEOFF_AFTER_PX4_MAX_S = 3.0
LANDING_BEFORE_PX4_MAX_S = 3.0


@pytest.fixture(scope="module")
def replays() -> dict[str, object]:
    return {p.name: replay_log(p) for p in REAL_LOGS}


def test_test_data_present() -> None:
    assert {p.name for p in REAL_LOGS} >= {"sample_px4_events.ulg", "sample_log_small.ulg", "test.BIN"}


@pytest.mark.parametrize("name", [p.name for p in REAL_LOGS])
def test_every_real_log_opens_and_replays(replays: dict, name: str, tmp_path: Path) -> None:
    # GIVEN a log written by a real autopilot WHEN it is replayed THEN it is read, and either gives
    # estimates or says in one line why nothing was usable; outputs are written either way
    res = replays[name]
    assert res.summary["messages_read"] > 0
    paths = write_outputs(res, tmp_path)
    assert all(p.exists() for p in paths)
    summary = json.loads((tmp_path / "summary.json").read_text())
    if name == "test.BIN":  # an ArduPlane: no motors, nothing to estimate, and it says so
        assert not res.ok
        assert "not a multirotor" in res.reason
        assert summary["imu_semantics"] == "filtered"
    else:
        assert res.ok, res.reason
        assert summary["samples"]["valid_estimates"] > 0.5 * summary["samples"]["imu"]
        assert summary["imu_semantics"] == "interval_mean"


@pytest.mark.parametrize("name", [p.name for p in REAL_LOGS if p.name != "test.BIN"])
def test_normal_flights_show_no_collision_and_no_standing_contact(replays: dict, name: str) -> None:
    res = replays[name]
    types = {e.type for e in res.events}
    assert EventType.COLLISION not in types
    assert EventType.CONTACT_START not in types
    assert res.summary["collisions"] == []


def test_takeoff_and_landing_against_px4_land_detector(replays: dict) -> None:
    s = replays["sample_px4_events.ulg"].summary
    px4 = s["autopilot_land_detector"]
    assert len(px4["takeoffs_s"]) == 1 and len(px4["landings_s"]) == 1
    assert len(s["takeoffs"]) == 1 and len(s["landings"]) == 1
    d_to = s["takeoffs"][0]["t_s"] - px4["takeoffs_s"][0]
    d_la = px4["landings_s"][0] - s["landings"][0]["t_s"]
    assert 0.0 <= d_to <= TAKEOFF_AFTER_PX4_MAX_S, d_to
    assert 0.0 <= d_la <= LANDING_BEFORE_PX4_MAX_S, d_la
    assert s["landings"][0]["consistent"]


def test_ground_run_up_is_no_takeoff(replays: dict) -> None:
    # GIVEN a VTOL armed on the ground whose motors run up (PX4's land detector says "in air" for 1.1 s while
    # the accelerometer never leaves -9.62 m/s^2) THEN the replay reports no take-off
    res = replays["sample_log_small.ulg"]
    s = res.summary
    assert len(s["autopilot_land_detector"]["takeoffs_s"]) == 1
    assert s["takeoffs"] == [] and s["landings"] == []


def test_thrust_scale_calibrated_from_hover(replays: dict) -> None:
    c = replays["sample_px4_events.ulg"].summary["calibration"]
    assert c["method"].startswith("hover windows")
    assert abs(c["calibrated_thrust_scale"] / c["prior_thrust_scale"] - 1.0) < 0.01  # PX4 SITL: its estimate fits
    assert c["hover_windows"] >= 1
    assert 0.8 < c["thrust_scale"] < 1.3
    assert c["landed_windows"] >= 1


@pytest.mark.parametrize("which", ["ulog", "tlog"])
def test_two_replays_are_byte_identical(tmp_path: Path, which: str, request: pytest.FixtureRequest) -> None:
    log = DATA / "sample_px4_events.ulg" if which == "ulog" else request.getfixturevalue("sim_tlog")
    for k in (1, 2):
        write_outputs(replay_log(log), tmp_path / str(k), plot=(which == "ulog"))
    for f in ("events.jsonl", "wrench.csv", "summary.json") + (("replay.png",) if which == "ulog" else ()):
        assert (tmp_path / "1" / f).read_bytes() == (tmp_path / "2" / f).read_bytes(), f


@pytest.mark.parametrize("content", [b"", b"this is not a log at all\n" * 10, b"ULog\x01\x12\x35\x01" + b"\x00" * 7])
def test_bad_input_gives_a_reason(tmp_path: Path, content: bytes) -> None:
    p = tmp_path / "bad.ulg"
    p.write_bytes(content)
    res = replay_log(p)
    assert not res.ok and res.reason
    assert "\n" not in res.reason


def test_truncated_ulog_replays_what_is_left(tmp_path: Path) -> None:
    data = (DATA / "sample_px4_events.ulg").read_bytes()
    p = tmp_path / "cut.ulg"
    p.write_bytes(data[: len(data) * 2 // 3])
    res = replay_log(p)
    assert res.ok, res.reason
    assert res.summary["samples"]["imu"] > 3000


def test_directory_with_workers_and_exit_status(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    for name in ("sample_log_small.ulg", "test.BIN"):
        (logs / name).write_bytes((DATA / name).read_bytes())
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "companion.cli", "replay", str(logs), "--out", str(out), "--workers", "2"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (out / "sample_log_small.ulg" / "summary.json").exists()
    assert (out / "test.BIN" / "summary.json").exists()
    # nothing usable: non-zero, one line
    r = subprocess.run([*cmd[:3], "replay", str(logs / "test.BIN"), "--out", str(out)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 1
    assert r.stderr.strip().splitlines()[-1].startswith("companion replay: nothing usable")


# --------------------------------------------------------------------------- a simulator .tlog
@pytest.fixture(scope="module")
def sim_tlog(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("tlog") / "wall.tlog"
    write_sim_tlog(p, 4.5)
    return p


def test_simulator_tlog_replays_to_the_in_process_events(sim_tlog: Path, tmp_path: Path) -> None:
    # GIVEN the wall scenario recorded as a .tlog WHEN replayed with the scenario's vehicle
    res = replay_log(sim_tlog, ReplayOptions(vehicle="paper-quad"))
    assert res.ok, res.reason
    assert res.summary["format"] == "tlog"
    coll = [e for e in res.events if isinstance(e, CollisionEvent)]
    # THEN the wall is hit on the front arm tip (0.27, 0, 0), against a plane whose normal is -x
    assert len(coll) >= 1
    c = coll[0]
    np.testing.assert_allclose(c.contact_point_b, (0.27, 0.0, 0.0), atol=0.01)
    np.testing.assert_allclose(c.plane_normal_ned, (-1.0, 0.0, 0.0), atol=0.05)
    assert 0.5 < c.approach_speed_m_s < 1.5
    # AND the events are those of the same run with the pipeline in the simulator's process
    # (companion evaluate's harness): same types in order, times within one IMU period, points within 1 cm
    from companion.evaluate.harness import Harness
    from sim.scenario import load_scenario

    live = Harness(load_scenario("wall"), seed=1).run(4.5).events
    assert [e.type for e in res.events] == [e.type for e in live]
    imu_period_s = 1e-3
    for a, b in zip(res.events, live):
        assert abs(a.t_s - b.t_s) <= imu_period_s + 1e-9
        if isinstance(a, CollisionEvent):
            np.testing.assert_allclose(a.contact_point_b, b.contact_point_b, atol=0.01)
    write_outputs(res, tmp_path)
    ev = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert [e["type"] for e in ev].count("collision") == len(coll)
    assert all(e["v"] == 1 for e in ev)


def test_simulator_tlog_with_the_default_vehicle(sim_tlog: Path) -> None:
    # GIVEN the same .tlog and no vehicle file (a .tlog carries no hover-thrust parameter)
    res = replay_log(sim_tlog)
    assert res.ok, res.reason
    c = res.summary["calibration"]
    # THEN the thrust scale comes from the log's in-air hover (the paper quad hovers at ~22 % output, the
    # default vehicle at ~52 %: a scale of ~2.3)
    assert c["hover_windows"] >= 1 and 1.8 < c["thrust_scale"] < 2.8, c
    # AND the wall impacts are found at the same times as with the right vehicle
    ref = [e.t_s for e in replay_log(sim_tlog, ReplayOptions(vehicle="paper-quad")).events
           if isinstance(e, CollisionEvent)]
    got = [e for e in res.events if isinstance(e, CollisionEvent)]
    assert len(got) == len(ref)
    np.testing.assert_allclose([e.t_s for e in got], ref, atol=1e-3)
    assert got[0].plane_normal_ned[0] < -0.9


def test_missing_streams_and_gaps(tmp_path: Path) -> None:
    from dataclasses import replace as dc_replace

    from companion.replay.driver import replay_data
    from companion.replay.logdata import Stream
    from companion.replay.ulog import read_ulog

    log = DATA / "sample_px4_events.ulg"
    full = read_ulog(log)
    # no motor outputs: nothing to estimate, one line says so
    res = replay_data(log, dc_replace(full, motors=None, skipped=[]), ReplayOptions())
    assert not res.ok and "no motor outputs" in res.reason
    res = replay_data(log, dc_replace(full, attitude=None, skipped=[]), ReplayOptions())
    assert not res.ok and "attitude" in res.reason
    # no position: replays (no drag term, no plane points), same take-off and landing
    res = replay_data(log, dc_replace(full, position=None, skipped=[]), ReplayOptions())
    assert res.ok and len(res.summary["takeoffs"]) == 1 and len(res.summary["landings"]) == 1
    # a 2 s hole in the IMU during the hover: the estimator restarts after it and says so
    imu = full.imu
    t_rel = imu.t_s - imu.t_s[0]
    keep = (t_rel < 21.0) | (t_rel > 23.0)
    res = replay_data(log, dc_replace(full, imu=Stream(imu.t_s[keep], imu.values[keep]), skipped=[]),
                      ReplayOptions())
    assert res.ok
    assert res.summary["samples"]["rejected_steps"].get("gap", 0) >= 1
    assert any("gap" in s for s in res.summary["skipped"])
    assert res.summary["collisions"] == []


def test_corrupted_ulog_replays(tmp_path: Path) -> None:
    data = bytearray((DATA / "sample_px4_events.ulg").read_bytes())
    rng = np.random.default_rng(7)
    for i in rng.integers(len(data) // 2, len(data) - 1, size=40):  # 40 random bytes in the second half
        data[int(i)] = int(rng.integers(0, 256))
    p = tmp_path / "corrupt.ulg"
    p.write_bytes(bytes(data))
    res = replay_log(p)
    assert res.ok, res.reason
    assert res.summary["samples"]["imu"] > 3000


def test_garbage_tlog_and_truncated_bin(tmp_path: Path, sim_tlog: Path) -> None:
    raw = sim_tlog.read_bytes()
    p = tmp_path / "cut.tlog"
    p.write_bytes(raw[: len(raw) // 2] + bytes(range(256)) * 4 + raw[len(raw) // 2 : -7])
    res = replay_log(p, ReplayOptions(vehicle="paper-quad"))
    assert res.ok, res.reason
    b = tmp_path / "cut.BIN"
    b.write_bytes((DATA / "test.BIN").read_bytes()[:20000])
    res = replay_log(b)
    assert not res.ok and res.summary["messages_read"] > 0


def test_ardupilot_motor_mapping_follows_the_thrust_curve() -> None:
    from companion.replay.dataflash import _motors
    from companion.replay.logdata import ImuSemantics, LogData, LogFormat

    # GIVEN ArduCopter parameters (motors on SERVO1..4, PWM 1000..2000, spin 0.15..0.95, expo 0.65)
    params = {f"SERVO{i}_FUNCTION": 32.0 + i for i in range(1, 5)}
    params.update(MOT_PWM_MIN=1000.0, MOT_PWM_MAX=2000.0, MOT_SPIN_ARM=0.1, MOT_SPIN_MIN=0.15, MOT_SPIN_MAX=0.95,
                  MOT_THST_EXPO=0.65, MOT_THST_HOVER=0.35)
    data = LogData("x.bin", LogFormat.DATAFLASH, "ardupilot", ImuSemantics.FILTERED, params=params)
    rows = [(1_000_000 * k, *([pwm] * 4), *([0.0] * 12)) for k, pwm in enumerate((1000.0, 1100.0, 1150.0, 1550.0,
                                                                                  1950.0))]
    _motors(rows, params, "ArduCopter", data)
    u = data.motors.values[:, 0]
    # THEN disarmed is stopped, armed idle spins (tiny positive), and the rest is the position in the spin range
    assert u[0] == 0.0
    assert 0.0 < u[1] < 1e-3 and 0.0 < u[2] < 1e-3
    np.testing.assert_allclose(u[3:], [(0.55 - 0.15) / 0.8, 1.0], atol=1e-9)
    assert data.thrust_model_factor == pytest.approx(0.65)
    assert data.hover_thrust_norm == pytest.approx(0.35)
    assert data.n_motors == 4


def test_inputs_are_resampled_onto_the_imu_clock() -> None:
    from companion.replay.logdata import ImuSemantics, LogData, LogFormat, Stream
    from companion.replay.streams import align, lowpass2

    t_imu = np.arange(0.0, 1.0, 0.004)
    data = LogData("x.ulg", LogFormat.ULOG, "px4", ImuSemantics.INTERVAL_MEAN,
                   imu=Stream(t_imu, np.zeros((t_imu.size, 6))),
                   attitude=Stream(np.array([0.0, 0.5]), np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 1.0]])))
    motors = Stream(np.array([0.0, 0.1, 0.2]), np.array([[0.0], [1.0], [1.0]]))  # a 10 Hz ramp
    al = align(data, motors)
    # the motor value held over [t_i, t_i+1) is the ramp's value at the interval's middle
    i = 10
    assert al.u_ok[i]
    assert al.u[i, 0] == pytest.approx((t_imu[i] + 0.002) / 0.1)
    # the attitude is interpolated between its samples (yaw 0 -> 180 deg: 90 deg at t = 0.25), held 0.1 s after
    q = al.q[np.searchsorted(t_imu, 0.25)]
    np.testing.assert_allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], atol=0.01)
    assert al.q_ok[t_imu <= 0.6].all() and not al.q_ok[t_imu > 0.61].any()
    assert not al.u_ok[t_imu > 0.31].any()
    # the filtered-IMU low-pass: unity gain, 2nd order (-3 dB at the corner)
    x = np.ones((500, 1))
    np.testing.assert_allclose(lowpass2(x, np.ones(500, bool), 20.0, 400.0), x, atol=1e-9)


def test_config_file_is_the_daemons(tmp_path: Path) -> None:
    from companion.config.errors import ConfigError
    from companion.replay.config import load_replay_config

    # GIVEN the daemon's configuration format: only the keys it sets replace the replay's choices
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text('[vehicle]\nname = "hexa-x"\n[estimator]\nthrust_scale = 1.25\nk_force_rad_s = 5.0\n'
                        "[supervisor]\nf_c_n = 2.5\n[control]\nreaction = \"stop\"\n")
    cfg = load_replay_config(cfg_path)
    res = replay_log(DATA / "sample_px4_events.ulg", ReplayOptions(config=cfg))
    s = res.summary
    # the hexa needs 6 motor outputs, the log has 4: said in one line
    assert not res.ok and "6-rotor" in res.reason
    cfg_path.write_text("[estimator]\nthrust_scale = 1.25\nk_force_rad_s = 5.0\n[supervisor]\nf_c_n = 2.5\n")
    res = replay_log(DATA / "sample_px4_events.ulg", ReplayOptions(config=load_replay_config(cfg_path)))
    s = res.summary
    assert res.ok
    assert s["vehicle"]["default"] is True  # no vehicle in the file: the replay's default
    assert s["settings"]["thrust_scale"] == 1.25 and s["calibration"]["method"].startswith("fixed by")
    assert s["settings"]["k_force_rad_s"] == 5.0
    assert s["settings"]["f_c_n"] == [2.5, 2.5, 2.5]
    assert s["settings"]["f_contact_n"] == pytest.approx(0.07 * 1.5 * 9.80665, rel=1e-3)  # not set: scaled
    cfg_path.write_text("[supervisor]\nf_c = 2.5\n")
    with pytest.raises(ConfigError, match=r"supervisor\.f_c"):
        load_replay_config(cfg_path)
