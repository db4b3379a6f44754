"""The flight phase from the wrench alone: take-off and landing, with the ground height.

On the ground the estimated external force holds the weight up (``-f_z ~ m g``). A take-off is
the ground's load falling below ``takeoff_load_frac`` of the weight for ``takeoff_confirm_s``
(and, with a position, a climb of ``takeoff_climb_m``); a touchdown is an upward reaction near
the ground (within ``ground_gate_m`` of the take-off height), mostly vertical; a landing is a
touchdown confirmed for ``landing_confirm_s`` with the vehicle still and the slow force still
carrying the load, checked for consistency (lateral force and tilt). Near the ground an upward
reaction is never a collision: the supervisor gates detection with :meth:`PhaseTracker.ground_reaction`.
"""

from __future__ import annotations

import logging
import math
from enum import Enum

from companion.core.frames import Quat, Vec3, rot_f
from companion.core.supervision.events import (
    Event,
    FaultEvent,
    FaultKind,
    LandingEvent,
    SupervisorSettings,
    TakeoffEvent,
)

log = logging.getLogger(__name__)

INITIAL_LANDED_LOAD_FRAC = 0.5  # of the weight, after the warm-up: the vehicle starts on the ground
RELOAD_FACTOR = 2.0  # x takeoff_load_frac: the ground carries the vehicle again (a lift-off that did not happen)
TOUCHDOWN_LATERAL_RATIO = 0.5  # a touchdown's reaction is mostly vertical: |f_h| below this x the load
LANDING_STILL_SPEED_M_S = 0.2  # vertical speed below which a touchdown may be confirmed
# Resting-height tracking on the ground: a first-order low-pass of the position's z with this time constant.
# It was tuned as a per-sample filter (0.99 z + 0.01 z_new) at the 1 kHz IMU rate: the same time constant
# (-1 ms / ln 0.99 = 99.5 ms) keeps that behaviour at 1 kHz and makes it the same in seconds at other rates.
GROUND_HEIGHT_TAU_S = 1e-3 / -math.log(0.99)
# This far above where it was last found resting, a vehicle the ground still seems to carry is flying: its
# thrust model is wrong by more than the take-off load fraction of the weight (the estimate shows a standing
# upward force; docs/ESTIMATION.md, "Thrust model learned in flight"). The ground cannot hold it up from there;
# the rule needs the apparent load below INITIAL_LANDED_LOAD_FRAC (the rotors carry some of the weight).
TAKEOFF_CERTAIN_CLIMB_M = 0.5


class FlightPhase(Enum):
    UNKNOWN = 0
    LANDED = 1
    AIRBORNE = 2


