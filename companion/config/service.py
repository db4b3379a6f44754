"""The daemon's configuration (``companion run --config FILE [--set key=value ...]``): schema,
validation, overrides, conversion.

A TOML file (and ``--set`` overrides) is validated into pydantic models (unknown keys and bad
values are errors naming the dotted key) and converted once into the plain parameter objects of
``companion.core`` (:class:`PipelineConfig`, :class:`ControllerParams`) and the frozen settings
below for the link, the streams, the autopilot and the journal. The defaults are those of
``companion evaluate``, so the daemon and the evaluation run the same pipeline. Every key is
documented in docs/CONFIG.md.
"""

from __future__ import annotations

import logging
import math
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, fields
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from companion.config.errors import ConfigError
from companion.config.paths import resolve_named
from companion.config.vehicle import load_vehicle_file
from companion.core.control.controller import AfterReflex, ControllerParams, InteractionMode, ReactionKind
from companion.core.control.envelope import EnvelopeParams
from companion.core.estimation import (
    CalibrationApply,
    CalibrationParams,
    EstimatorKind,
    EstimatorParams,
    GatingParams,
    InputModel,
    ThrustLearningParams,
)
from companion.core.pipeline import PipelineConfig
from companion.core.supervision.supervisor import SupervisorParams
from companion.core.vehicle import VehicleParams
from companion.link.urls import parse_url

# Field defaults come from the core objects themselves, so a key left out means "what core does".
_EP = EstimatorParams()
_GP = GatingParams()
_SP = SupervisorParams()
_CP = ControllerParams()
_ENV = EnvelopeParams()

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class _Strict(BaseModel):
    # numbers given to a string key (``--set vehicle.vehicle_id=7``) are taken as text
    model_config = ConfigDict(extra="forbid", frozen=True, coerce_numbers_to_str=True)


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be finite")
    return v


def _non_empty_path(v: object) -> object:
    # Path("") is the working directory: an empty value is a mistake, not a path
    if isinstance(v, str) and not v.strip():
        raise ValueError("must not be empty")
    return v


def _nonneg_vec3(v: list[float]) -> list[float]:
    if not all(math.isfinite(x) and x >= 0 for x in v):
        raise ValueError("values must be finite and >= 0")
    return v


# ----------------------------------------------------------------------------- enums


class ControlMode(Enum):
    """What the companion does from the start."""

    MONITOR = "monitor"  # the autopilot flies; the companion takes over only for a reflex
    ADMITTANCE = "admittance"  # interaction (14)/(15) around the reference
    IMPEDANCE = "impedance"  # interaction (22) around the reference
    IMPEDANCE_FULL = "impedance-full"  # (17): (22) plus a rotational impedance, sent as body rates


_INTERACTION = {
    ControlMode.MONITOR: InteractionMode.OFF,
    ControlMode.ADMITTANCE: InteractionMode.ADMITTANCE,
    ControlMode.IMPEDANCE: InteractionMode.IMPEDANCE,
    ControlMode.IMPEDANCE_FULL: InteractionMode.IMPEDANCE_FULL,
}


class AutopilotChoice(Enum):
    AUTO = "auto"  # from the HEARTBEAT's autopilot field (12 PX4, 3 ArduPilot)
    PX4 = "px4"
    ARDUPILOT = "ardupilot"


class ReturnMode(Enum):
    """What control is handed back to after a reflex."""

    PREVIOUS = "previous"  # the flight mode the autopilot was in before the reflex
    HOLD = "hold"  # PX4 HOLD (AUTO.LOITER) / ArduPilot BRAKE: stay where the reflex ended


class LogLevel(Enum):
    DEBUG = "debug"
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"

    @property
    def level(self) -> int:
        return int(getattr(logging, self.name))


# ----------------------------------------------------------------------------- sections

_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")
# Zenoh key expressions reserve / * $ ? # and whitespace; the id is one chunk of a key
_KEY_CHUNK_RE = re.compile(r"^[A-Za-z0-9_-]+$")


