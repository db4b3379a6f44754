"""Vehicle files (``configs/vehicles/NAME.toml``): schema, validation, conversion.

The file is validated into pydantic models (unknown keys and bad values are
errors naming the key) and converted once into the plain
:class:`companion.core.vehicle.VehicleParams` used by ``core`` and the simulator.
The format is documented in docs/VEHICLES.md.
"""

from __future__ import annotations

import math
import os
import tomllib
from enum import Enum
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from companion.config.errors import ConfigError, format_validation_error
from companion.config.paths import resolve_named
from companion.core.vehicle import VehicleParams, hull_from_vertices

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Pos = float  # documentation alias


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite(v: list[float]) -> list[float]:
    if not all(math.isfinite(x) for x in v):
        raise ValueError("values must be finite")
    return v


class Spin(str, Enum):
    CW = "cw"  # clockwise seen from above: angular velocity along +z_b (down)
    CCW = "ccw"


class RotorSpec(_Strict):
    pos_b_m: Vec3
    spin: Spin

    _fin = field_validator("pos_b_m")(_finite)


class RotorCoefficients(_Strict):
    k_f: float = Field(gt=0, description="thrust coefficient, N/(rad/s)^2")
    moment_constant_m: float = Field(ge=0, description="yaw moment per newton of thrust, m")
    omega_min_rad_s: float = Field(ge=0, description="idle speed when armed")
    omega_max_rad_s: float = Field(gt=0)
    tau_up_s: float = Field(ge=0, le=1.0)
    tau_down_s: float = Field(ge=0, le=1.0)

    @model_validator(mode="after")
    def _speeds(self) -> RotorCoefficients:
        if self.omega_min_rad_s >= self.omega_max_rad_s:
            raise ValueError("omega_min_rad_s must be below omega_max_rad_s")
        return self


class OutputMap(_Strict):
    thrust_model_factor: float = Field(0.0, ge=0.0, le=1.0, description="PX4 THR_MDL_FAC")
    pwm_min_us: float = Field(1000.0, ge=500, le=2500)
    pwm_max_us: float = Field(2000.0, ge=500, le=2500)

    @model_validator(mode="after")
    def _pwm(self) -> OutputMap:
        if self.pwm_min_us >= self.pwm_max_us:
            raise ValueError("pwm_min_us must be below pwm_max_us")
        return self


class HullSpec(_Strict):
    vertices_b_m: list[Vec3] = Field(min_length=4)

    @field_validator("vertices_b_m")
    @classmethod
    def _fin(cls, v: list[list[float]]) -> list[list[float]]:
        for p in v:
            _finite(p)
        return v


class ContactSpec(_Strict):
    points_b_m: list[Vec3] | None = None  # default: the hull's vertices


class ImuSpec(_Strict):
    pos_b_m: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    _fin = field_validator("pos_b_m")(_finite)


class DragSpec(_Strict):
    linear_b_n_per_m_s: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    rotor_drag_n_per_m_s_per_rad_s: float = Field(0.0, ge=0.0)
    # where the aerodynamic force acts, relative to the centre of mass (body FRD, m): a multirotor's drag is
    # mostly its rotors' (induced drag, blade flapping), at the rotor hubs, above the centre of mass
    center_of_pressure_b_m: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    _fin_cp = field_validator("center_of_pressure_b_m")(_finite)

    @field_validator("linear_b_n_per_m_s")
    @classmethod
    def _nonneg(cls, v: list[float]) -> list[float]:
        if any(x < 0 or not math.isfinite(x) for x in v):
            raise ValueError("drag coefficients must be finite and >= 0")
        return v


class VehicleFile(_Strict):
    name: str
    description: str = ""
    mass_kg: float = Field(gt=0, le=100)
    inertia_kg_m2: Vec3 = Field(description="principal moments (x, y, z) about the centre of mass")
    inertia_products_kg_m2: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0], description="Ixy, Ixz, Iyz")
    rotor_coefficients: RotorCoefficients
    rotors: list[RotorSpec] = Field(min_length=3, max_length=16)
    output: OutputMap = Field(default_factory=OutputMap)
    hull: HullSpec
    contact: ContactSpec = Field(default_factory=ContactSpec)
    imu: ImuSpec = Field(default_factory=ImuSpec)
    drag: DragSpec = Field(default_factory=DragSpec)

    @field_validator("inertia_kg_m2")
    @classmethod
    def _inertia(cls, v: list[float]) -> list[float]:
        if any(not (x > 0 and math.isfinite(x)) for x in v):
            raise ValueError("principal moments must be finite and > 0")
        return v


