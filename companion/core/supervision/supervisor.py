"""The collision supervisor: detection (18), isolation (19), classification,
take-off/landing detection and sustained contacts, one IMU sample at a time.

Input: the *per-sample* external wrench (the hybrid estimator run with a gain so
high that each step returns the mean wrench over its sample interval, see
``companion.core.estimation``), the attitude it used, and the autopilot's local
position/velocity when available. The supervisor does its own filtering so that
force and torque always see the SAME dynamics (docs/THEORY.md, "Collision isolation").

One unit per concern, composed here in a fixed order per sample:

- :class:`~companion.core.supervision.filters.WrenchFilters`: detection, baseline and contact low-passes;
- :class:`~companion.core.supervision.phase.PhaseTracker`: take-off / landing and the ground gate (a
  ground reaction near the ground is a touchdown, never a collision);
- :class:`~companion.core.supervision.detection.CollisionDetector`: (18) with hysteresis and re-arm;
- :class:`~companion.core.supervision.impact.ImpactTracker`: the isolation window, (19), the
  :class:`Detection` for reflexes, then the pulse and the classified :class:`CollisionEvent`;
- :class:`~companion.core.supervision.aero.AeroEstimator`: the online wind and the aerodynamic force;
- :class:`~companion.core.supervision.contacts.ContactTracker`: sustained contacts apart from the wind,
  overlapping ones each its own;
- :class:`~companion.core.supervision.contact_map.ContactMap`: every located collision's plane.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from companion.core.frames import Mat3, Quat, Vec3, rot_f
from companion.core.supervision.aero import AeroEstimator
from companion.core.supervision.contact_map import ContactMap
from companion.core.supervision.contacts import SETTLE_TIME_CONSTANTS, ContactTracker
from companion.core.supervision.detection import CollisionDetector, threshold_ratio
from companion.core.supervision.events import Event, EventType, FaultEvent, FaultKind, SupervisorSettings
from companion.core.supervision.filters import WrenchFilters
from companion.core.supervision.friction_normal import MU_MAX_DEFAULT
from companion.core.supervision.impact import IMPACT_TAIL_TIME_CONSTANTS, Detection, ImpactTracker, RawSample
from companion.core.supervision.phase import FlightPhase, PhaseTracker
from companion.core.supervision.thresholds import NoiseTracker, vehicle_thresholds
from companion.core.vehicle import VehicleParams

log = logging.getLogger(__name__)

MIN_RIM_RADIUS_M = 0.05  # a hull smaller than this (or none) is taken as this wide for the contact torque bar
POSITION_MAX_EXTRAPOLATION_S = 0.5  # a position older than this is used as it is, not moved by its velocity
_IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)
FRICTION_MAX_LIMIT = 2.0  # the simulator's and any plausible bumper's Coulomb coefficient stays below this


@dataclass(frozen=True, slots=True)
class SupervisorParams:
    f_c_n: tuple[float, float, float] = (0.6, 0.6, 0.6)  # paper: 0.6 N
    k_detect_rad_s: float = 100.0  # the estimate the detector looks at (paper Fig. 12 used K_I^f = 50)
    k_baseline_rad_s: float = 20.0  # high-pass corner: a push slower than f_c * K_base N/s is a contact
    rearm_s: float = 0.05
    freeze_max_s: float = 0.15  # the baseline stays frozen at most this long after a detection
    retrigger_ratio: float = math.inf  # without re-arming, a new impact must exceed this multiple of f_c (off)
    # the impulse is summed from the impact's first sample to the one after detection (the gyro's
    # interval average spreads the momentum jump over two samples); longer windows collect drag and
    # control-model error with it
    isolation_window_s: float = 0.001
    pulse_window_max_s: float = 0.2
    f_contact_n: float = 0.4  # sustained contact threshold on |f| low-passed at k_contact
    k_contact_rad_s: float = 5.0
    contact_on_s: float = 0.25
    contact_off_s: float = 0.25
    # wind is not touch (aero.py, contacts.py): the wind estimate follows the slow force on quiet samples with
    # this time constant; a contact must stand out of the residual's measured spread by contact_sigma_ratio
    wind_track_tau_s: float = 0.5
    wind_lag_s: float = 0.5  # the residual is taken against the wind estimate of this long before
    wind_spread_tau_s: float = 30.0
    max_wind_m_s: float = 25.0
    contact_sigma_ratio: float = 5.0
    contact_level_tau_s: float = 1.0  # an open contact's force level follows a slowly changing push
    # where the force acts (contacts.py): a torque residual of f_contact_n at this fraction of the hull's rim
    # radius (the contact points' largest horizontal distance from the centre of mass) is at the contact bar
    contact_lever_frac: float = 0.5
    takeoff_load_frac: float = 0.1  # ground carries less than this fraction of the weight: lifted off
    takeoff_confirm_s: float = 0.05
    takeoff_climb_m: float = 0.03
    landing_load_frac: float = 0.1  # ground carries more than this: touched down
    landing_confirm_s: float = 0.1
    landing_retouch_s: float = 0.5  # bounces within this keep the first touchdown time
    ground_gate_m: float = 0.3  # within this of the take-off height, an upward reaction is the ground
    default_ground_z_ned_m: float = 0.0  # ground height before the vehicle has been seen landed
    landing_max_tilt_deg: float = 15.0
    landing_max_lateral_frac: float = 0.25
    warmup_s: float = 0.05
    # thresholds that follow the vehicle (thresholds.py): f_c and f_contact at least these fractions of the
    # weight; f_c at least collision_noise_ratio x the RMS of the band-passed force in quiet flight
    collision_weight_frac: float = 0.03
    contact_weight_frac: float = 0.02
    collision_noise_ratio: float = 5.0
    noise_tau_s: float = 10.0
    # the highest Coulomb coefficient of the surfaces expected: an impact's normal is stated within the
    # friction cone atan(friction_max), narrowed by the contact point's approach and rebound
    # (friction_normal.py); 0 takes every impact for frictionless (the paper's model: the normal is the
    # impulse direction)
    friction_max: float = MU_MAX_DEFAULT

    def __post_init__(self) -> None:
        if not self.retrigger_ratio >= 1.0:
            raise ValueError(f"SupervisorParams.retrigger_ratio must be >= 1, got {self.retrigger_ratio!r}")
        for name in ("k_detect_rad_s", "k_baseline_rad_s", "rearm_s", "isolation_window_s", "f_contact_n",
                     "k_contact_rad_s", "contact_on_s", "contact_off_s", "takeoff_confirm_s",
                     "landing_confirm_s", "ground_gate_m", "pulse_window_max_s", "freeze_max_s", "wind_track_tau_s",
                     "wind_lag_s", "wind_spread_tau_s", "max_wind_m_s", "contact_sigma_ratio", "contact_level_tau_s",
                     "contact_lever_frac"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"SupervisorParams.{name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.friction_max) and 0.0 <= self.friction_max <= FRICTION_MAX_LIMIT):
            raise ValueError(f"SupervisorParams.friction_max must be in [0, {FRICTION_MAX_LIMIT}], "
                             f"got {self.friction_max!r}")
        if len(self.f_c_n) != 3 or not all(math.isfinite(x) and x > 0 for x in self.f_c_n):
            raise ValueError(f"SupervisorParams.f_c_n must be three finite numbers > 0, got {self.f_c_n!r}")
        if self.k_baseline_rad_s >= self.k_detect_rad_s:
            raise ValueError("SupervisorParams.k_baseline_rad_s must be below k_detect_rad_s")
        for name in ("collision_weight_frac", "contact_weight_frac"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0.0 <= v < 1.0):
                raise ValueError(f"SupervisorParams.{name} must be a fraction of the weight in [0, 1), got {v!r}")
        for name in ("collision_noise_ratio", "noise_tau_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"SupervisorParams.{name} must be a finite number > 0, got {v!r}")



def rim_radius_m(vehicle: VehicleParams) -> float:
    """The hull's rim radius: the largest horizontal distance of a contact point from the centre of mass, m
    (at least ``MIN_RIM_RADIUS_M``)."""
    pts = vehicle.contact_points_b
    r = max((math.hypot(float(x[0]), float(x[1])) for x in pts), default=0.0)
    return max(r, MIN_RIM_RADIUS_M)


class Supervisor:
    def __init__(self, vehicle: VehicleParams, params: SupervisorParams | None = None,
                 contact_map: ContactMap | None = None) -> None:
        self.vehicle = vehicle
        p = self.p = params or SupervisorParams()
        self.map = contact_map if contact_map is not None else ContactMap()
        # the thresholds in force: the configured ones raised to the vehicle's weight fractions
        self.f_c_n, self.f_contact_n = vehicle_thresholds(vehicle.weight_n, p.f_c_n, p.f_contact_n,
                                                          p.collision_weight_frac, p.contact_weight_frac)
        self.noise = NoiseTracker(self.f_c_n, p.collision_noise_ratio, p.noise_tau_s)
        self.settings = SupervisorSettings(self.f_c_n, p.k_detect_rad_s, p.k_baseline_rad_s, self.f_contact_n,
                                           p.isolation_window_s)
        self.mg = vehicle.weight_n
        self.filters = WrenchFilters(p.k_detect_rad_s, p.k_baseline_rad_s, p.k_contact_rad_s, p.freeze_max_s)
        self.phases = PhaseTracker(
            self.mg, self.settings, takeoff_load_frac=p.takeoff_load_frac, takeoff_confirm_s=p.takeoff_confirm_s,
            takeoff_climb_m=p.takeoff_climb_m, landing_load_frac=p.landing_load_frac,
            landing_confirm_s=p.landing_confirm_s, landing_retouch_s=p.landing_retouch_s,
            ground_gate_m=p.ground_gate_m, default_ground_z_ned_m=p.default_ground_z_ned_m,
            landing_max_tilt_deg=p.landing_max_tilt_deg, landing_max_lateral_frac=p.landing_max_lateral_frac)
        self.detector = CollisionDetector(p.rearm_s, p.retrigger_ratio)
        self.impacts = ImpactTracker(vehicle, self.f_c_n, p.isolation_window_s, p.pulse_window_max_s, self.settings,
                                     p.friction_max)
        self.contacts = ContactTracker(vehicle.hull, self.settings, f_contact_n=self.f_contact_n,
                                       contact_on_s=p.contact_on_s, contact_off_s=p.contact_off_s,
                                       sigma_ratio=p.contact_sigma_ratio, level_tau_s=p.contact_level_tau_s,
                                       lever_m=p.contact_lever_frac * rim_radius_m(vehicle),
                                       settle_s=SETTLE_TIME_CONSTANTS / p.k_contact_rad_s)
        d = vehicle.drag_lin_b
        self.aero = AeroEstimator((float(d[0]), float(d[1]), float(d[2])), k_slow_rad_s=p.k_contact_rad_s,
                                  track_tau_s=p.wind_track_tau_s, spread_tau_s=p.wind_spread_tau_s,
                                  max_wind_m_s=p.max_wind_m_s, lag_s=p.wind_lag_s)
        self._impact_tail_s = IMPACT_TAIL_TIME_CONSTANTS / p.k_detect_rad_s
        self.counters = {t: 0 for t in EventType}
        self.reset()

    def reset(self) -> None:
        self._t0 = math.nan
        self._t_prev = math.nan
        self._started = False
        self._prev_raw: RawSample | None = None
        self._prev_rot: Mat3 | None = None  # rot_f of the previous sample's attitude, when the caller had it
        self.filters.reset()
        self.phases.reset()
        self.detector.reset()
        self.impacts.reset()
        self.contacts.reset()
        self.aero.reset()
        self._model_changing = False

    def drain_detections(self) -> list[Detection]:
        return self.impacts.drain_detections()

    def thrust_model_changing(self) -> bool:
        """A learned thrust model is about to be applied: the per-sample force steps by the bias it removes,
        which is no force. Neither collisions nor contacts are evaluated until :meth:`thrust_model_changed`.
        False (and nothing changes) while an impact is being measured: apply it later."""
        if self.impacts.impact is not None:
            return False
        self._model_changing = True
        return True

    def thrust_model_changed(self) -> None:
        """The per-sample force's thrust model changed (a learned model applied, docs/ESTIMATION.md): the slow
        states restart from the detection filter's force, as after a take-off, so the disappearance of the
        bias it removed is not taken for a force (call once the detection filter has settled on the new one)."""
        self.filters.restart_from_detection()
        self.aero.restart()
        self._model_changing = False

    # --------------------------------------------------------------- main step
    def step(self, t_s: float, dt_s: float, force_ned: Vec3, torque_b: Vec3, q_ned_b: Quat,
             pos_ned: Vec3 | None = None, vel_ned: Vec3 | None = None, pos_t_s: float | None = None,
             rot_ned_b: Mat3 | None = None) -> list[Event]:
        """One IMU sample of per-sample mean external wrench. Returns the events it completes.

        ``pos_ned``/``vel_ned`` are the latest local position and velocity, taken at ``pos_t_s``
        (default ``t_s``); the position is extrapolated to the sample time with that velocity.
        ``rot_ned_b``: ``rot_f(q_ned_b)`` when the caller has it already (the pipeline's estimator does).
        """
        out: list[Event] = []
        isfinite = math.isfinite
        # a non-finite position or velocity (an autopilot whose position estimate is invalid) is no position.
        # (A finite sum means finite terms; a sum of huge finite values can overflow: look closer then.)
        if pos_ned is not None and not isfinite(pos_ned[0] + pos_ned[1] + pos_ned[2]) \
                and not all(isfinite(x) for x in pos_ned):
            pos_ned = None
        if vel_ned is not None and not isfinite(vel_ned[0] + vel_ned[1] + vel_ned[2]) \
                and not all(isfinite(x) for x in vel_ned):
            vel_ned = None
        if pos_t_s is not None and not isfinite(pos_t_s):
            pos_t_s = None
        if pos_ned is not None and vel_ned is not None and pos_t_s is not None:
            lag = t_s - pos_t_s
            if 0.0 < lag < POSITION_MAX_EXTRAPOLATION_S:
                pos_ned = (pos_ned[0] + vel_ned[0] * lag, pos_ned[1] + vel_ned[1] * lag, pos_ned[2] + vel_ned[2] * lag)
        fx, fy, fz = force_ned
        if not (isfinite(fx + fy + fz + torque_b[0] + torque_b[1] + torque_b[2] + q_ned_b[0] + q_ned_b[1]
                         + q_ned_b[2] + q_ned_b[3] + t_s + dt_s)
                or all(isfinite(v) for v in (*force_ned, *torque_b, *q_ned_b, t_s, dt_s))) or dt_s <= 0.0:
            out.append(FaultEvent(t_s if isfinite(t_s) else math.nan, FaultKind.BAD_INPUT,
                                  "non-finite wrench or dt <= 0: sample ignored"))
            self.counters[EventType.FAULT] += 1
            return out
        if isfinite(self._t_prev) and t_s <= self._t_prev:
            log.warning("supervisor: time went back (%.3f -> %.3f): reset", self._t_prev, t_s)
            self.reset()
        self._t_prev = t_s
        filters = self.filters
        if not self._started:
            self._started = True
            self._t0 = t_s
            filters.start(force_ned, torque_b)
        band = filters.update(t_s, dt_s, force_ned, torque_b)
        phases = self.phases
        if phases.phase is FlightPhase.UNKNOWN:
            if t_s - self._t0 >= self.p.warmup_s:
                phases.initial(filters.f_det, pos_ned)
        elif phases.phase is FlightPhase.LANDED:
            takeoff = phases.step_landed(t_s, dt_s, filters.f_det, pos_ned)
            if takeoff is not None:
                out.append(takeoff)
                self.detector.armed = True
                filters.unfreeze()
                # the ground's load is gone: restart the detection and contact filters from here, so
                # its disappearance is not taken for a force
                filters.restart_from_detection()
                self.aero.restart()
        else:
            self._step_airborne(t_s, dt_s, force_ned, torque_b, q_ned_b, pos_ned, vel_ned, band, out)
        self._prev_raw = (t_s, force_ned, torque_b, q_ned_b)
        self._prev_rot = rot_ned_b
        self.impacts.note(t_s, q_ned_b, vel_ned, pos_t_s if vel_ned is not None else None)
        for ev in out:
            self.counters[ev.type] += 1
        return out

    def _step_airborne(self, t_s: float, dt_s: float, f_ned: Vec3, m_b: Vec3, q: Quat, pos: Vec3 | None,
                       vel: Vec3 | None, band: Vec3, out: list[Event]) -> None:
        filters = self.filters
        impacts = self.impacts
        # ---- touchdown / landing: a ground reaction is never a collision
        if self.phases.ground_reaction(filters.f_det, pos):
            onset = impacts.onset_s
            impacts.drop()
            filters.unfreeze()
            if self.phases.touchdown(t_s, onset, filters.f_slow, vel, q, pos, out):
                self.contacts.end(t_s, self._q_last(), out, self.aero.aero_force_ned)
            else:
                self.detector.on_ground_reaction()
            return
        if self._model_changing:
            return  # the force steps by a bias being removed (thrust_model_changing)
        # ---- collision detection (18), with hysteresis and re-arm
        f_c_n = self.noise.f_c_n  # f_c raised to the vehicle's weight and measured noise
        ratio = threshold_ratio(band, f_c_n)
        fb = filters.f_base
        fresh = threshold_ratio((f_ned[0] - fb[0], f_ned[1] - fb[1], f_ned[2] - fb[2]), f_c_n)
        # a new impact in the tail of the previous one ends it (split() is a no-op without an impact)
        ended = impacts.split(t_s, dt_s, fresh, out) if impacts.impact is not None else None
        if ended is not None and math.isfinite(ended.plane_point_ned[0]):
            self.map.add(ended.t_s, ended.plane_point_ned, ended.plane_normal_ned, ended.surface_class.value,
                         ended.normal_uncertainty_deg)
        if self.detector.update(t_s, ratio, impacts.impact is not None, fresh):
            sig = math.sqrt(band[0] ** 2 + band[1] ** 2 + band[2] ** 2)
            impacts.start(t_s, dt_s, q, pos, vel, sig, self._prev_raw, filters)
        if impacts.impact is not None:
            ev = impacts.measure(t_s, dt_s, f_ned, m_b, q, self._prev_raw[3] if self._prev_raw is not None else None,
                                 out)
            if ev is not None and math.isfinite(ev.plane_point_ned[0]):
                self.map.add(ev.t_s, ev.plane_point_ned, ev.plane_normal_ned, ev.surface_class.value,
                             ev.normal_uncertainty_deg)
        # ---- sustained contact, apart from the wind: only quiet samples teach the wind estimate
        q_last = self._q_last()
        rot_last = self._prev_rot  # the residual and the wind's learning share it
        if rot_last is None:
            rot_last = rot_f(q_last)
        aero = self.aero
        contacts = self.contacts
        f_slow = filters.f_slow
        m_slow = filters.m_slow
        r = aero.residual(t_s, dt_s, f_slow, q_last, vel, rot_ned_b=rot_last, m_slow_b=m_slow)
        was_open = contacts.in_contact
        if contacts.step(t_s, dt_s, r, aero.torque_residual_b, q_last, aero.spread_ned, aero.spread_m_z,
                         aero.aero_force_ned, out):
            if impacts.impact is None and not was_open:
                aero.learn(t_s, f_slow, q_last, r, contacts.scale_ned, rot_ned_b=rot_last, m_slow_b=m_slow,
                           scale_m=contacts.scale_m)
        elif not was_open:
            aero.hold(t_s)
        # ---- the detection signal's noise on samples no impact is being measured in (thresholds.py): disarmed
        # ones too (noise above the threshold keeps the detector from re-arming), in a contact too (the band-pass
        # does not see a slow force)
        if impacts.impact is None and t_s - impacts.last_detect_t_s >= self._impact_tail_s:
            self.noise.update(dt_s, band)  # (not an impact's decaying tail: impact.IMPACT_TAIL_TIME_CONSTANTS)

    def _q_last(self) -> Quat:
        """The previous sample's attitude (the slow wrench's last rotation)."""
        return self._prev_raw[3] if self._prev_raw is not None else _IDENTITY

    # ------------------------------------------------------------- queries
    @property
    def phase(self) -> FlightPhase:
        return self.phases.phase

    @property
    def landed(self) -> bool:
        return self.phases.phase is FlightPhase.LANDED

    @property
    def in_contact(self) -> bool:
        return self.contacts.in_contact

    @property
    def contact_pending(self) -> bool:
        """A deviation above the contact bar is being timed: a contact (or its end) may be confirmed shortly."""
        return self.contacts.pending

    @property
    def aero_force_ned(self) -> Vec3:
        """The aerodynamic force estimate (N, NED): drag on the air-relative velocity with the online wind."""
        return self.aero.aero_force_ned

    @property
    def wind_ned(self) -> Vec3:
        """The online wind estimate (m/s, NED; see aero.py)."""
        return self.aero.wind_ned

    @property
    def detection_signal_ned(self) -> Vec3:
        """The band-passed force ``LPF_det(f) - LPF_base(f)`` (N, NED) that (18) compares with ``f_c``."""
        return self.filters.band_passed_force_ned


__all__ = ["Detection", "FlightPhase", "Supervisor", "SupervisorParams"]