def check_link_url(url: str) -> str:
    """A MAVLink address the link layer can open (``companion.link.urls``, the one parser): any host is
    accepted, the field is not restricted to loopback."""
    parse_url(url)
    return url


class VehicleSection(_Strict):
    name: str | None = None  # configs/vehicles/NAME.toml
    file: Path | None = None
    vehicle_id: str | None = None  # one chunk of the Zenoh keys; default: the vehicle's name
    sysid: int = Field(0, ge=0, le=255)  # the autopilot to follow; 0: the first autopilot heard

    _file = field_validator("file", mode="before")(_non_empty_path)

    @field_validator("name")
    @classmethod
    def _name(cls, v: str | None) -> str | None:
        if v is not None and not _NAME_RE.match(v):
            raise ValueError("a vehicle name is letters, digits, '-', '_' and '.' (use `file` for a path)")
        return v

    @field_validator("vehicle_id")
    @classmethod
    def _vid(cls, v: str | None) -> str | None:
        if v is not None and not _KEY_CHUNK_RE.match(v):
            raise ValueError("must be letters, digits, '-' and '_' (it is part of Zenoh keys)")
        return v

    @model_validator(mode="after")
    def _one(self) -> VehicleSection:
        if self.name is not None and self.file is not None:
            raise ValueError("file: give either name or file, not both")
        return self

    @property
    def label(self) -> str:
        """The vehicle's name: ``name``, or the file's stem."""
        if self.file is not None:
            return self.file.stem
        return self.name or DEFAULT_VEHICLE


DEFAULT_VEHICLE = "paper-quad"  # the scenarios' default vehicle


class LinkSection(_Strict):
    url: str = "udpin:127.0.0.1:14540"
    signing_key_file: Path | None = None  # 32-byte MAVLink 2 signing key; none: unsigned
    signing_timestamp_file: Path | None = None  # where the last signing timestamp is kept across restarts
    own_sysid: int | None = Field(None, ge=1, le=255)  # none: the followed autopilot's sysid
    own_compid: int = Field(191, ge=1, le=255)  # MAV_COMP_ID_ONBOARD_COMPUTER
    heartbeat_hz: float = Field(1.0, gt=0, le=10)
    reconnect_backoff_initial_s: float = Field(0.5, gt=0, le=60)
    reconnect_backoff_max_s: float = Field(10.0, gt=0, le=600)
    autopilot_timeout_s: float = Field(3.0, gt=0, le=60)  # without the autopilot's HEARTBEAT: lost

    _url = field_validator("url")(check_link_url)
    _paths = field_validator("signing_key_file", "signing_timestamp_file", mode="before")(_non_empty_path)

    @model_validator(mode="after")
    def _backoff(self) -> LinkSection:
        if self.reconnect_backoff_initial_s > self.reconnect_backoff_max_s:
            raise ValueError("reconnect_backoff_initial_s: must not exceed reconnect_backoff_max_s")
        if self.signing_timestamp_file is not None and self.signing_key_file is None:
            raise ValueError("signing_timestamp_file: needs signing_key_file")
        return self


def _rate(default: float) -> Any:
    # 0: do not request the stream
    return Field(default, ge=0, le=1000)


class StreamsSection(_Strict):
    imu_hz: float = _rate(250.0)  # HIGHRES_IMU
    attitude_hz: float = _rate(250.0)  # ATTITUDE_QUATERNION
    position_hz: float = _rate(50.0)  # LOCAL_POSITION_NED
    motor_outputs_hz: float = _rate(250.0)  # ACTUATOR_OUTPUT_STATUS / SERVO_OUTPUT_RAW
    extended_sys_state_hz: float = _rate(5.0)  # EXTENDED_SYS_STATE (landed state)
    min_rate_fraction: float = Field(0.5, gt=0, le=1)  # below this fraction of the request: reported
    stale_timeout_s: float = Field(0.1, gt=0, le=5)  # without IMU: reflexes inhibited, control handed back

    @model_validator(mode="after")
    def _imu(self) -> StreamsSection:
        # the estimator steps on IMU samples and the reflex inhibit watches them
        if self.imu_hz <= 0:
            raise ValueError("imu_hz: the IMU stream is required (> 0)")
        if self.attitude_hz <= 0:
            raise ValueError("attitude_hz: the attitude stream is required (> 0)")
        return self


