"""The paper's Fig. 7: collision isolation against a plane at 0.25-2 m/s in three
configurations, many seeds, ideal and realistic IMUs.

Each run: the vehicle flies at the test speed along +x into a frictionless
polycarbonate plane (the paper's simulation has a single frictionless point
contact); the first collision event's plane is scored against the true plane:
``d = n^T (r_p - o)`` and ``angle = arccos(n^T n_p)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.core.estimation import EstimatorParams
from companion.core.pipeline import PipelineConfig
from companion.core.supervision.events import CollisionEvent
from companion.evaluate.harness import Harness
from sim.scenario import parse_scenario

CONFIGS: dict[str, tuple[float, float, float]] = {
    "straight": (-1.0, 0.0, 0.0),
    "45deg-horizontal": (-math.sqrt(0.5), -math.sqrt(0.5), 0.0),
    "45deg-vertical": (-math.sqrt(0.5), 0.0, -math.sqrt(0.5)),
}
SPEEDS_M_S = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)


@dataclass(frozen=True, slots=True)
class Fig7Run:
    config: str
    speed_m_s: float
    seed: int
    imu: str
    detected: bool
    surface_class: str
    normal_error_deg: float
    distance_error_m: float
    delay_s: float


def fig7_scenario(config: str, speed: float, seed: int, imu: str, imu_rate_hz: float,
                  material: str = "polycarbonate", friction: float | None = 0.0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    n = CONFIGS[config]
    y0, z0 = rng.uniform(-0.05, 0.05), -1.0 + rng.uniform(-0.05, 0.05)
    x0 = -0.3
    # the plane passes 0.5 m ahead of the front tip's path; the vehicle is already at speed
    p0 = (x0 + 0.27 + 0.5 + 0.05 * rng.uniform(), 0.0, -1.0)
    t_hit = 0.5 / speed
    t_end = t_hit + 2.0
    return {
        "name": f"fig7-{config}-{speed}", "duration_s": t_end + 0.5, "seed": seed,
        "initial": {"state": "hover", "pos_ned_m": [x0, y0, z0], "vel_ned_m_s": [speed, 0.0, 0.0]},
        "reference": {"waypoints": [
            {"t_s": 0.0, "pos_ned_m": [x0, y0, z0], "vel_ned_m_s": [speed, 0.0, 0.0]},
            {"t_s": t_end, "pos_ned_m": [x0 + speed * t_end, y0, z0], "vel_ned_m_s": [speed, 0.0, 0.0]},
        ]},
        "imu": {"profile": imu, "rate_hz": imu_rate_hz},
        "obstacles": [{"name": "plane", "type": "plane", "point_ned_m": list(p0), "normal_ned": list(n),
                       "material": material, "friction": friction}],
    }


def run_one(config: str, speed: float, seed: int, imu: str = "ideal", imu_rate_hz: float = 1000.0,
            material: str = "polycarbonate", friction: float | None = 0.0) -> Fig7Run:
    sc = parse_scenario(fig7_scenario(config, speed, seed, imu, imu_rate_hz, material, friction))
    h = Harness(sc, PipelineConfig(estimator_params=EstimatorParams(k_i_force_rad_s=3.0, k_i_torque_rad_s=12.0)))
    sim = h.sim
    found: list[CollisionEvent] = []
    h.output_listeners.append(lambda out: found.extend(e for e in out.events if isinstance(e, CollisionEvent)))
    n_max = round(sc.duration_s / sim.dt_s)
    done = 0
    while done < n_max and not found:
        done += h.step(n_max - done)
    sim.close_episodes(sim.t_s + 1.0)
    eps = [e for e in sim.episodes if e.obstacle == "plane"]
    if not found or not eps:
        return Fig7Run(config, speed, seed, imu, False, "none", math.nan, math.nan, math.nan)
    ev, ep = found[0], eps[0]
    n_true = np.array(ep.surface_normal_ned)
    ang = math.degrees(math.acos(max(-1.0, min(1.0, float(n_true @ np.array(ev.plane_normal_ned))))))
    d = float(n_true @ (np.array(ev.plane_point_ned) - np.array(ep.surface_point_ned)))
    return Fig7Run(config, speed, seed, imu, True, ev.surface_class.value, ang, d, ev.t_s - ep.t_start_s)


def sweep(imu: str, imu_rate_hz: float, seeds: int, speeds: tuple[float, ...] = SPEEDS_M_S,
          configs: tuple[str, ...] = tuple(CONFIGS)) -> list[Fig7Run]:
    return [run_one(c, v, s, imu, imu_rate_hz) for c in configs for v in speeds for s in range(seeds)]


def summarise(runs: list[Fig7Run]) -> list[dict[str, Any]]:
    rows = []
    keys = sorted({(r.imu, r.config, r.speed_m_s) for r in runs})
    for imu, cfg, v in keys:
        rs = [r for r in runs if (r.imu, r.config, r.speed_m_s) == (imu, cfg, v)]
        ok = [r for r in rs if r.detected]
        ang = np.array([r.normal_error_deg for r in ok])
        dist = np.array([abs(r.distance_error_m) for r in ok])
        rows.append({"imu": imu, "config": cfg, "speed_m_s": v, "runs": len(rs), "detected": len(ok),
                     "angle_mean_deg": float(ang.mean()) if ok else math.nan,
                     "angle_std_deg": float(ang.std()) if ok else math.nan,
                     "distance_mean_m": float(dist.mean()) if ok else math.nan,
                     "distance_std_m": float(dist.std()) if ok else math.nan})
    return rows
