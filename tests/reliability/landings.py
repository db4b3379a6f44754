"""Take-offs and landings flown with the reflexes armed (the companion in monitor mode with a stop reaction,
the same Driver as the daemon's, ``companion.evaluate.closed_loop.ClosedLoop``): the flights of the sweep
and what each one reports.

A flight: on the ground, take off at 1 s to 0.8-1.5 m at the take-off speed, hover, land at the landing
speed (the simulated autopilot descends at it to touchdown: soft 0.3 m/s ... hard 2 m/s) and disarm;
airframes, IMUs (ICM-42688 at 250 Hz, the noisy profile at 500 Hz, ideal at 1 kHz), wind (mean 0-5 m/s:
the vehicle leans into it, up to ~10 deg) and Dryden gusts vary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.core.control.controller import ControllerParams, ControlState, ReactionKind
from companion.core.supervision.events import CollisionEvent, LandingEvent, TakeoffEvent
from companion.evaluate.closed_loop import ClosedLoop
from companion.evaluate.run import pipeline_config
from sim.scenario import Scenario, parse_scenario

AIRFRAMES = ("paper-quad", "hummingbird", "hexa-x", "x500-3kg")
IMUS = (("icm42688", 250.0), ("noisy", 500.0), ("ideal", 1000.0))
LAND_SPEEDS_M_S = (0.3, 0.5, 0.8, 1.2, 1.5, 1.8, 2.0)  # soft ... hard
HARD_M_S = 1.5


@dataclass(frozen=True, slots=True)
class FlightSpec:
    seed: int
    vehicle: str
    imu: str
    imu_rate_hz: float
    land_speed_m_s: float
    takeoff_speed_m_s: float
    altitude_m: float
    wind_m_s: float
    gust_sigma_m_s: float

    @property
    def name(self) -> str:
        return (f"{self.vehicle}-{self.imu}-land{self.land_speed_m_s:g}-to{self.takeoff_speed_m_s:g}"
                f"-wind{self.wind_m_s:g}-s{self.seed}")


def specs(n: int, seed: int = 0) -> list[FlightSpec]:
    """``n`` flights: landing speeds cycled through soft to hard, the rest drawn per flight."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        imu, rate = IMUS[i % len(IMUS)]
        out.append(FlightSpec(
            seed=seed * 1000 + i, vehicle=AIRFRAMES[i % len(AIRFRAMES)], imu=imu, imu_rate_hz=rate,
            land_speed_m_s=LAND_SPEEDS_M_S[i % len(LAND_SPEEDS_M_S)],
            takeoff_speed_m_s=round(float(rng.uniform(0.5, 2.5)), 2), altitude_m=round(float(rng.uniform(0.8, 1.5)), 2),
            wind_m_s=round(float(rng.choice([0.0, rng.uniform(1.0, 5.0)])), 2),
            gust_sigma_m_s=round(float(rng.uniform(0.0, 0.8)), 2)))
    return out


def scenario_dict(f: FlightSpec) -> dict[str, Any]:
    t_land = 1.0 + f.altitude_m / f.takeoff_speed_m_s + 3.0
    duration = t_land + (f.altitude_m + 0.2) / f.land_speed_m_s + 2.5
    wind_dir = f.seed * 2.399963  # golden angle: every direction over a sweep
    return {
        "name": f.name, "vehicle": f.vehicle, "duration_s": round(duration, 2), "seed": f.seed,
        "initial": {"state": "landed", "pos_ned_m": [0.0, 0.0, 0.0]},
        "reference": {"actions": [{"t_s": 1.0, "action": "takeoff", "altitude_m": f.altitude_m},
                                  {"t_s": round(t_land, 2), "action": "land"}]},
        "imu": {"profile": f.imu, "rate_hz": f.imu_rate_hz},
        "autopilot": {"land_speed_m_s": f.land_speed_m_s, "takeoff_speed_m_s": f.takeoff_speed_m_s},
        "wind": {"mean_ned_m_s": [f.wind_m_s * math.cos(wind_dir), f.wind_m_s * math.sin(wind_dir), 0.0],
                 "gust_model": "dryden" if f.gust_sigma_m_s > 0 else "none", "gust_sigma_m_s": f.gust_sigma_m_s},
    }


def scenario(f: FlightSpec) -> Scenario:
    return parse_scenario(scenario_dict(f), f.name)


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(int(v))


def scenario_toml(f: FlightSpec) -> str:
    """The flight as a scenario file (for ``companion sim --scenario PATH``)."""
    d = scenario_dict(f)
    lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if not isinstance(v, dict):
            continue
        scalars = {kk: vv for kk, vv in v.items() if not (isinstance(vv, list) and vv and isinstance(vv[0], dict))}
        if scalars:
            lines += ["", f"[{k}]", *(f"{kk} = {_toml_value(vv)}" for kk, vv in scalars.items())]
        for kk, vv in v.items():
            if kk not in scalars:
                for row in vv:
                    lines += ["", f"[[{k}.{kk}]]", *(f"{a} = {_toml_value(b)}" for a, b in row.items())]
    return "\n".join(lines) + "\n"


def fly(f: FlightSpec) -> dict[str, Any]:
    """One flight with the reflexes armed; what the companion and the simulator's truth say about it."""
    sc = scenario(f)
    params = ControllerParams(reaction=ReactionKind.STOP)
    res = ClosedLoop(sc, pipeline_config(sc), params).run()
    sim = res.evaluation.sim
    ev = res.evaluation.events
    t = sim.truth.column("t_s")
    d = sim.truth.data
    # touchdown speed: the simulator's contact episodes with the ground (the first, at t = 0, is the start's)
    ground = [e for e in sim.episodes if e.obstacle == "ground"]
    touch = [e for e in ground if e.t_start_s > 1.5]
    v_touch = max((e.impact_speed_m_s for e in touch), default=math.nan)
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (d[:, 8] ** 2 + d[:, 9] ** 2), -1, 1)))
    t_land = sc.reference.actions[1].t_s
    land_tilt = float(np.max(tilt[(t >= t_land) & (t <= t_land + (f.altitude_m + 0.2) / f.land_speed_m_s + 0.5)]))
    reflexes = [tr for tr in res.transitions if tr.new is ControlState.REFLEX]
    return {
        "name": f.name, "land_speed_m_s": f.land_speed_m_s, "touchdown_speed_m_s": round(v_touch, 3),
        "landing_tilt_max_deg": round(land_tilt, 2),
        "takeoffs": sum(isinstance(e, TakeoffEvent) for e in ev),
        "landings": sum(isinstance(e, LandingEvent) for e in ev),
        "collisions": [round(e.t_s, 3) for e in ev if isinstance(e, CollisionEvent)],
        "reflexes": [round(tr.t_s, 3) for tr in reflexes],
        "offboard": any(s[7] > 0.5 for s in res.setpoints) if len(res.setpoints) else False,
    }
