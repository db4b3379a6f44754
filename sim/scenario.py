"""Scenario files (``configs/scenarios/NAME.toml``): schema and validation.

Unknown keys and bad values are errors that name the key (docs/SCENARIOS.md).
"""

from __future__ import annotations

import itertools
import math
import os
import tomllib
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from companion.config.errors import ConfigError, format_validation_error
from companion.config.paths import resolve_named
from sim.materials import MATERIALS

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


def _finite3(v: list[float]) -> list[float]:
    if not all(math.isfinite(x) for x in v):
        raise ValueError("values must be finite")
    return v


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class InitialState(str, Enum):
    HOVER = "hover"  # armed, flying, trimmed at pos_ned_m
    LANDED = "landed"  # disarmed, resting on the ground below pos_ned_m


class Initial(_Strict):
    state: InitialState = InitialState.HOVER
    pos_ned_m: Vec3 = Field(default_factory=lambda: [0.0, 0.0, -1.0])
    vel_ned_m_s: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    yaw_deg: float = Field(0.0, ge=-360, le=360)

    _f1 = field_validator("pos_ned_m", "vel_ned_m_s")(_finite3)


class Waypoint(_Strict):
    t_s: float = Field(ge=0)
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3 | None = None  # default: zero at the first and last waypoint, else finite differences
    yaw_deg: float | None = None

    _f1 = field_validator("pos_ned_m")(_finite3)


class ActionKind(str, Enum):
    ARM = "arm"
    DISARM = "disarm"
    TAKEOFF = "takeoff"
    LAND = "land"
    MISSION = "mission"  # fly the waypoints
    HOLD = "hold"


class Action(_Strict):
    t_s: float = Field(ge=0)
    action: ActionKind
    altitude_m: float | None = Field(None, gt=0, le=100)  # take-off altitude above the ground


class Reference(_Strict):
    yaw_deg: float = Field(0.0, ge=-360, le=360)
    waypoints: list[Waypoint] = Field(default_factory=list)
    actions: list[Action] = Field(default_factory=list)

    @field_validator("waypoints")
    @classmethod
    def _increasing(cls, v: list[Waypoint]) -> list[Waypoint]:
        for a, b in itertools.pairwise(v):
            if b.t_s <= a.t_s:
                raise ValueError("waypoint times must increase")
        return v


class ImuProfileName(str, Enum):
    IDEAL = "ideal"
    ICM42688 = "icm42688"
    NOISY = "noisy"


class Imu(_Strict):
    profile: ImuProfileName = ImuProfileName.IDEAL
    rate_hz: float = Field(1000.0, ge=50, le=1000)


class Physics(_Strict):
    rate_hz: float = Field(1000.0, ge=200, le=10000)
    motor_lag: bool = True
    thrust_scale: float = Field(1.0, gt=0.5, lt=1.5, description="real / modelled rotor thrust")
    # the simulated rotors' output curve (PX4 THR_MDL_FAC): the outputs the autopilot reports follow it, while the
    # companion maps them with the vehicle file's; None: the vehicle file's
    thrust_model_factor: float | None = Field(None, ge=0, le=1, description="real rotors' THR_MDL_FAC")
    gravity: bool = True
    max_substeps: int = Field(400, ge=1, le=5000)


class AutopilotGains(_Strict):
    position_rate_hz: float = Field(250.0, ge=10, le=1000)
    kp: Vec3 = Field(default_factory=lambda: [2.25, 2.25, 5.06])  # 1/s^2 (Table II, per unit mass)
    kd: Vec3 = Field(default_factory=lambda: [3.0, 3.0, 4.5])  # 1/s
    att_c: float = Field(256.0, gt=0)  # paper (6) c
    att_kw: Vec3 = Field(default_factory=lambda: [32.0, 32.0, 32.0])
    tilt_max_deg: float = Field(45.0, gt=0, le=80)
    takeoff_speed_m_s: float = Field(1.0, gt=0, le=5)
    land_speed_m_s: float = Field(0.5, gt=0, le=3)
    takeoff_altitude_m: float = Field(1.0, gt=0, le=100)


class GustModel(str, Enum):
    NONE = "none"
    DRYDEN = "dryden"


class Wind(_Strict):
    mean_ned_m_s: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    gust_model: GustModel = GustModel.NONE
    gust_sigma_m_s: float = Field(0.0, ge=0, le=20)
    gust_length_m: float = Field(50.0, gt=0, le=2000)

    _f1 = field_validator("mean_ned_m_s")(_finite3)