class GatingSection(_Strict):
    max_age_attitude_s: float = Field(_GP.max_age_attitude_s, gt=0, le=10)
    max_age_input_s: float = Field(_GP.max_age_input_s, gt=0, le=10)
    max_age_position_s: float = Field(_GP.max_age_position_s, gt=0, le=10)
    max_gap_s: float = Field(_GP.max_gap_s, gt=0, le=10)
    backwards_tol_s: float = Field(_GP.backwards_tol_s, ge=0, le=10)


class CalibrationSection(_Strict):
    # the thrust model learned in flight (docs/ESTIMATION.md): "auto" applies a confident fit, "report" only
    # reports it
    apply: CalibrationApply = _EP.calibration.apply
    learn: bool = _EP.calibration.learning.enabled


class EstimatorSection(_Strict):
    kind: EstimatorKind = EstimatorKind.HYBRID
    k_force_rad_s: float = Field(3.0, gt=0, le=1000)  # K_I^f
    k_torque_rad_s: float = Field(12.0, gt=0, le=1000)  # K_I^m
    input_model: InputModel = _EP.input_model
    motor_lag: bool = _EP.motor_lag
    drag: bool = _EP.drag
    thrust_scale: float = Field(_EP.thrust_scale, ge=0.1, le=10)
    lever_arm: bool | None = None  # none: compensate iff the vehicle's IMU is off the centre of mass
    warmup_s: float | None = Field(None, ge=0, le=60)  # none: five time constants of the slower gain
    gating: GatingSection = Field(default_factory=GatingSection)
    calibration: CalibrationSection = Field(default_factory=CalibrationSection)

    def to_params(self) -> EstimatorParams:
        g = self.gating
        c = self.calibration
        return EstimatorParams(
            k_i_force_rad_s=self.k_force_rad_s, k_i_torque_rad_s=self.k_torque_rad_s,
            input_model=self.input_model, motor_lag=self.motor_lag, drag=self.drag,
            thrust_scale=self.thrust_scale, lever_arm=self.lever_arm, warmup_s=self.warmup_s,
            gating=GatingParams(max_age_attitude_s=g.max_age_attitude_s, max_age_input_s=g.max_age_input_s,
                                max_age_position_s=g.max_age_position_s, max_gap_s=g.max_gap_s,
                                backwards_tol_s=g.backwards_tol_s),
            calibration=CalibrationParams(apply=c.apply, learning=ThrustLearningParams(enabled=c.learn)),
        )


def _pos(default: float, le: float) -> Any:
    return Field(default, gt=0, le=le)


