"""Same seed, same run: everything the simulator emits is a function of the scenario and the seed.

The kernel runs blocks of physics steps in one compiled call, with the IMU sample and the autopilot's
estimate computed at the block's end from noise drawn ahead (``sim.kernel.noise``); these tests compare two
runs bit for bit — the truth rows, every IMU sample, the contact episodes, the autopilot's last estimate —
and check that another seed changes them; and that a headless run, where one compiled call runs on through
IMU samples and the autopilot's position-loop ticks (in the kernel), gives the same bytes as stepping
block by block with the autopilot in Python (an IMU listener forces that): in a mission, in HOLD, through a
take-off and a landing. (The shipped scenarios' outputs before and after each kernel change were also
compared by hash against the tree before it: ``companion sim --scenario NAME --truth DIR --seed N``.)
"""

from __future__ import annotations

import hashlib

import pytest

from sim.kernel import integrator
from sim.scenario import Scenario, load_scenario
from sim.simulator import SimImuSample, Simulator
from tests.simtools import scenario


def _fingerprint(name: str, seed: int, duration_s: float) -> dict[str, str]:
    sim = Simulator(load_scenario(name), seed=seed)
    imu = hashlib.sha256()

    def on_imu(s: SimImuSample) -> None:
        imu.update(repr(s.t_s).encode())
        imu.update(s.accel_b.tobytes())
        imu.update(s.gyro_b.tobytes())

    sim.imu_listeners.append(on_imu)
    sim.run(duration_s)
    assert sim.truth is not None
    est = sim.est
    return {
        "truth": hashlib.sha256(sim.truth.data.tobytes()).hexdigest(),
        "imu": imu.hexdigest(),
        "episodes": hashlib.sha256("".join(e.to_json() for e in sim.episodes).encode()).hexdigest(),
        "estimate": hashlib.sha256(b"".join(a.tobytes() for a in (est.pos_ned, est.vel_ned, est.q_ned_b,
                                                                     est.rates_b))).hexdigest(),
    }


@pytest.mark.parametrize(("name", "duration_s"), [("wall-noisy", 4.0), ("wall", 4.0)])
def test_two_runs_with_one_seed_are_identical(name: str, duration_s: float) -> None:
    # GIVEN a scenario with contacts (250 Hz noisy IMU: 4-step blocks; 1 kHz ideal IMU: 1-step blocks)
    first = _fingerprint(name, 5, duration_s)
    # WHEN it runs again with the same seed, THEN every output is the same bytes
    assert _fingerprint(name, 5, duration_s) == first
    # AND another seed gives another run (the noise reaches every output it feeds)
    other = _fingerprint(name, 6, duration_s)
    if name == "wall-noisy":
        assert all(other[k] != first[k] for k in ("truth", "imu", "estimate"))
    else:  # the ideal IMU and a noiseless estimate: the seed has nothing to draw
        assert other == first


def _run(sc: Scenario, listen: bool, duration_s: float) -> tuple[bytes, bytes, int, int]:
    """The truth, the estimate and the kernel state after ``duration_s``; compiled calls that ran several
    blocks, and the most steps one call ran."""
    sim = Simulator(sc)
    if listen:
        sim.imu_listeners.append(lambda s: None)  # someone at every IMU sample: block by block
    calls = 0
    longest = 0
    real = integrator.run

    def counted(*args):  # type: ignore[no-untyped-def]
        nonlocal calls, longest
        r = real(*args)
        calls += r[1] > 1  # several blocks run in this call
        longest = max(longest, r[0])
        return r

    integrator.run = counted
    try:
        sim.step()  # as run_headless does: later calls then start one step into an IMU sample
        sim.run(duration_s - sim.dt_s)
    finally:
        integrator.run = real
    assert sim.truth is not None
    est = sim.est
    ap = sim.autopilot
    return (sim.truth.data.tobytes(),
            b"".join(a.tobytes() for a in (est.pos_ned, est.vel_ned, est.q_ned_b, est.rates_b, sim.state, ap.r_d,
                                           ap.v_d, ap.a_d)) + repr((ap.yaw_d, ap.mode, ap.armed, ap.landed)).encode(),
            calls, longest)


def _wall_flight(imu_hz: float) -> Scenario:
    return scenario(duration_s=4.0, imu={"profile": "icm42688", "rate_hz": imu_hz},
                    reference={"waypoints": [{"t_s": 0.0, "pos_ned_m": [0.0, 0.0, -1.0]},
                                             {"t_s": 1.0, "pos_ned_m": [0.0, 0.0, -1.0]},
                                             {"t_s": 3.0, "pos_ned_m": [2.0, 0.0, -1.0]}]},
                    obstacles=[{"name": "wall", "type": "plane", "point_ned_m": [1.0, 0.0, 0.0],
                                "normal_ned": [-1.0, 0.0, 0.0], "material": "polycarbonate"}])


@pytest.mark.parametrize("imu_hz", [1000.0, 250.0])
def test_headless_calls_run_as_block_by_block(imu_hz: float) -> None:
    # GIVEN a hover in MISSION with a noisy IMU and estimate, then a flight into a wall (contact episodes)
    sc = _wall_flight(imu_hz)
    # WHEN it runs headless (the kernel runs the position loop's ticks between its blocks) and with an IMU
    # listener (one block per call, the autopilot in Python at every block)
    headless = _run(sc, listen=False, duration_s=4.0)
    listened = _run(sc, listen=True, duration_s=4.0)
    # THEN the truth, the estimate, the whole kernel state and the autopilot's reference are the same bytes
    assert headless[:2] == listened[:2]
    assert listened[2] == 0
    # AND headless calls ran through many position-loop ticks (4 steps apart at 250 Hz)
    assert headless[2] > 1
    assert headless[3] > 100


@pytest.mark.parametrize("name", ["takeoff-land", "wall-noisy", "wall-foam"])
def test_hold_take_off_and_landing_run_as_block_by_block(name: str) -> None:
    # GIVEN a take-off, HOLD near the ground and a landing (the land detector counts), or a mission into a
    # wall with a noisy 250 Hz IMU (calls of up to 2000 steps that must not cut an IMU sample's block short)
    sc = load_scenario(name)
    # WHEN it runs headless and block by block, THEN the outputs are the same bytes
    headless = _run(sc, listen=False, duration_s=min(sc.duration_s, 9.0))
    listened = _run(sc, listen=True, duration_s=min(sc.duration_s, 9.0))
    assert headless[:2] == listened[:2]
    assert headless[3] > 100  # the hovers ran in long calls