class PhaseTracker:
    """UNKNOWN -> LANDED | AIRBORNE, then take-offs and landings; the ground height for the gate."""

    def __init__(self, weight_n: float, settings: SupervisorSettings, *, takeoff_load_frac: float,
                 takeoff_confirm_s: float, takeoff_climb_m: float, landing_load_frac: float,
                 landing_confirm_s: float, landing_retouch_s: float, ground_gate_m: float,
                 default_ground_z_ned_m: float, landing_max_tilt_deg: float, landing_max_lateral_frac: float) -> None:
        self.mg = weight_n
        self.settings = settings
        self.takeoff_load_frac = takeoff_load_frac
        self.takeoff_confirm_s = takeoff_confirm_s
        self.takeoff_climb_m = takeoff_climb_m
        self.landing_load_frac = landing_load_frac
        self.landing_confirm_s = landing_confirm_s
        self.landing_retouch_s = landing_retouch_s
        self.ground_gate_m = ground_gate_m
        self.default_ground_z_ned_m = default_ground_z_ned_m
        self.landing_max_tilt_deg = landing_max_tilt_deg
        self.landing_max_lateral_frac = landing_max_lateral_frac
        self.reset()

    def reset(self) -> None:
        self.phase = FlightPhase.UNKNOWN
        self.z_ground: float | None = None  # resting height (NED z, m); None: never seen landed
        self.z_rest: float | None = None  # where it was last found resting (set once per landing, not tracked)
        self._takeoff_t = -1.0
        self._touch_t = -1.0
        self._touch_last_loaded = -1.0
        self._dt_alpha = math.nan
        self._alpha_ground = 0.0
        # the position's z low-passed (GROUND_HEIGHT_TAU_S) on the ground and in a touchdown: a take-off's climb
        # and the resting height are judged on it, not on one sample of a noisy estimate (cm of noise)
        self._z_lp: float | None = None
        self._z_t = -math.inf
        self._z_dt = math.nan
        self._z_alpha = 0.0

    def _track_z(self, t_s: float, pos_ned: Vec3 | None) -> None:
        if pos_ned is None:
            return
        dt_s = t_s - self._z_t
        self._z_t = t_s
        if self._z_lp is None:
            self._z_lp = pos_ned[2]
            return
        if not 0.0 < dt_s < math.inf:
            return
        if dt_s != self._z_dt:
            self._z_dt = dt_s
            self._z_alpha = -math.expm1(-dt_s / GROUND_HEIGHT_TAU_S)
        self._z_lp += self._z_alpha * (pos_ned[2] - self._z_lp)

    def initial(self, f_det_ned: Vec3, pos_ned: Vec3 | None) -> None:
        """After the warm-up: landed if the ground holds the weight up, else airborne."""
        if -f_det_ned[2] > INITIAL_LANDED_LOAD_FRAC * self.mg:
            self.phase = FlightPhase.LANDED
            if pos_ned is not None:
                self.z_ground = self.z_rest = self._z_lp = pos_ned[2]
        else:
            self.phase = FlightPhase.AIRBORNE

    # --------------------------------------------------------------- landed
    def step_landed(self, t_s: float, dt_s: float, f_det_ned: Vec3, pos_ned: Vec3 | None) -> TakeoffEvent | None:
        """One sample on the ground; the TakeoffEvent when the take-off is confirmed (then AIRBORNE)."""
        load = -f_det_ned[2]
        self._track_z(t_s, pos_ned)
        if pos_ned is not None:
            if self.z_rest is None:
                self.z_rest = pos_ned[2]
            elif self.z_rest - pos_ned[2] > TAKEOFF_CERTAIN_CLIMB_M and load < INITIAL_LANDED_LOAD_FRAC * self.mg:
                # (a hand carrying a disarmed vehicle holds all its weight: not this)
                log.warning("t=%.3f take-off found by height: %.2f m up with the ground still carrying %.0f %% of "
                            "the weight (a wrong thrust model?)", t_s, self.z_rest - pos_ned[2],
                            100.0 * load / self.mg)
                t0 = self._takeoff_t if self._takeoff_t >= 0.0 else t_s
                self.phase = FlightPhase.AIRBORNE
                self._takeoff_t = -1.0
                self._touch_t = -1.0
                return TakeoffEvent(t0, t_s, self.settings)
        if load < self.takeoff_load_frac * self.mg:
            if self._takeoff_t < 0.0:
                self._takeoff_t = t_s
            climbed = True
            if self._z_lp is not None and self.z_ground is not None:
                climbed = self.z_ground - self._z_lp > self.takeoff_climb_m
            if t_s - self._takeoff_t >= self.takeoff_confirm_s and climbed:
                ev = TakeoffEvent(self._takeoff_t, t_s, self.settings)
                log.info("t=%.3f take-off (lift-off at %.3f)", t_s, self._takeoff_t)
                self.phase = FlightPhase.AIRBORNE
                self._takeoff_t = -1.0
                self._touch_t = -1.0
                return ev
        elif load > RELOAD_FACTOR * self.takeoff_load_frac * self.mg:
            self._takeoff_t = -1.0
            if pos_ned is not None:
                # track the resting height (the take-off reference for the ground gate)
                if self.z_ground is None:
                    self.z_ground = pos_ned[2]
                else:
                    if dt_s != self._dt_alpha:
                        self._dt_alpha = dt_s
                        self._alpha_ground = -math.expm1(-dt_s / GROUND_HEIGHT_TAU_S)
                    a = self._alpha_ground
                    self.z_ground = (1.0 - a) * self.z_ground + a * pos_ned[2]
        return None

    # ------------------------------------------------------------- airborne
    def near_ground(self, pos_ned: Vec3 | None) -> bool:
        if pos_ned is None:
            return True  # without a position, an upward reaction is taken for the ground
        # never seen landed: the local frame's origin is on the ground, as autopilots set it at boot
        z_ground = self.z_ground if self.z_ground is not None else self.default_ground_z_ned_m
        return pos_ned[2] > z_ground - self.ground_gate_m

    def ground_reaction(self, f_det_ned: Vec3, pos_ned: Vec3 | None) -> bool:
        """An airborne sample's force is the ground's (a touchdown), never a collision."""
        load = -f_det_ned[2]
        return (self.near_ground(pos_ned) and load > self.landing_load_frac * self.mg
                and math.hypot(f_det_ned[0], f_det_ned[1]) < TOUCHDOWN_LATERAL_RATIO * load)

    def touchdown(self, t_s: float, impact_onset_s: float | None, f_slow_ned: Vec3, vel_ned: Vec3 | None,
                  q_ned_b: Quat, pos_ned: Vec3 | None, out: list[Event]) -> bool:
        """A ground-reaction sample (:meth:`ground_reaction`); True when it confirms the landing (then LANDED:
        the LandingEvent, and a FaultEvent if inconsistent, are appended to ``out``).

        ``impact_onset_s``: an impact being measured began then (the touchdown began with it)."""
        if self._touch_t < 0.0 or t_s - self._touch_last_loaded > self.landing_retouch_s:
            self._touch_t = t_s if impact_onset_s is None else min(t_s, impact_onset_s)
            self._z_lp = None  # the height is tracked from this touchdown on
        self._touch_last_loaded = t_s
        self._track_z(t_s, pos_ned)
        slow_load = -f_slow_ned[2]
        still = vel_ned is None or abs(vel_ned[2]) < LANDING_STILL_SPEED_M_S
        if not (t_s - self._touch_t >= self.landing_confirm_s and still
                and slow_load > self.landing_load_frac * self.mg):
            return False
        fh = math.hypot(f_slow_ned[0], f_slow_ned[1])
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, rot_f(q_ned_b)[8]))))
        consistent = fh < self.landing_max_lateral_frac * slow_load and tilt < self.landing_max_tilt_deg
        out.append(LandingEvent(self._touch_t, t_s, consistent, f_slow_ned, tilt, self.settings))
        if not consistent:
            out.append(FaultEvent(t_s, FaultKind.LANDING_INCONSISTENT,
                                  f"lateral force {fh:.2f} N vs load {slow_load:.2f} N, tilt {tilt:.1f} deg"))
        log.info("t=%.3f landing (touchdown at %.3f), consistent=%s", t_s, self._touch_t, consistent)
        self.phase = FlightPhase.LANDED
        self._touch_t = -1.0
        z = self._z_lp if self._z_lp is not None else (None if pos_ned is None else pos_ned[2])
        if z is not None:
            self.z_ground = self.z_rest = z
        return True
