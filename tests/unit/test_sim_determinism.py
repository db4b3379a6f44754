"""Same seed, same run: everything the simulator emits is a function of the scenario and the seed.

The kernel runs blocks of physics steps in one compiled call, with the IMU sample and the autopilot's
estimate computed at the block's end from pre-drawn noise; these tests compare two runs bit for bit —
the truth rows, every IMU sample, the contact episodes, the autopilot's last estimate — and check that
another seed changes them. (The shipped scenarios' outputs before and after the kernel was split and
packed were compared the same way, once, by hand: ``companion sim --scenario wall --truth DIR --seed 1``.)
"""

from __future__ import annotations

import hashlib

import pytest

from sim.scenario import load_scenario
from sim.simulator import SimImuSample, Simulator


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