class SupervisorSection(_Strict):
    # one number for all three NED axes, or [north, east, down]
    f_c_n: Vec3 = Field(list(_SP.f_c_n))  # collision threshold (18), paper 0.6 N
    k_detect_rad_s: float = _pos(_SP.k_detect_rad_s, 10_000)
    k_baseline_rad_s: float = _pos(_SP.k_baseline_rad_s, 10_000)
    rearm_s: float = _pos(_SP.rearm_s, 10)
    freeze_max_s: float = _pos(_SP.freeze_max_s, 10)
    retrigger_ratio: float = Field(_SP.retrigger_ratio, ge=1)  # inf: off
    isolation_window_s: float = _pos(_SP.isolation_window_s, 1)
    pulse_window_max_s: float = _pos(_SP.pulse_window_max_s, 10)
    f_contact_n: float = _pos(_SP.f_contact_n, 1000)
    k_contact_rad_s: float = _pos(_SP.k_contact_rad_s, 10_000)
    contact_on_s: float = _pos(_SP.contact_on_s, 60)
    contact_off_s: float = _pos(_SP.contact_off_s, 60)
    takeoff_load_frac: float = Field(_SP.takeoff_load_frac, gt=0, lt=1)
    takeoff_confirm_s: float = _pos(_SP.takeoff_confirm_s, 10)
    takeoff_climb_m: float = Field(_SP.takeoff_climb_m, ge=0, le=10)
    landing_load_frac: float = Field(_SP.landing_load_frac, gt=0, lt=1)
    landing_confirm_s: float = _pos(_SP.landing_confirm_s, 10)
    landing_retouch_s: float = Field(_SP.landing_retouch_s, ge=0, le=60)
    ground_gate_m: float = _pos(_SP.ground_gate_m, 100)
    default_ground_z_ned_m: float = Field(_SP.default_ground_z_ned_m, ge=-10_000, le=10_000)
    landing_max_tilt_deg: float = Field(_SP.landing_max_tilt_deg, gt=0, le=90)
    landing_max_lateral_frac: float = Field(_SP.landing_max_lateral_frac, gt=0, le=10)
    warmup_s: float = Field(_SP.warmup_s, ge=0, le=60)
    collision_weight_frac: float = Field(_SP.collision_weight_frac, ge=0, lt=1)
    contact_weight_frac: float = Field(_SP.contact_weight_frac, ge=0, lt=1)
    collision_noise_ratio: float = _pos(_SP.collision_noise_ratio, 100)
    noise_tau_s: float = _pos(_SP.noise_tau_s, 3600)

    @field_validator("f_c_n", mode="before")
    @classmethod
    def _fc_scalar(cls, v: object) -> object:
        return [v, v, v] if isinstance(v, int | float) and not isinstance(v, bool) else v

    @field_validator("f_c_n")
    @classmethod
    def _fc(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(x) and x > 0 for x in v):
            raise ValueError("thresholds must be finite and > 0")
        return v

    @model_validator(mode="after")
    def _corners(self) -> SupervisorSection:
        if self.k_baseline_rad_s >= self.k_detect_rad_s:
            raise ValueError("k_baseline_rad_s: must be below k_detect_rad_s")
        return self

    def to_params(self) -> SupervisorParams:
        fc = self.f_c_n
        f_c = (float(fc[0]), float(fc[1]), float(fc[2]))
        values = {name: getattr(self, name) for name in SupervisorSection.model_fields if name != "f_c_n"}
        return SupervisorParams(f_c_n=f_c, **values)


class EnvelopeSection(_Strict):
    tilt_max_deg: float = Field(_ENV.tilt_max_deg, gt=0, lt=80)
    thrust_min_frac: float = Field(_ENV.thrust_min_frac, gt=0, lt=1)  # of the weight
    thrust_max_frac: float = Field(_ENV.thrust_max_frac, gt=0, le=1)  # of the maximum thrust
    tilt_rate_max_deg_s: float = _pos(_ENV.tilt_rate_max_deg_s, 10_000)
    thrust_rate_max_frac_s: float = _pos(_ENV.thrust_rate_max_frac_s, 1000)  # weights per second

    def to_params(self) -> EnvelopeParams:
        return EnvelopeParams(**{name: getattr(self, name) for name in EnvelopeSection.model_fields})