def parse_vehicle(data: dict[str, object], source: str = "<vehicle>") -> VehicleParams:
    try:
        spec = VehicleFile.model_validate(data)
    except ValidationError as e:
        raise format_validation_error(source, e) from None
    return _to_params(spec, source)


def _to_params(spec: VehicleFile, source: str) -> VehicleParams:
    ix, iy, iz = spec.inertia_kg_m2
    ixy, ixz, iyz = spec.inertia_products_kg_m2
    inertia = np.array([[ix, -ixy, -ixz], [-ixy, iy, -iyz], [-ixz, -iyz, iz]])
    if np.any(np.linalg.eigvalsh(inertia) <= 0):
        raise ConfigError(f"{source}: inertia_products_kg_m2: inertia matrix is not positive definite")
    try:
        hull = hull_from_vertices(np.array(spec.hull.vertices_b_m))
    except ValueError as e:  # a flat or degenerate vertex set
        raise ConfigError(f"{source}: hull.vertices_b_m: not a solid convex hull ({e})") from None
    if not hull.contains(np.zeros(3), tol_m=-1e-6):
        raise ConfigError(f"{source}: hull.vertices_b_m: the hull must enclose the centre of mass")
    pts = spec.contact.points_b_m
    contact = np.array(pts) if pts is not None else hull.vertices_b.copy()
    rotor_pos = np.array([r.pos_b_m for r in spec.rotors])
    spin = np.array([1.0 if r.spin is Spin.CW else -1.0 for r in spec.rotors])
    params = VehicleParams(
        name=spec.name,
        mass_kg=spec.mass_kg,
        inertia_kg_m2=inertia,
        rotor_pos_b=rotor_pos,
        rotor_spin=spin,
        k_f=spec.rotor_coefficients.k_f,
        k_m=spec.rotor_coefficients.moment_constant_m,
        omega_min_rad_s=spec.rotor_coefficients.omega_min_rad_s,
        omega_max_rad_s=spec.rotor_coefficients.omega_max_rad_s,
        tau_up_s=spec.rotor_coefficients.tau_up_s,
        tau_down_s=spec.rotor_coefficients.tau_down_s,
        thrust_model_factor=spec.output.thrust_model_factor,
        pwm_min_us=spec.output.pwm_min_us,
        pwm_max_us=spec.output.pwm_max_us,
        hull=hull,
        contact_points_b=contact,
        imu_pos_b=np.array(spec.imu.pos_b_m),
        drag_lin_b=np.array(spec.drag.linear_b_n_per_m_s),
        rotor_drag_coeff=spec.drag.rotor_drag_n_per_m_s_per_rad_s,
        drag_cp_b=np.array(spec.drag.center_of_pressure_b_m),
    )
    B = params.allocation_matrix()
    # Rows f_z, m_x, m_y, m_z must be controllable for a multirotor.
    if np.linalg.matrix_rank(B[2:6, :]) < 4:
        raise ConfigError(f"{source}: rotors: the rotor layout cannot produce thrust, roll, pitch and yaw")
    if params.thrust_max_n <= params.weight_n * 1.2:
        raise ConfigError(
            f"{source}: rotor_coefficients.omega_max_rad_s: maximum thrust {params.thrust_max_n:.2f} N "
            f"gives no margin over the weight {params.weight_n:.2f} N"
        )
    return params


def load_vehicle(name_or_path: str | os.PathLike[str]) -> VehicleParams:
    """Load ``configs/vehicles/NAME.toml`` (or a path)."""
    path = resolve_named("vehicles", name_or_path)
    return load_vehicle_file(path)


def load_vehicle_file(path: Path) -> VehicleParams:
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return parse_vehicle(data, str(path))
