"""Same seed, same run: everything the simulator emits is a function of the scenario and the seed.

The kernel runs blocks of physics steps in one compiled call, with the IMU sample and the autopilot's
estimate computed at the block's end from pre-drawn noise; these tests compare two runs bit for bit —
the truth rows, every IMU sample, the contact episodes, the autopilot's last estimate — and check that
another seed changes them; and that a headless run, where the blocks between two autopilot events run
in one compiled call, gives the same bytes as stepping block by block (an IMU listener forces that).
(The shipped scenarios' outputs before and after the kernel was split and packed were compared the same
way, once, by hand: ``companion sim --scenario wall --truth DIR --seed 1``.)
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


def _run(sc: Scenario, listen: bool, duration_s: float) -> tuple[bytes, bytes, int]:
    sim = Simulator(sc)
    if listen:
        sim.imu_listeners.append(lambda s: None)  # someone at every IMU sample: block by block
    calls = 0
    real = integrator.run_blocks

    def counted(*args):  # type: ignore[no-untyped-def]
        nonlocal calls
        calls += len(args[4]) > 1  # block_steps: several blocks held together in this call
        return real(*args)

    integrator.run_blocks = counted
    try:
        sim.run(duration_s)
    finally:
        integrator.run_blocks = real
    assert sim.truth is not None
    est = sim.est
    return (sim.truth.data.tobytes(),
            b"".join(a.tobytes() for a in (est.pos_ned, est.vel_ned, est.q_ned_b, est.rates_b, sim.state)), calls)


@pytest.mark.parametrize("imu_hz", [1000.0, 250.0])
def test_blocks_held_together_run_as_block_by_block(imu_hz: float) -> None:
    # GIVEN a hover with a noisy IMU and estimate, then a flight into a wall (contact episodes)
    sc = scenario(duration_s=4.0, imu={"profile": "icm42688", "rate_hz": imu_hz},
                  reference={"waypoints": [{"t_s": 0.0, "pos_ned_m": [0.0, 0.0, -1.0]},
                                           {"t_s": 1.0, "pos_ned_m": [0.0, 0.0, -1.0]},
                                           {"t_s": 3.0, "pos_ned_m": [2.0, 0.0, -1.0]}]},
                  obstacles=[{"name": "wall", "type": "plane", "point_ned_m": [1.0, 0.0, 0.0],
                              "normal_ned": [-1.0, 0.0, 0.0], "material": "polycarbonate"}])
    # WHEN it runs headless (blocks between autopilot events in one call) and with an IMU listener
    headless = _run(sc, listen=False, duration_s=4.0)
    listened = _run(sc, listen=True, duration_s=4.0)
    # THEN the truth, the estimate and the whole kernel state are the same bytes
    assert headless[:2] == listened[:2]
    assert listened[2] == 0
    if imu_hz == 1000.0:  # at 1 kHz the samples between two position-loop ticks were run together
        assert headless[2] > 100