class ControlSection(_Strict):
    mode: ControlMode = ControlMode.MONITOR
    # none: the companion only monitors (what `companion evaluate` does without --reaction)
    reaction: ReactionKind = ReactionKind.NONE
    rate_hz: float = Field(_CP.rate_hz, ge=50, le=250)
    setpoint_rate_hz: float = Field(100.0, ge=50, le=500)  # SET_ATTITUDE_TARGET stream, also in MONITOR
    after_reflex: AfterReflex = _CP.after_reflex
    bounce_distance_m: float = _pos(_CP.bounce_distance_m, 10)  # delta_c
    stop_clearance_m: float = Field(_CP.stop_clearance_m, ge=0, le=1)  # the stop reflex's hold point off the surface
    virtual_mass_kg: float = _pos(_CP.m_v_kg, 100)  # of the reflexes
    admittance_damping_n_s_m: float = _pos(_CP.admittance_damping_n_s_m, 1000)
    impedance_damping_n_s_m: float = _pos(_CP.impedance_damping_n_s_m, 1000)
    k_r: float = _pos(_CP.k_r, 100)  # collision-force amplification
    settle_speed_m_s: float = _pos(_CP.settle_speed_m_s, 10)
    settle_time_s: float = _pos(_CP.settle_time_s, 60)
    reflex_timeout_s: float = _pos(_CP.reflex_timeout_s, 600)
    min_reflex_height_m: float = _pos(_CP.min_reflex_height_m, 1000)
    ground_z_ned_m: float = Field(_CP.ground_z_ned_m, ge=-10_000, le=10_000)
    interaction_virtual_mass_kg: float = _pos(_CP.interaction_m_v_kg, 100)
    interaction_damping_n_s_m: Vec3 = Field(list(_CP.interaction_damping_n_s_m))
    interaction_stiffness_n_m: Vec3 = Field(list(_CP.interaction_stiffness_n_m))
    admittance_force_compensation: bool = _CP.admittance_force_compensation
    envelope: EnvelopeSection = Field(default_factory=EnvelopeSection)

    _vec = field_validator("interaction_damping_n_s_m", "interaction_stiffness_n_m")(_nonneg_vec3)

    def to_params(self) -> ControllerParams:
        d, k = self.interaction_damping_n_s_m, self.interaction_stiffness_n_m
        return ControllerParams(
            rate_hz=self.rate_hz, reaction=self.reaction, interaction=_INTERACTION[self.mode],
            after_reflex=self.after_reflex, bounce_distance_m=self.bounce_distance_m,
            stop_clearance_m=self.stop_clearance_m, m_v_kg=self.virtual_mass_kg,
            admittance_damping_n_s_m=self.admittance_damping_n_s_m,
            impedance_damping_n_s_m=self.impedance_damping_n_s_m,
            k_r=self.k_r, settle_speed_m_s=self.settle_speed_m_s, settle_time_s=self.settle_time_s,
            reflex_timeout_s=self.reflex_timeout_s, min_reflex_height_m=self.min_reflex_height_m,
            ground_z_ned_m=self.ground_z_ned_m, interaction_m_v_kg=self.interaction_virtual_mass_kg,
            interaction_damping_n_s_m=(d[0], d[1], d[2]), interaction_stiffness_n_m=(k[0], k[1], k[2]),
            admittance_force_compensation=self.admittance_force_compensation, envelope=self.envelope.to_params(),
        )


class AutopilotSection(_Strict):
    kind: AutopilotChoice = AutopilotChoice.AUTO
    # ArduPilot: GUID_OPTIONS bit 3 makes SET_ATTITUDE_TARGET's thrust a throttle, not a climb rate
    set_guid_options: bool = True
    return_mode: ReturnMode = ReturnMode.HOLD  # "previous" would resume a mission that flew into the obstacle


class JournalSection(_Strict):
    path: Path | None = None  # events JSONL; none: no journal
    rotate_bytes: int = Field(64 * 1024 * 1024, ge=0)  # 0: never rotate

    _path = field_validator("path", mode="before")(_non_empty_path)

    @field_validator("rotate_bytes")
    @classmethod
    def _rot(cls, v: int) -> int:
        if 0 < v < 4096:
            raise ValueError("must be 0 (never rotate) or at least 4096")
        return v


class ZenohMode(Enum):
    PEER = "peer"  # the default: no router needed on the vehicle
    CLIENT = "client"  # through one router (a ground station or a bridge)
    ROUTER = "router"


