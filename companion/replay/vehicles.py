"""Which vehicle model a log is replayed with, and the log's own output map on top of it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from companion.config.vehicle import load_vehicle, load_vehicle_file
from companion.core.vehicle import VehicleParams
from companion.replay.logdata import LogData

BUNDLED = Path(__file__).resolve().parent / "vehicles"
DEFAULTS = {4: ("bundled", "generic-quad-x"), 6: ("configs", "hexa-x")}


class NoVehicle(Exception):
    pass


def default_vehicle(n_motors: int | None) -> tuple[VehicleParams, str]:
    if n_motors is None or n_motors not in DEFAULTS:
        raise NoVehicle(f"no default vehicle for {n_motors} motors: give --vehicle")
    where, name = DEFAULTS[n_motors]
    if where == "bundled":
        return load_vehicle_file(BUNDLED / f"{name}.toml"), f"{name} (replay default)"
    return load_vehicle(name), f"{name} (replay default)"


def resolve_vehicle(spec: str | None, data: LogData) -> tuple[VehicleParams, str, bool]:
    """(vehicle, description, is_default). The log's thrust curve replaces the file's when it has one."""
    if spec:
        v = load_vehicle(spec)
        desc, is_default = v.name, False
    else:
        v, desc = default_vehicle(data.n_motors)
        is_default = True
    if data.thrust_model_factor is not None:
        v = replace(v, thrust_model_factor=min(1.0, max(0.0, data.thrust_model_factor)))
    return v, desc, is_default
