"""Headless runs: a scenario to truth files, faster than real time."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.scenario import Scenario
from sim.simulator import Simulator
from sim.truth import ContactEpisode, write_contacts


@dataclass(frozen=True, slots=True)
class RunSummary:
    scenario: str
    seed: int
    sim_time_s: float
    wall_time_s: float
    steps: int
    max_substeps: int
    episodes: list[ContactEpisode]
    final_pos_ned: tuple[float, float, float]
    final_vel_ned: tuple[float, float, float]
    armed: bool
    mode: str

    @property
    def real_time_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else float("inf")


def run_headless(scenario: Scenario, *, seed: int | None = None, truth_dir: Path | None = None,
                 duration_s: float | None = None) -> tuple[Simulator, RunSummary]:
    sim = Simulator(scenario, seed=seed)
    sim.step()  # compile the kernel outside the timing (cached on disk after the first run)
    t0 = time.perf_counter()
    sim.run((duration_s if duration_s is not None else scenario.duration_s) - sim.dt_s)
    wall = time.perf_counter() - t0
    summary = RunSummary(
        scenario=scenario.name,
        seed=sim.seed,
        sim_time_s=sim.t_s,
        wall_time_s=wall,
        steps=sim.step_index,
        max_substeps=sim.max_substeps_used,
        episodes=list(sim.episodes),
        final_pos_ned=tuple(float(x) for x in sim.pos_ned),  # type: ignore[arg-type]
        final_vel_ned=tuple(float(x) for x in sim.vel_ned),  # type: ignore[arg-type]
        armed=sim.autopilot.armed,
        mode=sim.autopilot.mode.value,
    )
    if truth_dir is not None:
        write_truth(sim, truth_dir)
    return sim, summary


def write_truth(sim: Simulator, truth_dir: Path) -> None:
    truth_dir.mkdir(parents=True, exist_ok=True)
    assert sim.truth is not None
    sim.truth.write_csv(truth_dir / "truth.csv")
    write_contacts(truth_dir / "contacts.jsonl", sim.episodes)
    meta = {
        "v": 1,
        "scenario": sim.scenario.name,
        "seed": sim.seed,
        "vehicle": sim.vehicle.name,
        "physics_rate_hz": 1.0 / sim.dt_s,
        "imu_rate_hz": sim.imu.rate_hz,
        "imu_profile": sim.imu.profile.name,
        "duration_s": round(sim.t_s, 9),
        "obstacles": sim.obstacle_names,
    }
    (truth_dir / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")


def load_truth_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open() as f:
        header = f.readline().strip().split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