class WrenchEncoding(Enum):
    JSON = "json"  # {"v": 1, "t_s", "force_ned", "torque_ned"}
    COMPACT = "compact"  # 33 bytes: version byte, t_s float64, force and torque 6 float32 (docs/ZENOH.md)


# "<protocol>/<address>", e.g. tcp/127.0.0.1:7447; Zenoh parses the rest, this catches a missing protocol
_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")


def _endpoints(v: list[str]) -> list[str]:
    for e in v:
        if not _ENDPOINT_RE.match(e):
            raise ValueError(f"{e!r} is not a Zenoh endpoint (PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447)")
    return v


class ZenohSection(_Strict):
    enabled: bool = False  # --zenoh-listen / --zenoh-connect turn it on
    mode: ZenohMode = ZenohMode.PEER
    listen: list[str] = Field(default_factory=list)  # endpoints to listen on
    connect: list[str] = Field(default_factory=list)  # endpoints to connect to (retried while absent)
    wrench_hz: float = Field(50.0, ge=0, le=1000)  # the estimate's publication rate; 0: not published
    wrench_encoding: WrenchEncoding = WrenchEncoding.JSON
    commands: bool = False  # companion/<vehicle>/cmd/* answered; off: not even declared
    config_file: Path | None = None  # a Zenoh JSON5 file for the rest (access control, TLS, auth)
    event_queue: int = Field(1024, ge=16, le=1_000_000)  # events held in memory; beyond, re-read from the journal
    reference_max_step_m: float = Field(2.0, gt=0, le=20)  # cmd/reference: at most this far from the vehicle

    _eps = field_validator("listen", "connect")(_endpoints)
    _path = field_validator("config_file", mode="before")(_non_empty_path)

    @model_validator(mode="after")
    def _somewhere(self) -> ZenohSection:
        if self.enabled and self.mode is ZenohMode.CLIENT and not self.connect:
            raise ValueError("connect: a client needs at least one endpoint (multicast scouting is always off)")
        return self


class LoggingSection(_Strict):
    level: LogLevel = LogLevel.WARNING


# ----------------------------------------------------------------------------- settings (plain values)


@dataclass(frozen=True, slots=True)
class VehicleSettings:
    path: Path  # the vehicle file, resolved
    vehicle_id: str
    sysid: int  # 0: the first autopilot heard


@dataclass(frozen=True, slots=True)
class LinkSettings:
    url: str
    signing_key_file: Path | None
    signing_timestamp_file: Path | None
    own_sysid: int | None  # None: the followed autopilot's
    own_compid: int
    heartbeat_hz: float
    reconnect_backoff_initial_s: float
    reconnect_backoff_max_s: float
    autopilot_timeout_s: float


@dataclass(frozen=True, slots=True)
class StreamSettings:
    """Requested rates, Hz (0: not requested)."""

    imu_hz: float
    attitude_hz: float
    position_hz: float
    motor_outputs_hz: float
    extended_sys_state_hz: float
    min_rate_fraction: float
    stale_timeout_s: float


@dataclass(frozen=True, slots=True)
class ControlLoopSettings:
    mode: ControlMode
    rate_hz: float
    setpoint_rate_hz: float


@dataclass(frozen=True, slots=True)
class AutopilotSettings:
    kind: AutopilotChoice
    set_guid_options: bool
    return_mode: ReturnMode


@dataclass(frozen=True, slots=True)
class JournalSettings:
    path: Path | None  # None: no journal
    rotate_bytes: int  # 0: never


@dataclass(frozen=True, slots=True)
class ZenohSettings:
    enabled: bool
    mode: ZenohMode
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    wrench_hz: float  # 0: not published
    wrench_encoding: WrenchEncoding
    commands: bool
    config_file: Path | None
    event_queue: int
    reference_max_step_m: float = 2.0


def _fields(model: BaseModel, cls: type) -> dict[str, Any]:
    return {f.name: getattr(model, f.name) for f in fields(cls)}


