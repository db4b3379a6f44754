"""Scenarios built in code for sweeps: a long flight with many take-offs,
landings and manoeuvres in gusty wind (the false-alarm test)."""

from __future__ import annotations

from typing import Any

import numpy as np

from sim.scenario import Scenario, parse_scenario


def long_flight(seed: int = 1, cycles: int = 20, cycle_s: float = 31.0, wind_m_s: float = 3.0,
                gust_sigma_m_s: float = 1.0, imu: str = "icm42688", imu_rate_hz: float = 250.0) -> Scenario:
    """``cycles`` x (take off, manoeuvre, land): ``cycles * cycle_s`` seconds of flight in gusty wind.

    Each cycle: take off to 1-2 m, hover, fly three legs of 2-3 m at up to ~1.5 m/s with yaw changes,
    come back, land and disarm on the ground, wait.
    """
    rng = np.random.default_rng(seed)
    waypoints: list[dict[str, Any]] = []
    actions: list[dict[str, Any]] = []
    home = np.array([0.0, 0.0, 0.0])
    for c in range(cycles):
        t0 = 1.0 + c * cycle_s
        alt = float(rng.uniform(1.0, 2.0))
        hover = home + np.array([0.0, 0.0, -alt - 0.085])
        actions.append({"t_s": t0, "action": "takeoff", "altitude_m": alt})
        t = t0 + 4.0
        waypoints.append({"t_s": t, "pos_ned_m": hover.tolist(), "vel_ned_m_s": [0.0, 0.0, 0.0]})
        actions.append({"t_s": t, "action": "mission"})
        p = hover.copy()
        yaw = 0.0
        for _ in range(3):
            step = rng.uniform(-1.0, 1.0, 3) * np.array([3.0, 3.0, 0.4])
            p = p + step
            p[2] = min(p[2], -0.8)
            yaw += float(rng.uniform(-90, 90))
            t += float(max(2.0, np.linalg.norm(step) / 1.2))
            waypoints.append({"t_s": t, "pos_ned_m": p.tolist(), "vel_ned_m_s": [0.0, 0.0, 0.0], "yaw_deg": yaw})
        t += 3.0
        waypoints.append({"t_s": t, "pos_ned_m": hover.tolist(), "vel_ned_m_s": [0.0, 0.0, 0.0], "yaw_deg": yaw})
        actions.append({"t_s": t + 1.0, "action": "land"})
    d = {
        "name": f"long-flight-{cycles}x", "description": "take-offs, manoeuvres and landings in gusty wind",
        "duration_s": 1.0 + cycles * cycle_s, "seed": seed,
        "initial": {"state": "landed", "pos_ned_m": [0.0, 0.0, 0.0]},
        "reference": {"waypoints": waypoints, "actions": actions},
        "imu": {"profile": imu, "rate_hz": imu_rate_hz},
        "wind": {"mean_ned_m_s": [wind_m_s, 0.0, 0.0], "gust_model": "dryden", "gust_sigma_m_s": gust_sigma_m_s,
                 "gust_length_m": 50.0},
    }
    return parse_scenario(d)
