"""Helpers to build simulator set-ups in tests."""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np

from companion.config.vehicle import load_vehicle
from companion.core.vehicle import VehicleParams
from sim.scenario import parse_scenario
from sim.simulator import Simulator


def scenario(**over: Any):  # type: ignore[no-untyped-def]
    base: dict[str, Any] = {"name": "test", "duration_s": 10.0, "seed": 1,
                            "initial": {"state": "hover", "pos_ned_m": [0.0, 0.0, -1.0]}}
    d = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(d.get(k), dict):
            d[k].update(v)
        else:
            d[k] = v
    return parse_scenario(d)


def vehicle(name: str = "paper-quad", **changes: Any) -> VehicleParams:
    v = load_vehicle(name)
    return dataclasses.replace(v, **changes) if changes else v


def point_mass(**changes: Any) -> VehicleParams:
    """The paper quad with one contact point at its centre of mass and no drag."""
    base = {"contact_points_b": np.zeros((1, 3)), "drag_lin_b": np.zeros(3)}
    base.update(changes)
    return vehicle(**base)


def motors_off(sim: Simulator) -> None:
    """Disarm in the air and stop the rotors (free fall / ballistic tests)."""
    sim.autopilot.disarm(sim.t_s, force=True)
    from sim.kernel.layout import X_ROT

    sim.X[X_ROT:] = 0.0