class ServiceConfig(_Strict):
    vehicle: VehicleSection = Field(default_factory=VehicleSection)
    link: LinkSection = Field(default_factory=LinkSection)
    streams: StreamsSection = Field(default_factory=StreamsSection)
    estimator: EstimatorSection = Field(default_factory=EstimatorSection)
    supervisor: SupervisorSection = Field(default_factory=SupervisorSection)
    control: ControlSection = Field(default_factory=ControlSection)
    autopilot: AutopilotSection = Field(default_factory=AutopilotSection)
    journal: JournalSection = Field(default_factory=JournalSection)
    zenoh: ZenohSection = Field(default_factory=ZenohSection)
    logging: LoggingSection = Field(default_factory=LoggingSection)

    # -- conversion into core objects (the one definition of the mapping; `companion evaluate` uses it too)
    def to_pipeline_config(self) -> PipelineConfig:
        return PipelineConfig(estimator=self.estimator.kind, estimator_params=self.estimator.to_params(),
                              supervisor=self.supervisor.to_params())

    def to_controller_params(self) -> ControllerParams:
        return self.control.to_params()

    # -- typed accessors for the daemon's I/O
    def vehicle_settings(self) -> VehicleSettings:
        v = self.vehicle
        path = v.file if v.file is not None else resolve_named("vehicles", v.name or DEFAULT_VEHICLE)
        return VehicleSettings(path=path, vehicle_id=v.vehicle_id or v.label, sysid=v.sysid)

    def vehicle_params(self) -> VehicleParams:
        return load_vehicle_file(self.vehicle_settings().path)

    def link_settings(self) -> LinkSettings:
        return LinkSettings(**_fields(self.link, LinkSettings))

    def stream_settings(self) -> StreamSettings:
        return StreamSettings(**_fields(self.streams, StreamSettings))

    def control_loop(self) -> ControlLoopSettings:
        return ControlLoopSettings(**_fields(self.control, ControlLoopSettings))

    def autopilot_settings(self) -> AutopilotSettings:
        return AutopilotSettings(**_fields(self.autopilot, AutopilotSettings))

    def journal_settings(self) -> JournalSettings:
        return JournalSettings(**_fields(self.journal, JournalSettings))

    def zenoh_settings(self) -> ZenohSettings:
        z = self.zenoh
        return ZenohSettings(enabled=z.enabled, mode=z.mode, listen=tuple(z.listen), connect=tuple(z.connect),
                             wrench_hz=z.wrench_hz, wrench_encoding=z.wrench_encoding, commands=z.commands,
                             config_file=z.config_file, event_queue=z.event_queue,
                             reference_max_step_m=z.reference_max_step_m)

    @property
    def log_level(self) -> int:
        return self.logging.level.level


# ----------------------------------------------------------------------------- loading

# keys holding paths: relative values in a file are relative to that file
_PATH_KEYS = (("vehicle", "file"), ("link", "signing_key_file"), ("link", "signing_timestamp_file"),
              ("journal", "path"), ("zenoh", "config_file"))
_LEAD_KEY_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*): (.*)$", re.S)


def _format(source: str, err: ValidationError) -> ConfigError:
    lines = []
    for e in err.errors():
        loc = [str(p) for p in e["loc"]]
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "value_error":
            msg = msg.removeprefix("Value error, ")
            # a cross-field check names its field first ("rate_hz: must ..."): make it part of the key
            m = _LEAD_KEY_RE.match(msg)
            if m and _is_field([*loc, m.group(1)]):
                loc, msg = [*loc, m.group(1)], m.group(2)
        lines.append(f"{'.'.join(loc) or '(top level)'}: {msg}")
    return ConfigError(f"{source}: " + "; ".join(lines))


def _is_field(path: Sequence[str]) -> bool:
    return _field_model(path) is not None


