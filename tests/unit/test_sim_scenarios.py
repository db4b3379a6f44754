"""Shipped scenarios, truth output, sensors, validation and determinism."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.config.errors import ConfigError
from companion.config.paths import config_root
from companion.config.vehicle import load_vehicle, parse_vehicle
from sim.runner import load_truth_csv, run_headless, write_truth
from sim.scenario import load_scenario, parse_scenario
from sim.sensors import IMU_PROFILES
from sim.simulator import Simulator
from sim.truth import TRUTH_COLUMNS
from tests.simtools import scenario

SHIPPED = ["hover", "ground", "force-step", "force-step-noisy", "takeoff-land", "wall", "wall-noisy", "wall-foam",
           "push", "wind"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_load(name: str) -> None:
    sc = load_scenario(name)
    assert sc.name == name


def test_wall_first_contact_is_the_plane_at_one_metre_per_second(tmp_path: Path) -> None:
    # GIVEN the paper's Fig. 8 set-up WHEN the autopilot flies it alone
    sim, summary = run_headless(load_scenario("wall"), truth_dir=tmp_path, duration_s=4.0)
    walls = [e for e in summary.episodes if e.obstacle == "wall"]
    # THEN the first contact is with the plane, normal (-1, 0, 0), at 1 m/s within 10 %, on the front arm tip
    first = walls[0]
    np.testing.assert_allclose(first.surface_normal_ned, [-1.0, 0.0, 0.0], atol=1e-9)
    assert first.impact_speed_m_s == pytest.approx(1.0, rel=0.10)
    np.testing.assert_allclose(first.point_b, [0.27, 0.0, 0.0], atol=1e-9)
    assert first.surface_point_ned[0] == pytest.approx(1.0, abs=1e-9)
    # the contact of a rigid wall lasts about a millisecond with a kilonewton peak (Hertz contact, docs/THEORY.md)
    assert 0.3e-3 < first.t_end_s - first.t_start_s < 2e-3
    assert 500.0 < first.peak_force_n < 5000.0
    lines = (tmp_path / "contacts.jsonl").read_text().splitlines()
    rec = json.loads(lines[0])
    for key in ("obstacle", "t_start_s", "t_end_s", "point_b", "point_ned", "surface_point_ned",
                "surface_normal_ned", "impact_speed_m_s", "peak_force_n"):
        assert key in rec


def test_truth_csv_has_the_documented_columns(tmp_path: Path) -> None:
    sim, _ = run_headless(load_scenario("hover"), truth_dir=tmp_path, duration_s=0.5)
    header, data = load_truth_csv(tmp_path / "truth.csv")
    assert header[: len(TRUTH_COLUMNS)] == TRUTH_COLUMNS
    assert data.shape[0] == 500  # 1 kHz: the state after each physics step, t = 0.001 .. 0.5
    assert data[0, 0] == pytest.approx(0.001) and data[-1, 0] == pytest.approx(0.5)
    np.testing.assert_allclose(np.diff(data[:, 0]), 1e-3, atol=1e-9)
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["scenario"] == "hover" and meta["physics_rate_hz"] == 1000.0


def test_force_step_truth_is_the_applied_force() -> None:
    sim, _ = run_headless(load_scenario("force-step"), duration_s=16.0)
    tr = sim.truth
    t = tr.column("t_s")
    fx, fz, mz = tr.column("force_ext_ned_x"), tr.column("force_ext_ned_z"), tr.column("torque_ext_b_z")
    assert np.all(np.abs(fx[(t > 2.01) & (t < 5.99)] - 1.0) < 1e-9)
    assert np.all(np.abs(fz[(t > 8.01) & (t < 11.99)] - 1.0) < 1e-9)
    # yaw torque is applied in NED; in hover with a tiny yaw error the body z torque is the same
    assert np.all(np.abs(mz[(t > 14.01) & (t < 15.99)] - 0.02) < 1e-6)
    assert np.all(np.abs(fx[(t > 0.5) & (t < 1.99)]) < 1e-12)


@pytest.mark.parametrize("name", ["wall-noisy", "wind"])
def test_same_seed_gives_byte_identical_truth(tmp_path: Path, name: str) -> None:
    outs = []
    for i in range(2):
        sim = Simulator(load_scenario(name))
        sim.run(2.0)
        write_truth(sim, tmp_path / str(i))
        outs.append((tmp_path / str(i) / "truth.csv").read_bytes())
    assert outs[0] == outs[1]
    other = Simulator(load_scenario(name), seed=99)
    other.run(2.0)
    write_truth(other, tmp_path / "other")
    assert (tmp_path / "other" / "truth.csv").read_bytes() != outs[0]


def test_imu_noise_statistics_match_the_profile() -> None:
    # GIVEN a disarmed vehicle on the ground (no motion, no vibration), ICM-42688 profile at 1 kHz
    sc = scenario(initial={"state": "landed", "pos_ned_m": [0.0, 0.0, 0.0]},
                  imu={"profile": "icm42688", "rate_hz": 1000})
    sim = Simulator(sc)
    acc, gyr = [], []
    sim.imu_listeners.append(lambda s: (acc.append(s.accel_b), gyr.append(s.gyro_b)))
    sim.run(20.0)
    a = np.array(acc)
    g = np.array(gyr)
    p = IMU_PROFILES[sc.imu.profile]
    # THEN the per-sample sigma is density * sqrt(rate) within 10 % (first differences remove the slow bias)
    sa = np.std(np.diff(a, axis=0), axis=0) / math.sqrt(2)
    sg = np.std(np.diff(g, axis=0), axis=0) / math.sqrt(2)
    np.testing.assert_allclose(sa, p.accel_noise_density * math.sqrt(1000), rtol=0.10)
    np.testing.assert_allclose(sg, p.gyro_noise_density * math.sqrt(1000), rtol=0.10)
    # and the mean specific force is the ground's reaction: (0, 0, -g) plus the turn-on bias
    np.testing.assert_allclose(a.mean(axis=0), [0, 0, -9.80665], atol=4 * p.accel_turn_on_sigma)


def test_imu_turn_on_bias_spread_matches_the_profile() -> None:
    sc = scenario(initial={"state": "landed", "pos_ned_m": [0.0, 0.0, 0.0]}, imu={"profile": "icm42688"})
    p = IMU_PROFILES[sc.imu.profile]
    biases = np.array([Simulator(sc, seed=s, record_truth=False).imu.accel_bias for s in range(400)])
    assert np.std(biases) == pytest.approx(p.accel_turn_on_sigma, rel=0.10)


def test_imu_averages_a_one_millisecond_impact() -> None:
    # GIVEN a 250 Hz IMU and a ~1 ms rigid impact between two samples
    sc = load_scenario("wall-noisy")
    sim = Simulator(sc)
    samples = []
    sim.imu_listeners.append(samples.append)
    sim.run(3.6)
    first = next(e for e in sim.episodes if e.obstacle == "wall")
    assert first.t_end_s < 3.5
    # THEN the sample covering the impact carries its whole impulse: mean accel x dt = dv
    s = next(s for s in samples if s.t_s >= first.t_end_s)
    dv = -s.accel_b[0] * sim.imu.period_s
    assert dv == pytest.approx(first.impulse_n_s / sim.vehicle.mass_kg, rel=0.15)


def test_dryden_gusts_have_the_requested_spread() -> None:
    sc = scenario(wind={"mean_ned_m_s": [3.0, 0.0, 0.0], "gust_model": "dryden", "gust_sigma_m_s": 1.0,
                        "gust_length_m": 20.0})
    sim = Simulator(sc, record_truth=False)
    g = np.array([sim.wind.update() - sim.wind.mean_ned for _ in range(60000)])  # 600 s at 100 Hz
    np.testing.assert_allclose(np.std(g, axis=0), 1.0, rtol=0.15)
    np.testing.assert_allclose(np.mean(g, axis=0), 0.0, atol=0.15)


def test_takeoff_and_landing_with_the_right_ground_forces() -> None:
    sim, summary = run_headless(load_scenario("takeoff-land"))
    tr = sim.truth
    t = tr.column("t_s")
    fz = tr.column("force_ext_ned_z")
    z = tr.column("pos_ned_z")
    # on the ground before take-off the ground carries the weight; in flight there is no external force
    assert np.all(np.abs(fz[t < 0.9] + sim.vehicle.weight_n) < 1e-6)
    assert np.max(-z) == pytest.approx(1.0 + 0.085, abs=0.05)
    in_air = (t > 3.0) & (t < 6.5)
    assert np.all(np.abs(fz[in_air]) < 1e-9)
    # landed and disarmed at the end, at rest
    assert not summary.armed
    assert float(np.linalg.norm(summary.final_vel_ned)) < 1e-3
    assert abs(fz[-1] + sim.vehicle.weight_n) < 0.01


# ------------------------------------------------------------------ validation


def _base() -> dict:
    return {"name": "x", "duration_s": 1.0}


@pytest.mark.parametrize(
    ("patch", "key"),
    [
        ({"bogus": 1}, "bogus"),
        ({"imu": {"profile": "icm42688", "rate": 250}}, "imu.rate"),
        ({"imu": {"rate_hz": 5000}}, "imu.rate_hz"),
        ({"duration_s": -1}, "duration_s"),
        ({"obstacles": [{"name": "w", "type": "plane", "point_ned_m": [1, 0, 0], "normal_ned": [0, 0, 0]}]},
         "obstacles.0"),
        ({"obstacles": [{"name": "w", "type": "plane", "point_ned_m": [1, 0, 0], "normal_ned": [-1, 0, 0],
                         "material": "cheese"}]}, "obstacles.0.material"),
        ({"applied": [{"t_start_s": 2.0, "t_end_s": 1.0, "force_ned_n": [1, 0, 0]}]}, "applied.0"),
        ({"initial": {"pos_ned_m": [0, 0, float("nan")]}}, "initial.pos_ned_m"),
        ({"wind": {"gust_model": "karman"}}, "wind.gust_model"),
    ],
)
def test_bad_scenarios_name_the_key(patch: dict, key: str) -> None:
    d = _base()
    d.update(patch)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        parse_scenario(d, "s.toml")


def test_unknown_scenario_lists_the_known_ones() -> None:
    with pytest.raises(FileNotFoundError, match=r"known: .*wall"):
        load_scenario("no-such-scenario")


def _vehicle_dict() -> dict:
    import tomllib

    return tomllib.loads((config_root() / "vehicles" / "paper-quad.toml").read_text())


@pytest.mark.parametrize(
    ("mutate", "key"),
    [
        (lambda d: d.update(mass_kg=-1), "mass_kg"),
        (lambda d: d.update(extra_key=3), "extra_key"),
        (lambda d: d["rotor_coefficients"].update(k_f=0), "rotor_coefficients.k_f"),
        (lambda d: d["rotor_coefficients"].update(omega_max_rad_s=50), "rotor_coefficients"),
        (lambda d: d["rotors"][0].update(spin="sideways"), "rotors.0.spin"),
        (lambda d: d["hull"].update(vertices_b_m=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]), "hull.vertices_b_m"),
        (lambda d: d.update(rotors=d["rotors"][:2]), "rotors"),
        (lambda d: d["output"].update(pwm_min_us=2000, pwm_max_us=1000), "output"),
    ],
)
def test_bad_vehicle_files_name_the_key(mutate, key: str) -> None:  # type: ignore[no-untyped-def]
    d = _vehicle_dict()
    mutate(d)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        parse_vehicle(d, "v.toml")


def test_paper_vehicle_matches_the_paper() -> None:
    v = load_vehicle("paper-quad")
    assert v.mass_kg == 0.55
    np.testing.assert_allclose(np.diag(v.inertia_kg_m2), [3e-3, 3e-3, 4e-3])
    assert v.hull.n_faces == 8
    assert float(np.max(np.linalg.norm(v.contact_points_b[:, :2], axis=1))) == pytest.approx(0.27)
    # the output map: hover thrust in newtons equals the weight
    assert v.thrust_n_from_norm(v.hover_thrust_norm) == pytest.approx(v.weight_n, rel=1e-12)
    B = v.allocation_matrix()
    u = np.full(4, v.omega_hover_rad_s**2)
    np.testing.assert_allclose(B @ u, [0, 0, -v.weight_n, 0, 0, 0], atol=1e-12)


def test_cli_rejects_bad_input_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    from companion.cli import main

    assert main(["sim", "--scenario", "no-such"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("companion sim: unknown scenario")
