"""Supervision events: frozen records with frames in their field names.

Serialised with :func:`event_to_dict` (JSON-ready, schema ``"v": 1``, documented
in docs/EVENTS.md) for the journal, ``events.jsonl`` and the Zenoh bus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import Enum
from typing import Any

from companion.core.estimation.outputs import CalibrationEvent
from companion.core.frames import Vec3

EVENT_SCHEMA_VERSION = 1


class EventType(Enum):
    COLLISION = "collision"
    CONTACT_START = "contact"
    CONTACT_END = "contact_end"
    TAKEOFF = "takeoff"
    LANDING = "landing"
    FAULT = "fault"
    # the daemon's own (docs/EVENTS.md): what the companion did and what happened to the link
    REFLEX = "reflex"
    REFLEX_END = "reflex_end"
    MODE_CHANGE = "mode_change"
    LINK = "link"
    CALIBRATION = "calibration"


class SurfaceClass(Enum):
    RIGID = "rigid"
    COMPLIANT = "compliant"
    SOFT = "soft"
    UNKNOWN = "unknown"


class FaultKind(Enum):
    LANDING_INCONSISTENT = "landing_inconsistent"  # the wrench on the ground is not that of resting on it
    ISOLATION_FAILED = "isolation_failed"  # the line of action misses the hull
    STALE_INPUT = "stale_input"
    BAD_INPUT = "bad_input"
    AUTOPILOT_REBOOT = "autopilot_reboot"  # the autopilot's clock went back: everything was reset
    STREAM_RATE_LOW = "stream_rate_low"  # a requested stream arrives well below its rate (or not at all)
    COMMAND_FAILED = "command_failed"  # a command to the autopilot was refused or never acknowledged
    UNSAFE_SETPOINT = "unsafe_setpoint"  # a setpoint failed the encoder's checks and was not sent
    STUCK_INPUT = "stuck_input"  # the IMU repeats the same values (a frozen sensor or driver)
    INPUT_RECOVERED = "input_recovered"  # good input again after a stale / stuck / bad-input fault
    LOOP_STALL = "loop_stall"  # the daemon's event loop woke late (a blocking call, CPU starvation)


@dataclass(frozen=True, slots=True)
class SupervisorSettings:
    """The settings that produced an event (carried by every event)."""

    f_c_n: tuple[float, float, float]
    k_detect_rad_s: float
    k_baseline_rad_s: float
    f_contact_n: float
    isolation_window_s: float


@dataclass(frozen=True, slots=True)
class CollisionEvent:
    t_s: float  # vehicle time of detection (the IMU sample whose signal crossed f_c)
    t_onset_s: float  # first IMU sample of the impact (may precede detection by one sample)
    force_ned: Vec3  # mean collision force over the first impact sample, N (baseline removed)
    torque_ned: Vec3  # N m
    impulse_ned: Vec3  # collision impulse over the isolation window, N s
    contact_point_b: Vec3  # where the line of action enters the hull, body axes, m
    plane_point_ned: Vec3  # that point in NED, m
    plane_normal_ned: Vec3  # unit, out of the surface (the direction of the collision force)
    confidence: float  # 0..1
    surface_class: SurfaceClass
    surface_stiffness_n_m15: float  # fitted Hunt-Crossley stiffness (nan if not fitted)
    restitution: float  # estimated coefficient of restitution (nan without velocity)
    approach_speed_m_s: float  # normal approach speed before the impact (nan without velocity)
    pulse_duration_s: float
    hull_miss_m: float  # 0 when the line of action meets the hull
    detection_signal_n: float  # peak band-passed force at detection
    settings: SupervisorSettings
    # the normal's honesty (docs/THEORY.md, "Frictional impacts"): plane_normal_ned is the impulse direction,
    # which friction tilts by up to atan(mu) off the true normal; these bound how far
    normal_uncertainty_deg: float = math.nan  # the true normal lies within this angle of plane_normal_ned
    impulse_direction_ned: Vec3 = (math.nan, math.nan, math.nan)
    friction_angle_deg: float = math.nan  # angle between the impulse and plane_normal_ned (0: the impulse's)
    friction_angle_max_deg: float = math.nan  # the largest tilt of an admissible normal from the impulse
    slip_speed_m_s: float = math.nan  # the contact point's pre-impact speed across the impulse (nan: no velocity)
    friction_regime: str = "unknown"  # none (friction_max 0) | unknown (no velocity: the cone) | bounded | sticking
    type: EventType = EventType.COLLISION


@dataclass(frozen=True, slots=True)
class ContactEvent:
    """A sustained contact (a push, a lean on a surface): start (``type=CONTACT_START``) or end."""

    t_s: float
    force_ned: Vec3  # this contact's own force (low-passed, the wind's and the other open contacts' removed), N
    torque_ned: Vec3  # this contact's own torque, N m
    contact_point_b: Vec3 | None
    duration_s: float  # 0 at the start
    settings: SupervisorSettings
    type: EventType = EventType.CONTACT_START
    contact_id: int = 0  # numbers the contacts of a supervisor's life from 1; a start and its end share it
    open_contacts: int = 0  # contacts open after this event (a start on top of a sustained contact: >= 2)
    aero_force_ned: Vec3 = (0.0, 0.0, 0.0)  # the aerodynamic force estimate at the event, N (not in force_ned)


@dataclass(frozen=True, slots=True)
class TakeoffEvent:
    t_s: float  # when the ground stopped carrying the weight
    t_detected_s: float  # when the take-off was confirmed
    settings: SupervisorSettings
    type: EventType = EventType.TAKEOFF


@dataclass(frozen=True, slots=True)
class LandingEvent:
    t_s: float  # touchdown (first ground reaction)
    t_detected_s: float  # when the landing was confirmed
    consistent: bool  # the wrench is that of resting on level ground (vertical, balanced)
    ground_force_ned: Vec3  # N, at confirmation
    tilt_deg: float
    settings: SupervisorSettings
    type: EventType = EventType.LANDING


@dataclass(frozen=True, slots=True)
class FaultEvent:
    t_s: float
    fault: FaultKind
    detail: str
    type: EventType = EventType.FAULT


@dataclass(frozen=True, slots=True)
class ReflexEvent:
    """The companion took over after a collision (``REFLEX``) or its reflex ended (``REFLEX_END``)."""

    t_s: float
    reaction: str  # none | stop | bounce | admittance | impedance
    state: str  # the controller state entered (reflex, stabilised, hold, monitor, ...)
    reason: str  # collision, second_collision, settled, reflex_timeout, ...
    pos_ned: Vec3  # where the vehicle was, m
    type: EventType = EventType.REFLEX


@dataclass(frozen=True, slots=True)
class ModeChangeEvent:
    """The autopilot's flight mode or armed state changed (whoever changed it)."""

    t_s: float
    old_mode: str  # AutopilotMode values (docs/EVENTS.md)
    new_mode: str
    armed: bool
    custom_mode: int  # the autopilot's own number
    by_companion: bool  # the companion asked for this change
    type: EventType = EventType.MODE_CHANGE