def _field_model(path: Sequence[str]) -> object | None:
    """The annotation of the field at ``path`` below ServiceConfig, or None if there is none."""
    model: Any = ServiceConfig
    ann: object = None
    for part in path:
        if not (isinstance(model, type) and issubclass(model, BaseModel)) or part not in model.model_fields:
            return None
        ann = model.model_fields[part].annotation
        model = ann
    return ann


def parse_service_config(data: dict[str, Any], source: str = "<service config>") -> ServiceConfig:
    """Validate a configuration given as a dict (the parsed TOML); ConfigError names the dotted key."""
    try:
        cfg = ServiceConfig.model_validate(data)
    except ValidationError as e:
        raise _format(source, e) from None
    # the core objects check themselves too; a value the schema let through must not fail later
    try:
        cfg.to_pipeline_config()
        cfg.to_controller_params()
    except ValueError as e:
        raise ConfigError(f"{source}: {e}") from None
    return cfg


def parse_override(text: str) -> tuple[list[str], Any]:
    """``key.sub=value`` -> (["key", "sub"], value); the value is a TOML value or else a bare string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    parts = key.split(".")
    if not sep or not all(parts):
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE with a dotted key, e.g. control.rate_hz=100")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    if _field_model(parts) is None:
        raise ConfigError(f"--set {text!r}: {key}: unknown key")
    return parts, value


def apply_overrides(data: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """A copy of ``data`` with each ``key=value`` set (dotted keys create their tables)."""
    out = _deepcopy(data)
    for text in overrides:
        parts, value = parse_override(text)
        node = out
        for i, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"--set {text!r}: {'.'.join(parts[:i + 1])} is not a table")
            node = child
        node[parts[-1]] = value
    return out


def _deepcopy(d: dict[str, Any]) -> dict[str, Any]:
    return {k: _deepcopy(v) if isinstance(v, dict) else v for k, v in d.items()}


def load_service_config(path: Path | None, overrides: Sequence[str] = ()) -> ServiceConfig:
    """Read ``path`` (None: the defaults), apply ``--set`` overrides, validate, and check the files it
    names (the vehicle file is loaded and validated, the signing key must exist)."""
    data: dict[str, Any] = {}
    source = "<defaults>"
    if path is not None:
        source = str(path)
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except OSError as e:
            raise ConfigError(f"{path}: cannot read: {e}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(f"{path}: not valid TOML: {e}") from None
        base = Path(path).resolve().parent
        for section, key in _PATH_KEYS:
            sect = data.get(section)
            value = sect.get(key) if isinstance(sect, dict) else None
            if isinstance(sect, dict) and isinstance(value, str) and value.strip() and not Path(value).is_absolute():
                sect[key] = str(base / value)
    if overrides:
        source += " with --set " + " ".join(overrides)
        data = apply_overrides(data, overrides)
    cfg = parse_service_config(data, source)
    try:
        cfg.vehicle_params()
    except FileNotFoundError as e:
        key = "vehicle.file" if cfg.vehicle.file is not None else "vehicle.name"
        raise ConfigError(f"{source}: {key}: {e}") from None
    except ConfigError as e:
        key = "vehicle.file" if cfg.vehicle.file is not None else "vehicle.name"
        raise ConfigError(f"{source}: {key}: the vehicle file is invalid: {e}") from None
    if not _KEY_CHUNK_RE.match(cfg.vehicle_settings().vehicle_id):
        raise ConfigError(f"{source}: vehicle.vehicle_id: the vehicle's name {cfg.vehicle.label!r} cannot be "
                          "part of a Zenoh key; set vehicle_id (letters, digits, '-', '_')")
    key_file = cfg.link.signing_key_file
    if key_file is not None and not key_file.is_file():
        raise ConfigError(f"{source}: link.signing_key_file: no such file: {key_file}")
    zenoh_file = cfg.zenoh.config_file
    if zenoh_file is not None and not zenoh_file.is_file():
        raise ConfigError(f"{source}: zenoh.config_file: no such file: {zenoh_file}")
    return cfg
