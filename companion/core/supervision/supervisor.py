"""The collision supervisor: detection (18), isolation (19), classification,
take-off/landing detection and sustained contacts, one IMU sample at a time.

Input: the *per-sample* external wrench (the hybrid estimator run with a gain so
high that each step returns the mean wrench over its sample interval, see
``companion.core.estimation``), the attitude it used, and the autopilot's local
position/velocity when available. The supervisor does its own filtering so that
force and torque always see the SAME dynamics (MATH.md, "Collision isolation").

Detection, paper (18): per NED axis the band-passed force
``s_i = LPF_{K_det}(f_i) - LPF_{K_base}(f_i)`` (a high-pass at ``K_base`` of the
estimate filtered at ``K_det``) against ``f_c,i``. A slow push rises through a
plain threshold but not through this one (a ramp of ``r`` N/s gives about
``r / K_base``), which separates a contact from a collision. The baseline
freezes while an impact is being measured, so the impact's own force does not
leak into it. Hysteresis: re-armed once ``max_i |s_i| < f_c / 2`` for
``rearm_s``; impacts closer together than that are one collision.

Isolation: the collision impulse (force and torque, baseline removed) summed
over ``isolation_window_s`` in body axes, then (19) against the hull.
Flight phase gates everything: a ground reaction near the ground is a
touchdown, never a collision.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from companion.core.frames import Quat, Vec3, mat_t_vec_f, mat_vec_f, rot_f
from companion.core.supervision.classify import classify, pulse_features
from companion.core.supervision.contact_map import ContactMap
from companion.core.supervision.events import (
    CollisionEvent,
    ContactEvent,
    Event,
    EventType,
    FaultEvent,
    FaultKind,
    LandingEvent,
    SupervisorSettings,
    TakeoffEvent,
)
from companion.core.supervision.isolation import isolate
from companion.core.vehicle import VehicleParams

log = logging.getLogger(__name__)


class FlightPhase(Enum):
    UNKNOWN = 0
    LANDED = 1
    AIRBORNE = 2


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

    def __post_init__(self) -> None:
        if not self.retrigger_ratio >= 1.0:
            raise ValueError(f"SupervisorParams.retrigger_ratio must be >= 1, got {self.retrigger_ratio!r}")
        for name in ("k_detect_rad_s", "k_baseline_rad_s", "rearm_s", "isolation_window_s", "f_contact_n",
                     "k_contact_rad_s", "contact_on_s", "contact_off_s", "takeoff_confirm_s",
                     "landing_confirm_s", "ground_gate_m", "pulse_window_max_s", "freeze_max_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"SupervisorParams.{name} must be a finite number > 0, got {v!r}")
        if len(self.f_c_n) != 3 or not all(math.isfinite(x) and x > 0 for x in self.f_c_n):
            raise ValueError(f"SupervisorParams.f_c_n must be three finite numbers > 0, got {self.f_c_n!r}")
        if self.k_baseline_rad_s >= self.k_detect_rad_s:
            raise ValueError("SupervisorParams.k_baseline_rad_s must be below k_detect_rad_s")


@dataclass(frozen=True, slots=True)
class Detection:
    """A collision as soon as it is isolated (two IMU samples after onset), for reflexes; the
    CollisionEvent with the surface class follows when the force pulse has ended."""

    t_s: float
    plane_normal_ned: Vec3
    plane_point_ned: Vec3 | None
    contact_point_b: Vec3


@dataclass(slots=True)
class _Impact:
    """A collision being measured: the isolation window and the pulse for classification."""

    t_detect: float
    t_onset: float
    signal: float
    base_f_ned: Vec3
    base_m_b: Vec3
    imp_f_b: list[float]
    imp_m_b: list[float]
    imp_f_ned: list[float]
    first_f_ned: Vec3
    first_m_b: Vec3
    q: Quat
    pos_ned: Vec3 | None
    vel_ned: Vec3 | None
    window_end: float
    pulse: list[float]
    pulse_dir_ned: Vec3 | None
    pulse_end: float
    emitted: bool = False
    below_since: float = -1.0
    event_fields: dict | None = None


def _nlerp(a: Quat, b: Quat) -> Quat:
    """Normalised mid-way quaternion (same hemisphere)."""
    sgn = 1.0 if a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] >= 0.0 else -1.0
    w, x, y, z = a[0] + sgn * b[0], a[1] + sgn * b[1], a[2] + sgn * b[2], a[3] + sgn * b[3]
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


def _lp(x: Vec3, y: Vec3, a: float) -> Vec3:
    return (x[0] + a * (y[0] - x[0]), x[1] + a * (y[1] - x[1]), x[2] + a * (y[2] - x[2]))


class Supervisor:
    def __init__(self, vehicle: VehicleParams, params: SupervisorParams | None = None,
                 contact_map: ContactMap | None = None) -> None:
        self.vehicle = vehicle
        self.p = params or SupervisorParams()
        self.map = contact_map if contact_map is not None else ContactMap()
        self.settings = SupervisorSettings(self.p.f_c_n, self.p.k_detect_rad_s, self.p.k_baseline_rad_s,
                                           self.p.f_contact_n, self.p.isolation_window_s)
        self.mg = vehicle.weight_n
        inv = np.linalg.inv(vehicle.inertia_kg_m2)
        self._inertia_inv = [[float(inv[i, j]) for j in range(3)] for i in range(3)]
        self.counters = {t: 0 for t in EventType}
        self.reset()

    def reset(self) -> None:
        self.phase = FlightPhase.UNKNOWN
        self._t0 = math.nan
        self._t_prev = math.nan
        self._f_det: Vec3 = (0.0, 0.0, 0.0)
        self._f_base: Vec3 = (0.0, 0.0, 0.0)
        self._m_base: Vec3 = (0.0, 0.0, 0.0)
        self._f_slow: Vec3 = (0.0, 0.0, 0.0)
        self._m_slow: Vec3 = (0.0, 0.0, 0.0)
        z3: Vec3 = (0.0, 0.0, 0.0)
        self._base_hist: tuple[tuple[Vec3, Vec3], tuple[Vec3, Vec3]] = ((z3, z3), (z3, z3))
        self._started = False
        self._frozen_since = -1.0
        self._armed = True
        self._below_since = -1.0
        self._last_detect_t = -math.inf
        self._prev_raw: tuple[float, Vec3, Vec3, Quat] | None = None
        self._impact: _Impact | None = None
        self._z_ground: float | None = None
        self._takeoff_t = -1.0
        self._touch_t = -1.0
        self._touch_last_loaded = -1.0
        self._contact_on_since = -1.0
        self._contact_off_since = -1.0
        self._contact_start_t = -1.0
        self.in_contact = False
        self._detections: list[Detection] = []
        self._dt_alpha = math.nan  # the sample period self._alphas were computed for
        self._alphas = (0.0, 0.0, 0.0)  # 1 - e^{-K dt} of the detection, baseline and contact filters

    def drain_detections(self) -> list[Detection]:
        d, self._detections = self._detections, []
        return d

    # --------------------------------------------------------------- main step
    def step(self, t_s: float, dt_s: float, force_ned: Vec3, torque_b: Vec3, q_ned_b: Quat,
             pos_ned: Vec3 | None = None, vel_ned: Vec3 | None = None, pos_t_s: float | None = None) -> list[Event]:
        """One IMU sample of per-sample mean external wrench. Returns the events it completes.

        ``pos_ned``/``vel_ned`` are the latest local position and velocity, taken at ``pos_t_s``
        (default ``t_s``); the position is extrapolated to the sample time with that velocity.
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
            if 0.0 < lag < 0.5:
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
        p = self.p
        if not self._started:
            self._started = True
            self._t0 = t_s
            self._f_det = self._f_base = self._f_slow = force_ned
            self._m_base = self._m_slow = torque_b
            self._base_hist = ((force_ned, torque_b), (force_ned, torque_b))
        if dt_s != self._dt_alpha:  # the filter coefficients of this sample period (usually the last one's)
            self._dt_alpha = dt_s
            self._alphas = (-math.expm1(-p.k_detect_rad_s * dt_s), -math.expm1(-p.k_baseline_rad_s * dt_s),
                            -math.expm1(-p.k_contact_rad_s * dt_s))
        a_det, a_base, a_slow = self._alphas
        fd = self._f_det
        fd = self._f_det = (fd[0] + a_det * (fx - fd[0]), fd[1] + a_det * (fy - fd[1]), fd[2] + a_det * (fz - fd[2]))
        mx, my, mz = torque_b
        x = self._f_slow  # _lp, inlined (the per-sample path)
        self._f_slow = (x[0] + a_slow * (fx - x[0]), x[1] + a_slow * (fy - x[1]), x[2] + a_slow * (fz - x[2]))
        x = self._m_slow
        self._m_slow = (x[0] + a_slow * (mx - x[0]), x[1] + a_slow * (my - x[1]), x[2] + a_slow * (mz - x[2]))
        frozen = self._frozen_since >= 0.0
        if frozen and t_s - self._frozen_since > p.freeze_max_s:
            self._frozen_since = -1.0
            frozen = False
        if not frozen:
            # keep the two previous baselines: an impact's onset sample must not leak into the baseline
            fb, mb = self._f_base, self._m_base
            self._base_hist = (self._base_hist[1], (fb, mb))
            self._f_base = (fb[0] + a_base * (fx - fb[0]), fb[1] + a_base * (fy - fb[1]), fb[2] + a_base * (fz - fb[2]))
            self._m_base = (mb[0] + a_base * (mx - mb[0]), mb[1] + a_base * (my - mb[1]), mb[2] + a_base * (mz - mb[2]))
        fb = self._f_base
        s0, s1, s2 = fd[0] - fb[0], fd[1] - fb[1], fd[2] - fb[2]
        s = [s0, s1, s2]
        fc = p.f_c_n
        ratio = max(abs(s0) / fc[0], abs(s1) / fc[1], abs(s2) / fc[2])
        sig = math.sqrt(s0 ** 2 + s1 ** 2 + s2 ** 2)

        if self.phase is FlightPhase.UNKNOWN:
            if t_s - self._t0 >= p.warmup_s:
                load = -self._f_det[2]
                if load > 0.5 * self.mg:
                    self.phase = FlightPhase.LANDED
                    if pos_ned is not None:
                        self._z_ground = pos_ned[2]
                else:
                    self.phase = FlightPhase.AIRBORNE
            self._prev_raw = (t_s, force_ned, torque_b, q_ned_b)
            return out

        if self.phase is FlightPhase.LANDED:
            self._step_landed(t_s, pos_ned, out)
        else:
            self._step_airborne(t_s, dt_s, force_ned, torque_b, q_ned_b, pos_ned, vel_ned, s, ratio, sig, out)
        self._prev_raw = (t_s, force_ned, torque_b, q_ned_b)
        for ev in out:
            self.counters[ev.type] += 1
        return out

    # ---------------------------------------------------------------- phases
    def _step_landed(self, t_s: float, pos_ned: Vec3 | None, out: list[Event]) -> None:
        p = self.p
        load = -self._f_det[2]
        if load < p.takeoff_load_frac * self.mg:
            if self._takeoff_t < 0.0:
                self._takeoff_t = t_s
            climbed = True
            if pos_ned is not None and self._z_ground is not None:
                climbed = self._z_ground - pos_ned[2] > p.takeoff_climb_m
            if t_s - self._takeoff_t >= p.takeoff_confirm_s and climbed:
                out.append(TakeoffEvent(self._takeoff_t, t_s, self.settings))
                log.info("t=%.3f take-off (lift-off at %.3f)", t_s, self._takeoff_t)
                self.phase = FlightPhase.AIRBORNE
                self._takeoff_t = -1.0
                self._touch_t = -1.0
                self._armed = True
                self._frozen_since = -1.0
                # the ground's load is gone: restart the detection and contact filters from here, so
                # its disappearance is not taken for a force
                self._f_base = self._f_slow = self._f_det
                self._m_base = self._m_slow
                self._base_hist = ((self._f_det, self._m_base), (self._f_det, self._m_base))
        elif load > 2.0 * p.takeoff_load_frac * self.mg:
            self._takeoff_t = -1.0
            if pos_ned is not None:
                # track the resting height (the take-off reference for the ground gate)
                self._z_ground = pos_ned[2] if self._z_ground is None else 0.99 * self._z_ground + 0.01 * pos_ned[2]

    def _near_ground(self, pos_ned: Vec3 | None) -> bool:
        if pos_ned is None:
            return True  # without a position, an upward reaction is taken for the ground
        # never seen landed: the local frame's origin is on the ground, as autopilots set it at boot
        z_ground = self._z_ground if self._z_ground is not None else self.p.default_ground_z_ned_m
        return pos_ned[2] > z_ground - self.p.ground_gate_m

    def _step_airborne(self, t_s: float, dt_s: float, f_ned: Vec3, m_b: Vec3, q: Quat, pos: Vec3 | None,
                       vel: Vec3 | None, s: list[float], ratio: float, sig: float, out: list[Event]) -> None:
        p = self.p
        fd = self._f_det
        load = -fd[2]
        if pos is None:  # _near_ground, inlined (the per-sample path)
            near = True
        else:
            near = pos[2] > (self._z_ground if self._z_ground is not None else p.default_ground_z_ned_m) \
                - p.ground_gate_m
        # ---- touchdown / landing
        if near and load > p.landing_load_frac * self.mg and math.hypot(fd[0], fd[1]) < 0.5 * load:
            if self._touch_t < 0.0 or t_s - self._touch_last_loaded > p.landing_retouch_s:
                self._touch_t = t_s if self._impact is None else min(t_s, self._impact.t_onset)
            self._touch_last_loaded = t_s
            self._impact = None  # a ground reaction, not a collision
            self._frozen_since = -1.0
            slow_load = -self._f_slow[2]
            still = vel is None or abs(vel[2]) < 0.2
            if t_s - self._touch_t >= p.landing_confirm_s and still and slow_load > p.landing_load_frac * self.mg:
                fh = math.hypot(self._f_slow[0], self._f_slow[1])
                tilt = math.degrees(math.acos(max(-1.0, min(1.0, rot_f(q)[8]))))
                consistent = fh < p.landing_max_lateral_frac * slow_load and tilt < p.landing_max_tilt_deg
                out.append(LandingEvent(self._touch_t, t_s, consistent, self._f_slow, tilt, self.settings))
                if not consistent:
                    out.append(FaultEvent(t_s, FaultKind.LANDING_INCONSISTENT,
                                          f"lateral force {fh:.2f} N vs load {slow_load:.2f} N, tilt {tilt:.1f} deg"))
                log.info("t=%.3f landing (touchdown at %.3f), consistent=%s", t_s, self._touch_t, consistent)
                self.phase = FlightPhase.LANDED
                self._touch_t = -1.0
                self._end_contact(t_s, out)
                if pos is not None:
                    self._z_ground = pos[2]
                return
            self._armed = False
            return
        # ---- collision detection (18), with hysteresis and re-arm
        if ratio < 0.5:
            if self._below_since < 0.0:
                self._below_since = t_s
            if not self._armed and t_s - self._below_since >= p.rearm_s:
                self._armed = True
        else:
            self._below_since = -1.0
        # a strong new impact while a contact still chatters (never quiet long enough to re-arm)
        strong = (ratio >= p.retrigger_ratio and t_s - self._last_detect_t >= p.rearm_s)
        if (self._armed or strong) and ratio >= 1.0 and self._impact is None:
            self._last_detect_t = t_s
            self._start_impact(t_s, dt_s, f_ned, m_b, q, pos, vel, sig)
        imp = self._impact
        if imp is not None:
            self._measure_impact(imp, t_s, dt_s, f_ned, m_b, q, rot_f(q), out)
        # ---- sustained contact
        self._step_contact(t_s, out)

    # --------------------------------------------------------------- impacts
    def _start_impact(self, t_s: float, dt_s: float, f_ned: Vec3, m_b: Vec3, q: Quat, pos: Vec3 | None,
                      vel: Vec3 | None, sig: float) -> None:
        p = self.p
        self._armed = False
        self._frozen_since = t_s
        # the baseline before this sample, or before the previous one if the impact began there
        prev = self._prev_raw
        began_before = False
        if prev is not None:
            bf1, _ = self._base_hist[1]
            inn = [prev[1][i] - bf1[i] for i in range(3)]
            began_before = max(abs(inn[i]) / p.f_c_n[i] for i in range(3)) > 0.5
        base_f, base_m = self._base_hist[0] if began_before else self._base_hist[1]
        self._f_base, self._m_base = base_f, base_m
        onset = t_s
        imp = _Impact(t_detect=t_s, t_onset=onset, signal=sig, base_f_ned=base_f, base_m_b=base_m,
                      imp_f_b=[0.0, 0.0, 0.0], imp_m_b=[0.0, 0.0, 0.0], imp_f_ned=[0.0, 0.0, 0.0],
                      first_f_ned=(0.0, 0.0, 0.0), first_m_b=(0.0, 0.0, 0.0), q=q, pos_ned=pos, vel_ned=vel,
                      window_end=t_s + max(p.isolation_window_s, dt_s) - 1e-9, pulse=[], pulse_dir_ned=None,
                      pulse_end=t_s + p.pulse_window_max_s)
        # the impact may have begun in the previous sample (its share was below f_c): include it
        if began_before and prev is not None:
            pt, pf, pm, pq = prev
            imp.t_onset = pt
            self._accumulate(imp, pf, pm, rot_f(pq), t_s - pt if t_s > pt else dt_s)
        self._impact = imp

    def _accumulate(self, imp: _Impact, f_ned: Vec3, m_b: Vec3, R: tuple, dt: float,
                    q: Quat | None = None, q_prev: Quat | None = None) -> None:
        df = (f_ned[0] - imp.base_f_ned[0], f_ned[1] - imp.base_f_ned[1], f_ned[2] - imp.base_f_ned[2])
        dm = (m_b[0] - imp.base_m_b[0], m_b[1] - imp.base_m_b[1], m_b[2] - imp.base_m_b[2])
        dfb = mat_t_vec_f(R, df)
        # the sample's force is a mean over its interval, in body axes: the mid-interval attitude
        # points it in NED better than the end-of-interval one when the body turns during an impact
        dfn = df
        if q is not None and q_prev is not None:
            dfn = mat_vec_f(rot_f(_nlerp(q_prev, q)), dfb)
        for i in range(3):
            imp.imp_f_b[i] += dfb[i] * dt
            imp.imp_m_b[i] += dm[i] * dt
            imp.imp_f_ned[i] += dfn[i] * dt
        if imp.first_f_ned == (0.0, 0.0, 0.0):
            imp.first_f_ned = df
            imp.first_m_b = dm
        imp.pulse.append(math.sqrt(df[0] ** 2 + df[1] ** 2 + df[2] ** 2) if imp.pulse_dir_ned is None
                         else max(0.0, df[0] * imp.pulse_dir_ned[0] + df[1] * imp.pulse_dir_ned[1]
                                  + df[2] * imp.pulse_dir_ned[2]))

    def _measure_impact(self, imp: _Impact, t_s: float, dt_s: float, f_ned: Vec3, m_b: Vec3, q: Quat, R: tuple,
                        out: list[Event]) -> None:
        if not imp.emitted:
            q_prev = self._prev_raw[3] if self._prev_raw is not None else None
            self._accumulate(imp, f_ned, m_b, R, dt_s, q, q_prev)
            if t_s >= imp.window_end:
                self._isolate_and_emit(imp, t_s, dt_s, out)
            return
        # after emission: keep following the pulse for classification only
        df = (f_ned[0] - imp.base_f_ned[0], f_ned[1] - imp.base_f_ned[1], f_ned[2] - imp.base_f_ned[2])
        d = imp.pulse_dir_ned
        fn = max(0.0, df[0] * d[0] + df[1] * d[1] + df[2] * d[2]) if d is not None else 0.0
        peak = max(imp.pulse) if imp.pulse else 0.0
        imp.pulse.append(fn)
        if fn < 0.05 * peak:
            if imp.below_since < 0.0:
                imp.below_since = t_s
        else:
            imp.below_since = -1.0
        if (imp.below_since >= 0.0 and t_s - imp.below_since >= 2 * dt_s) or t_s >= imp.pulse_end:
            self._finish_classification(imp, dt_s, out)

    def _isolate_and_emit(self, imp: _Impact, t_s: float, dt_s: float, out: list[Event]) -> None:
        fb = (imp.imp_f_b[0], imp.imp_f_b[1], imp.imp_f_b[2])
        mb = (imp.imp_m_b[0], imp.imp_m_b[1], imp.imp_m_b[2])
        iso = isolate(fb, mb, self.vehicle.hull)
        jn = math.sqrt(sum(x * x for x in imp.imp_f_ned))
        if iso is None or jn <= 0.0:
            self._impact = None
            return
        n_ned = (imp.imp_f_ned[0] / jn, imp.imp_f_ned[1] / jn, imp.imp_f_ned[2] / jn)
        Rq = rot_f(imp.q)
        rc_ned = mat_vec_f(Rq, iso.contact_point_b)
        plane_point = None
        if imp.pos_ned is not None:
            plane_point = (imp.pos_ned[0] + rc_ned[0], imp.pos_ned[1] + rc_ned[1], imp.pos_ned[2] + rc_ned[2])
        approach = math.nan
        if imp.vel_ned is not None:
            # velocity of the contact point toward the surface (rotation neglected over the approach)
            approach = -(imp.vel_ned[0] * n_ned[0] + imp.vel_ned[1] * n_ned[1] + imp.vel_ned[2] * n_ned[2])
        # confidence: the line must meet the hull, and the impulse must stand out of the noise
        conf = max(0.0, 1.0 - iso.miss_m / 0.05) * (1.0 - math.exp(-imp.signal / (3.0 * max(self.p.f_c_n))))
        imp.pulse_dir_ned = n_ned
        self._detections.append(Detection(imp.t_detect, n_ned, plane_point, iso.contact_point_b))
        # re-express the pulse so far as normal force (it was accumulated as magnitude)
        imp.pulse = [max(0.0, x) for x in imp.pulse]
        imp.emitted = True
        imp.event_fields = {
            "t_s": imp.t_detect, "t_onset_s": imp.t_onset, "force_ned": imp.first_f_ned,
            "torque_ned": mat_vec_f(Rq, imp.first_m_b),
            "impulse_ned": (imp.imp_f_ned[0], imp.imp_f_ned[1], imp.imp_f_ned[2]),
            "contact_point_b": iso.contact_point_b,
            "plane_point_ned": plane_point if plane_point is not None else (math.nan, math.nan, math.nan),
            "plane_normal_ned": n_ned, "confidence": conf, "approach_speed_m_s": approach,
            "hull_miss_m": iso.miss_m, "detection_signal_n": imp.signal,
        }
        if iso.miss_m > 0.05:
            out.append(FaultEvent(t_s, FaultKind.ISOLATION_FAILED,
                                  f"line of action passes {iso.miss_m:.3f} m from the hull"))

    def _finish_classification(self, imp: _Impact, dt_s: float, out: list[Event]) -> None:
        assert imp.event_fields is not None
        approach = imp.event_fields["approach_speed_m_s"]
        feats = pulse_features(imp.pulse, dt_s, self._effective_mass(imp), approach)
        cls = classify(feats, dt_s)
        ev = CollisionEvent(**imp.event_fields, surface_class=cls, surface_stiffness_n_m15=feats.stiffness_n_m15,
                            restitution=feats.restitution, pulse_duration_s=feats.duration_s,
                            settings=self.settings)
        out.append(ev)
        if math.isfinite(ev.plane_point_ned[0]):
            self.map.add(ev.t_s, ev.plane_point_ned, ev.plane_normal_ned, cls.value)
        log.info("t=%.3f collision: normal %s, point_b %s, %s", ev.t_s, tuple(round(x, 3) for x in ev.plane_normal_ned),
                 tuple(round(x, 3) for x in ev.contact_point_b), cls.value)
        self._impact = None

    def _effective_mass(self, imp: _Impact) -> float:
        """Mass seen at the contact point along the normal: 1/m_eff = 1/m + (r x n)^T I^-1 (r x n)."""
        assert imp.event_fields is not None
        r = imp.event_fields["contact_point_b"]
        n_b = mat_t_vec_f(rot_f(imp.q), imp.event_fields["plane_normal_ned"])
        c = (r[1] * n_b[2] - r[2] * n_b[1], r[2] * n_b[0] - r[0] * n_b[2], r[0] * n_b[1] - r[1] * n_b[0])
        Ii = self._inertia_inv
        q = sum(c[i] * (Ii[i][0] * c[0] + Ii[i][1] * c[1] + Ii[i][2] * c[2]) for i in range(3))
        return 1.0 / (1.0 / self.vehicle.mass_kg + q)

    # ------------------------------------------------------- sustained contact
    def _step_contact(self, t_s: float, out: list[Event]) -> None:
        p = self.p
        f = self._f_slow
        mag = math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)
        if not self.in_contact:
            if mag > p.f_contact_n:
                if self._contact_on_since < 0.0:
                    self._contact_on_since = t_s
                if t_s - self._contact_on_since >= p.contact_on_s:
                    self.in_contact = True
                    self._contact_start_t = self._contact_on_since
                    self._contact_off_since = -1.0
                    iso = isolate(mat_t_vec_f(rot_f(self._q_last()), f), self._m_slow, self.vehicle.hull)
                    out.append(ContactEvent(self._contact_on_since, f, self._torque_ned(), iso.contact_point_b
                                            if iso is not None else None, 0.0, self.settings))
            else:
                self._contact_on_since = -1.0
        else:
            if mag < 0.5 * p.f_contact_n:
                if self._contact_off_since < 0.0:
                    self._contact_off_since = t_s
                if t_s - self._contact_off_since >= p.contact_off_s:
                    self._end_contact(t_s, out)
            else:
                self._contact_off_since = -1.0

    def _end_contact(self, t_s: float, out: list[Event]) -> None:
        if self.in_contact:
            end = self._contact_off_since if self._contact_off_since >= 0.0 else t_s
            out.append(ContactEvent(end, self._f_slow, self._torque_ned(), None, end - self._contact_start_t,
                                    self.settings, type=EventType.CONTACT_END))
        self.in_contact = False
        self._contact_on_since = -1.0
        self._contact_off_since = -1.0

    def _q_last(self) -> Quat:
        return self._prev_raw[3] if self._prev_raw is not None else (1.0, 0.0, 0.0, 0.0)

    def _torque_ned(self) -> Vec3:
        return mat_vec_f(rot_f(self._q_last()), self._m_slow)

    # ------------------------------------------------------------- queries
    @property
    def collision_pending(self) -> bool:
        """An impact is being measured (a reflex may start now; its event follows)."""
        return self._impact is not None and not self._impact.emitted

    @property
    def landed(self) -> bool:
        return self.phase is FlightPhase.LANDED



__all__ = ["Detection", "FlightPhase", "Supervisor", "SupervisorParams"]