@dataclass(frozen=True, slots=True)
class LinkEvent:
    """The link or the autopilot came or went (``what``: autopilot_found, autopilot_lost, link_lost, link_up)."""

    t_s: float
    what: str
    detail: str
    type: EventType = EventType.LINK


Event = (CollisionEvent | ContactEvent | TakeoffEvent | LandingEvent | FaultEvent | ReflexEvent | ModeChangeEvent
         | LinkEvent)


def _plain(v: Any) -> Any:
    if isinstance(v, Enum):
        return v.value
    if isinstance(v, float):
        return None if not math.isfinite(v) else float(f"{v:.9g}")
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    if hasattr(v, "__dataclass_fields__"):
        return {f.name: _plain(getattr(v, f.name)) for f in fields(v)}
    return v


def event_to_dict(ev: Event | CalibrationEvent) -> dict[str, Any]:
    """JSON-ready dict: ``v``, ``type`` first, non-finite floats as null (the estimator's
    :class:`CalibrationEvent` is type ``calibration``)."""
    etype = ev.type if not isinstance(ev, CalibrationEvent) else EventType.CALIBRATION
    d: dict[str, Any] = {"v": EVENT_SCHEMA_VERSION, "type": etype.value}
    for f in fields(ev):
        if f.name != "type":
            d[f.name] = _plain(getattr(ev, f.name))
    return d
