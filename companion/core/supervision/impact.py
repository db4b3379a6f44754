"""One collision from detection to its event: isolation (19), then the pulse for classification.

At detection the impact's impulse (force and torque, baseline removed) is summed over
``isolation_window_s`` in body axes (from the impact's first sample to the one after detection:
the gyro's interval average spreads the momentum jump over two samples), then (19) against the
hull gives the contact point and the plane: a :class:`Detection` for reflexes at once. The force
pulse along the normal is then followed until it ends (below 5 % of its peak for two samples, or
``pulse_window_max_s``), and its shape classifies the surface
(:mod:`companion.core.supervision.classify`): the :class:`CollisionEvent`.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.core.frames import FloatArray, Mat3, Quat, Vec3, cross_f, mat_t_vec_f, mat_vec_f, rot_f
from companion.core.supervision.classify import classify, pulse_features
from companion.core.supervision.detection import FRESH_IMPACT_RATIO
from companion.core.supervision.events import CollisionEvent, Event, FaultEvent, FaultKind, SupervisorSettings
from companion.core.supervision.filters import WrenchFilters
from companion.core.supervision.friction_normal import MU_MAX_DEFAULT, estimate_normal
from companion.core.supervision.isolation import isolate
from companion.core.vehicle import VehicleParams

log = logging.getLogger(__name__)

ONSET_SHARE = 0.5  # of f_c: the sample before the detection belongs to the impact when its innovation exceeds this
HULL_MISS_MAX_M = 0.05  # the line of action passing farther from the hull: isolation failed (confidence 0)
CONFIDENCE_SIGNAL_SCALE = 3.0  # x max(f_c): a detection signal this strong gives confidence 1 - 1/e
PULSE_END_FRAC = 0.05  # of the peak: the pulse has ended after two samples below it
# of the peak: a fresh impact after a pulse sample below this is a new one (a standing force, e.g. drag lost
# against the frozen baseline, can keep a pulse above PULSE_END_FRAC)
PULSE_SPLIT_FRAC = 0.25

# an impact's band-passed detection signal decays as e^{-K_det t}: for this many time constants after its
# detection it is the impact's, not the sensor's noise (the supervisor's noise tracker skips those samples)
IMPACT_TAIL_TIME_CONSTANTS = 10.0
RawSample = tuple[float, Vec3, Vec3, Quat]  # (t_s, force_ned, torque_b, q_ned_b) of one supervisor sample
TIME_EPS_S = 1e-9  # sample times this close are the same instant (float rounding of t0 + k dt)
# The pre-impact state (the contact point's velocity v + R (omega x r) decides the friction; see
# friction_normal.py). The body rate is the least-squares slope of the attitudes over the last
# RATE_FIT_WINDOW_S: the attitude estimate's white noise (0.05 deg on an ICM-42688-class autopilot) makes
# a two-sample difference at 250 Hz wrong by ~0.3 rad/s, 9 cm/s at an arm tip; a fit over N samples has
# ~(12 / N^3)^(1/2) of the single difference's noise over one interval.
HISTORY_SAMPLES = 32  # attitudes kept from before the current sample
RATE_FIT_WINDOW_S = 0.05
RATE_FIT_MIN_SAMPLES = 3  # fewer attitudes since the last impact: its pre-impact rate + its angular impulse
# The velocity is the mean of the distinct local-position velocities of the last VELOCITY_AVERAGE_S (white
# noise of the estimate; at 50 Hz up to three samples) taken after the last impact's pulse; without one, the
# last impact's pre-impact velocity plus its impulse over the mass (the momentum jump of a short impact).
VELOCITY_SAMPLES = 4
VELOCITY_AVERAGE_S = 0.05


@dataclass(frozen=True, slots=True)
class Detection:
    """A collision as soon as it is isolated (two IMU samples after onset), for reflexes; the
    CollisionEvent with the surface class follows when the force pulse has ended."""

    t_s: float
    plane_normal_ned: Vec3
    plane_point_ned: Vec3 | None
    contact_point_b: Vec3
    normal_uncertainty_deg: float = math.nan  # the true normal lies within this angle of plane_normal_ned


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
    omega_b: Vec3 | None  # pre-impact body rate, rad/s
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


class ImpactTracker:
    """The impact being measured (at most one): isolation window, detection, pulse, collision event."""

    def __init__(self, vehicle: VehicleParams, f_c_n: tuple[float, float, float], isolation_window_s: float,
                 pulse_window_max_s: float, settings: SupervisorSettings, friction_max: float = MU_MAX_DEFAULT
                 ) -> None:
        self.vehicle = vehicle
        self.friction_max = friction_max
        self.f_c_n = f_c_n
        self.isolation_window_s = isolation_window_s
        self.pulse_window_max_s = pulse_window_max_s
        self.settings = settings
        inv = _inverse3(vehicle.inertia_kg_m2)
        self._inertia_inv = inv
        self._inertia_inv_np = np.asarray(inv, dtype=float)
        self.impact: _Impact | None = None
        self._detections: list[Detection] = []
        # the last HISTORY_SAMPLES processed samples' (t_s, attitude) and the last distinct velocities (t, v)
        # (bounded deques: no per-sample trimming)
        self._hist: deque[tuple[float, Quat]] = deque(maxlen=HISTORY_SAMPLES)
        self._vels: deque[tuple[float, Vec3]] = deque(maxlen=VELOCITY_SAMPLES)
        # the state after the latest impact: (end of its pulse, velocity NED, body rate), from its
        # pre-impact state and its impulse (None: no impact yet, or its state was unknown)
        self._after: tuple[float, Vec3 | None, Vec3 | None] | None = None
        self.last_detect_t_s = -math.inf  # detection time of the latest impact

    def reset(self) -> None:
        self.impact = None
        self._detections = []
        self._hist.clear()
        self._vels.clear()
        self._after = None
        self.last_detect_t_s = -math.inf

    def note(self, t_s: float, q: Quat, vel_ned: Vec3 | None, vel_t_s: float | None) -> None:
        """One processed sample's attitude and the velocity then known (taken at ``vel_t_s``): the state
        before an impact is read from these (the body rate from successive attitudes)."""
        self._hist.append((t_s, q))
        if vel_ned is not None:
            tv = vel_t_s if vel_t_s is not None else t_s
            vels = self._vels
            if not vels or tv > vels[-1][0] + TIME_EPS_S:
                vels.append((tv, vel_ned))

    def _pre_impact_state(self, t_before_s: float) -> tuple[Vec3 | None, Vec3 | None]:
        """Velocity (NED) and body rate from the samples ending at or before ``t_before_s`` (the start of
        the impact's first sample interval) and after the last impact's pulse: the mean velocity of the
        last VELOCITY_AVERAGE_S, the attitudes' fitted rate (module constants); where too few samples
        follow the last impact, its state after (pre-impact state plus impulse)."""
        after = self._after
        t_after = after[0] if after is not None else -math.inf
        t_end = t_before_s + TIME_EPS_S
        vs = [(tv, v) for tv, v in self._vels if t_after < tv <= t_end]
        vel: Vec3 | None = None
        if vs and after is not None and after[1] is not None:
            # after an impact the vehicle accelerates (the autopilot's thrust, pressing on): the line through
            # the state just after it and the velocities since, at the start of this impact
            vel = _line_at([(t_after, after[1]), *vs], t_before_s)
        elif vs:
            t_last = vs[-1][0]
            vs = [x for x in vs if x[0] >= t_last - VELOCITY_AVERAGE_S - TIME_EPS_S]
            k = 1.0 / len(vs)
            vel = (sum(v[0] for _, v in vs) * k, sum(v[1] for _, v in vs) * k, sum(v[2] for _, v in vs) * k)
        elif after is not None and after[1] is not None:
            vel = after[1]
        elif self._vels and self._vels[-1][0] <= t_end:
            vel = self._vels[-1][1]  # only a velocity from before the last impact: the best there is
        h = [x for x in self._hist if t_after < x[0] <= t_end and x[0] >= t_before_s - RATE_FIT_WINDOW_S]
        omega: Vec3 | None = None
        if len(h) >= RATE_FIT_MIN_SAMPLES:
            omega = fitted_body_rate(h)
        elif after is not None and after[2] is not None:
            omega = after[2]
        elif len(h) == 2 and h[1][0] > h[0][0]:
            omega = _body_rate(h[0][1], h[1][1], h[1][0] - h[0][0])
        return vel, omega

    def drain_detections(self) -> list[Detection]:
        d, self._detections = self._detections, []
        return d

    @property
    def onset_s(self) -> float | None:
        """Onset time of the impact being measured (None: none)."""
        return self.impact.t_onset if self.impact is not None else None

    def drop(self) -> None:
        """Forget the impact being measured (it was a ground reaction, not a collision)."""
        self.impact = None

    # ---------------------------------------------------------------- start
    def start(self, t_s: float, dt_s: float, q: Quat, pos: Vec3 | None, vel: Vec3 | None, sig: float,
              prev: RawSample | None, filters: WrenchFilters) -> None:
        """A detection at ``t_s``: freeze the baseline, rewind it to before the impact's first sample."""
        filters.freeze(t_s)
        self.last_detect_t_s = t_s
        # the baseline before this sample, or before the previous one if the impact began there
        began_before = False
        fc = self.f_c_n
        if prev is not None:
            bf1, _ = filters.base_hist[1]
            inn = [prev[1][i] - bf1[i] for i in range(3)]
            began_before = max(abs(inn[i]) / fc[i] for i in range(3)) > ONSET_SHARE
        base_f, base_m = filters.base_hist[0] if began_before else filters.base_hist[1]
        filters.set_baseline(base_f, base_m)
        imp = _Impact(t_detect=t_s, t_onset=t_s, signal=sig, base_f_ned=base_f, base_m_b=base_m,
                      imp_f_b=[0.0, 0.0, 0.0], imp_m_b=[0.0, 0.0, 0.0], imp_f_ned=[0.0, 0.0, 0.0],
                      first_f_ned=(0.0, 0.0, 0.0), first_m_b=(0.0, 0.0, 0.0), q=q, pos_ned=pos, vel_ned=vel,
                      omega_b=None,
                      window_end=t_s + max(self.isolation_window_s, dt_s) - TIME_EPS_S, pulse=[], pulse_dir_ned=None,
                      pulse_end=t_s + self.pulse_window_max_s)
        # the impact may have begun in the previous sample (its share was below f_c): include it
        if began_before and prev is not None:
            pt, pf, pm, pq = prev
            imp.t_onset = pt
            self._accumulate(imp, pf, pm, rot_f(pq), t_s - pt if t_s > pt else dt_s)
        # the state before the impact: up to the start of its first sample's interval
        t_first = imp.t_onset - dt_s
        pre_vel, imp.omega_b = self._pre_impact_state(t_first)
        if pre_vel is not None or vel is None:
            imp.vel_ned = pre_vel
        self.impact = imp

    def _accumulate(self, imp: _Impact, f_ned: Vec3, m_b: Vec3, R: Mat3, dt: float,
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

    # --------------------------------------------------------------- follow
    def split(self, t_s: float, dt_s: float, fresh_ratio: float, out: list[Event]) -> CollisionEvent | None:
        """A new impact in the tail of the one being followed (its last pulse sample below ``PULSE_SPLIT_FRAC``
        of its peak, and the per-sample force crossing ``FRESH_IMPACT_RATIO`` x f_c again): the followed one
        ends here, its CollisionEvent appended and returned, so that the new one starts as its own impact."""
        imp = self.impact
        if imp is None or not imp.emitted or fresh_ratio < FRESH_IMPACT_RATIO or not imp.pulse:
            return None
        if imp.below_since < 0.0 and imp.pulse[-1] >= PULSE_SPLIT_FRAC * max(imp.pulse):
            return None
        ev = self._classify(imp, t_s, dt_s)
        out.append(ev)
        return ev

    def measure(self, t_s: float, dt_s: float, f_ned: Vec3, m_b: Vec3, q: Quat, q_prev: Quat | None,
                out: list[Event]) -> CollisionEvent | None:
        """One sample of the impact being measured (call only while :attr:`impact` is set).

        Appends a FaultEvent when the isolation fails and the CollisionEvent when the pulse has ended;
        returns that CollisionEvent (None otherwise)."""
        imp = self.impact
        assert imp is not None
        if not imp.emitted:
            self._accumulate(imp, f_ned, m_b, rot_f(q), dt_s, q, q_prev)
            if t_s >= imp.window_end:
                self._isolate(imp, t_s, out)
            return None
        # after the detection: keep following the pulse for classification only
        df = (f_ned[0] - imp.base_f_ned[0], f_ned[1] - imp.base_f_ned[1], f_ned[2] - imp.base_f_ned[2])
        d = imp.pulse_dir_ned
        fn = max(0.0, df[0] * d[0] + df[1] * d[1] + df[2] * d[2]) if d is not None else 0.0
        peak = max(imp.pulse) if imp.pulse else 0.0
        imp.pulse.append(fn)
        if fn < PULSE_END_FRAC * peak:
            if imp.below_since < 0.0:
                imp.below_since = t_s
        else:
            imp.below_since = -1.0
        if (imp.below_since >= 0.0 and t_s - imp.below_since >= 2 * dt_s) or t_s >= imp.pulse_end:
            ev = self._classify(imp, t_s, dt_s)
            out.append(ev)
            return ev
        return None

    def _isolate(self, imp: _Impact, t_s: float, out: list[Event]) -> None:
        """(19) on the impulse of the isolation window: the Detection, and the event's fields."""
        fb = (imp.imp_f_b[0], imp.imp_f_b[1], imp.imp_f_b[2])
        mb = (imp.imp_m_b[0], imp.imp_m_b[1], imp.imp_m_b[2])
        iso = isolate(fb, mb, self.vehicle.hull)
        jn = math.sqrt(sum(x * x for x in imp.imp_f_ned))
        if iso is None or jn <= 0.0:
            self.impact = None
            return
        Rq = rot_f(imp.q)
        rc_ned = mat_vec_f(Rq, iso.contact_point_b)
        plane_point = None
        if imp.pos_ned is not None:
            plane_point = (imp.pos_ned[0] + rc_ned[0], imp.pos_ned[1] + rc_ned[1], imp.pos_ned[2] + rc_ned[2])
        # the normal: the impulse direction, with the friction-cone bound (narrowed by the contact point's
        # approach and rebound) that covers the truth (companion.core.supervision.friction_normal)
        ne = estimate_normal((imp.imp_f_ned[0], imp.imp_f_ned[1], imp.imp_f_ned[2]), iso.contact_point_b, imp.q,
                             imp.vel_ned, imp.omega_b, self.vehicle.mass_kg, self._inertia_inv_np,
                             self.friction_max)
        n_ned = ne.normal_ned
        approach = math.nan
        if imp.vel_ned is not None:
            # normal approach speed of the contact point (its rotation included when the rate is known)
            vc = imp.vel_ned
            if imp.omega_b is not None:
                wr = mat_vec_f(Rq, cross_f(imp.omega_b, iso.contact_point_b))
                vc = (vc[0] + wr[0], vc[1] + wr[1], vc[2] + wr[2])
            approach = -(vc[0] * n_ned[0] + vc[1] * n_ned[1] + vc[2] * n_ned[2])
        # confidence: the line must meet the hull, and the impulse must stand out of the noise
        conf = (max(0.0, 1.0 - iso.miss_m / HULL_MISS_MAX_M)
                * (1.0 - math.exp(-imp.signal / (CONFIDENCE_SIGNAL_SCALE * max(self.f_c_n)))))
        imp.pulse_dir_ned = n_ned
        self._note_after(imp, imp.window_end)
        self._detections.append(Detection(imp.t_detect, n_ned, plane_point, iso.contact_point_b,
                                          ne.uncertainty_deg))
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
            "normal_uncertainty_deg": ne.uncertainty_deg, "impulse_direction_ned": ne.impulse_direction_ned,
            "friction_angle_deg": ne.friction_angle_deg, "friction_angle_max_deg": ne.friction_angle_max_deg,
            "slip_speed_m_s": ne.slip_speed_m_s, "friction_regime": ne.regime.value,
        }
        if iso.miss_m > HULL_MISS_MAX_M:
            out.append(FaultEvent(t_s, FaultKind.ISOLATION_FAILED,
                                  f"line of action passes {iso.miss_m:.3f} m from the hull"))

    def _note_after(self, imp: _Impact, t_end_s: float) -> None:
        """The state after ``imp`` (its pulse ending at ``t_end_s``): a short impact's momentum jump, the
        impulse over the mass and the angular impulse through the inertia, on its pre-impact state."""
        v = imp.vel_ned
        m = self.vehicle.mass_kg
        v_after = None if v is None else (v[0] + imp.imp_f_ned[0] / m, v[1] + imp.imp_f_ned[1] / m,
                                          v[2] + imp.imp_f_ned[2] / m)
        w = imp.omega_b
        w_after = None
        if w is not None:
            Ii, L = self._inertia_inv, imp.imp_m_b
            w_after = (w[0] + Ii[0][0] * L[0] + Ii[0][1] * L[1] + Ii[0][2] * L[2],
                       w[1] + Ii[1][0] * L[0] + Ii[1][1] * L[1] + Ii[1][2] * L[2],
                       w[2] + Ii[2][0] * L[0] + Ii[2][1] * L[1] + Ii[2][2] * L[2])
        self._after = (t_end_s, v_after, w_after)

    def _classify(self, imp: _Impact, t_s: float, dt_s: float) -> CollisionEvent:
        assert imp.event_fields is not None
        # the pulse has ended (or is cut here): later impacts read their pre-impact state from after it
        if self._after is not None:
            self._after = (max(self._after[0], imp.below_since if imp.below_since >= 0.0 else t_s),
                           self._after[1], self._after[2])
        approach = imp.event_fields["approach_speed_m_s"]
        feats = pulse_features(imp.pulse, dt_s, self._effective_mass(imp), approach)
        cls = classify(feats, dt_s)
        ev = CollisionEvent(**imp.event_fields, surface_class=cls, surface_stiffness_n_m15=feats.stiffness_n_m15,
                            restitution=feats.restitution, pulse_duration_s=feats.duration_s,
                            settings=self.settings)
        log.info("t=%.3f collision: normal %s, point_b %s, %s", ev.t_s, tuple(round(x, 3) for x in ev.plane_normal_ned),
                 tuple(round(x, 3) for x in ev.contact_point_b), cls.value)
        self.impact = None
        return ev

    def _effective_mass(self, imp: _Impact) -> float:
        """Mass seen at the contact point along the normal: 1/m_eff = 1/m + (r x n)^T I^-1 (r x n)."""
        assert imp.event_fields is not None
        r = imp.event_fields["contact_point_b"]
        n_b = mat_t_vec_f(rot_f(imp.q), imp.event_fields["plane_normal_ned"])
        c = (r[1] * n_b[2] - r[2] * n_b[1], r[2] * n_b[0] - r[0] * n_b[2], r[0] * n_b[1] - r[1] * n_b[0])
        Ii = self._inertia_inv
        q = sum(c[i] * (Ii[i][0] * c[0] + Ii[i][1] * c[1] + Ii[i][2] * c[2]) for i in range(3))
        return 1.0 / (1.0 / self.vehicle.mass_kg + q)


def _line_at(points: list[tuple[float, Vec3]], t_s: float) -> Vec3:
    """The least-squares line through ``points`` ((t, v), at least two distinct times), at ``t_s``."""
    n = len(points)
    tm = sum(p[0] for p in points) / n
    stt = sum((p[0] - tm) ** 2 for p in points)
    out = []
    for i in range(3):
        vm = sum(p[1][i] for p in points) / n
        slope = sum((p[0] - tm) * (p[1][i] - vm) for p in points) / stt if stt > 0.0 else 0.0
        out.append(vm + slope * (t_s - tm))
    return (out[0], out[1], out[2])


def fitted_body_rate(samples: list[tuple[float, Quat]]) -> Vec3:
    """Body rate (rad/s) over ``samples`` ((t_s, q_ned_b), time order, at least two distinct times): the
    least-squares slope of the rotation vectors from the last attitude (small angles, in its body axes)."""
    t_ref, q_ref = samples[-1]
    w0, x0, y0, z0 = q_ref[0], -q_ref[1], -q_ref[2], -q_ref[3]
    ts: list[float] = []
    rv: list[tuple[float, float, float]] = []
    for t, (w1, x1, y1, z1) in samples:
        w = w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1
        x = w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1
        y = w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1
        z = w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1
        sgn = 2.0 if w >= 0.0 else -2.0
        ts.append(t - t_ref)
        rv.append((x * sgn, y * sgn, z * sgn))
    n = len(ts)
    tm = sum(ts) / n
    stt = sum((t - tm) ** 2 for t in ts)
    if not stt > 0.0:
        raise ValueError("fitted_body_rate: the samples need two distinct times")
    out = []
    for i in range(3):
        rm = sum(r[i] for r in rv) / n
        out.append(sum((t - tm) * (r[i] - rm) for t, r in zip(ts, rv, strict=True)) / stt)
    return (out[0], out[1], out[2])


def _body_rate(q0: Quat, q1: Quat, dt_s: float) -> Vec3:
    """Mean body rate (rad/s) turning ``q0`` into ``q1`` over ``dt_s``: ``2 vec(q0* q1) / dt`` (small angles)."""
    w0, x0, y0, z0 = q0[0], -q0[1], -q0[2], -q0[3]
    w1, x1, y1, z1 = q1
    w = w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1
    x = w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1
    y = w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1
    z = w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1
    sgn = 2.0 / dt_s if w >= 0.0 else -2.0 / dt_s
    return (x * sgn, y * sgn, z * sgn)


def _inverse3(m: FloatArray) -> list[list[float]]:
    inv = np.linalg.inv(np.asarray(m, dtype=float))
    return [[float(inv[i, j]) for j in range(3)] for i in range(3)]