class Obstacle(_Strict):
    name: str
    type: Literal["plane", "box"]
    material: str = "polycarbonate"
    point_ned_m: Vec3 | None = None  # plane: a point on it
    normal_ned: Vec3 | None = None  # plane: outward normal (into free space)
    center_ned_m: Vec3 | None = None  # box
    size_m: Vec3 | None = None  # box edge lengths
    yaw_deg: float = 0.0  # box rotation about NED z
    friction: float | None = Field(None, ge=0, le=2, description="override the material's Coulomb coefficient")

    @field_validator("material")
    @classmethod
    def _known(cls, v: str) -> str:
        if v not in MATERIALS:
            raise ValueError(f"unknown material {v!r}; known: {', '.join(sorted(MATERIALS))}")
        return v

    @model_validator(mode="after")
    def _shape(self) -> Obstacle:
        if self.name == "ground":
            raise ValueError("name: 'ground' is reserved for the floor")
        if self.type == "plane":
            if self.point_ned_m is None or self.normal_ned is None:
                raise ValueError("a plane needs point_ned_m and normal_ned")
            n = math.sqrt(sum(x * x for x in self.normal_ned))
            if not n > 1e-9 or not math.isfinite(n):
                raise ValueError("normal_ned must be a non-zero finite vector")
        else:
            if self.center_ned_m is None or self.size_m is None:
                raise ValueError("a box needs center_ned_m and size_m")
            if any(not (s > 0 and math.isfinite(s)) for s in self.size_m):
                raise ValueError("size_m must be positive")
        return self


class Applied(_Strict):
    """An external force/torque applied over time at a body point (a push, the paper's virtual force)."""

    t_start_s: float = Field(ge=0)
    t_end_s: float = Field(gt=0)
    force_ned_n: Vec3 | None = None
    force_b_n: Vec3 | None = None
    torque_ned_nm: Vec3 | None = None
    torque_b_nm: Vec3 | None = None
    point_b_m: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    ramp_s: float = Field(0.0, ge=0, le=10)

    @model_validator(mode="after")
    def _check(self) -> Applied:
        if self.t_end_s <= self.t_start_s:
            raise ValueError("t_end_s must be after t_start_s")
        if self.force_ned_n is not None and self.force_b_n is not None:
            raise ValueError("give force_ned_n or force_b_n, not both")
        if self.torque_ned_nm is not None and self.torque_b_nm is not None:
            raise ValueError("give torque_ned_nm or torque_b_nm, not both")
        if all(v is None for v in (self.force_ned_n, self.force_b_n, self.torque_ned_nm, self.torque_b_nm)):
            raise ValueError("an applied wrench needs a force or a torque")
        for v in (self.force_ned_n, self.force_b_n, self.torque_ned_nm, self.torque_b_nm, self.point_b_m):
            if v is not None:
                _finite3(v)
        return self


class Estimate(_Strict):
    """Noise of the attitude/position the simulated autopilot's estimator reports (default: by IMU profile)."""

    attitude_noise_deg: float | None = Field(None, ge=0, le=10)
    position_noise_m: float | None = Field(None, ge=0, le=10)
    velocity_noise_m_s: float | None = Field(None, ge=0, le=10)


class Scenario(_Strict):
    name: str
    description: str = ""
    vehicle: str = "paper-quad"
    duration_s: float = Field(gt=0, le=7200)
    seed: int = Field(0, ge=0)
    autostart: bool = True
    initial: Initial = Field(default_factory=Initial)
    reference: Reference = Field(default_factory=Reference)
    imu: Imu = Field(default_factory=Imu)
    estimate: Estimate = Field(default_factory=Estimate)
    physics: Physics = Field(default_factory=Physics)
    autopilot: AutopilotGains = Field(default_factory=AutopilotGains)
    wind: Wind = Field(default_factory=Wind)
    ground_material: str = "ground"
    obstacles: list[Obstacle] = Field(default_factory=list)
    applied: list[Applied] = Field(default_factory=list)

    @field_validator("ground_material")
    @classmethod
    def _known(cls, v: str) -> str:
        if v not in MATERIALS:
            raise ValueError(f"unknown material {v!r}")
        return v

    @model_validator(mode="after")
    def _names(self) -> Scenario:
        names = [o.name for o in self.obstacles]
        if len(set(names)) != len(names):
            raise ValueError("obstacles: names must be unique")
        return self


def parse_scenario(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as e:
        raise format_validation_error(source, e) from None


def load_scenario(name_or_path: str | os.PathLike[str]) -> Scenario:
    """``configs/scenarios/NAME.toml`` or a path to a scenario file."""
    path = Path(resolve_named("scenarios", name_or_path))
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return parse_scenario(data, str(path))
