"""The aerodynamic part of the slow external force: drag on the air-relative velocity, with an online wind.

The supervisor's per-sample force holds the vehicle's whole drag (the per-sample estimator subtracts none):
with the vehicle file's linear body drag ``D = diag(d)``,

    f_aero_ned = R D R^T (w_ned - v_ned)

for the wind ``w_ned`` and the ground velocity ``v_ned`` (LOCAL_POSITION_NED). Every sample without a
contact open or an impact being measured gives the wind that would explain the whole slow force,

    w_implied = v + R D^{-1} R^T f_slow,

and the wind estimate follows it with the time constant ``track_tau_s`` (a running mean for the first
``track_tau_s`` after a start; seeded again from the force after a take-off or a new thrust model),
bounded at ``max_wind_m_s`` (when every axis has a drag model). What the wind cannot explain,
``r = f_slow - f_aero``, is the residual a contact shows in. It is taken against the wind estimate of
``lag_s`` before, so a push's ramp and the slow filter's lag are not learnt as wind before the contact is
confirmed. When a contact opens the wind estimate goes back to that one and holds
(:meth:`AeroEstimator.hold`) until the contacts end: under a contact a slow change of the force cannot be
told from a change of the wind, and taking it for wind would keep the contact open forever.

Gusts are not all slow: Dryden turbulence has a ``1/omega^2`` tail above ``V/L``, so the residual of a
tracked wind keeps a random wander whose size grows with the wind and the airframe's drag. Its spread is
measured on every sample without a contact (``spread_ned``: the per-axis RMS over ``spread_tau_s``, each
sample clipped at ``SPREAD_CLIP`` times the bar's scale, so a push not yet confirmed barely raises it): a
contact must stand out of it (:mod:`companion.core.supervision.contacts`). A contact differs from that
wander by being a step that holds: its force appears within a fraction of a second and stays.

The velocity is low-passed with the same first-order filter as the slow force (``k_slow_rad_s``), so the
two are compared at the same lag. Without a velocity the vehicle is taken as still. An axis whose drag
coefficient is not positive carries no drag model: along it the tracked quantity is the slow force itself
(the estimate is then a slowly varying force, not a wind).

Where the force acts: wind acts on the whole airframe, about its centre of pressure (near the rotor plane),
a touch on the hull, a lever arm away from the centre of mass. So the slow torque is tracked the same way
as the force (``torque_bias_b``: a slowly varying torque — the wind's about the centre of pressure, a
centre-of-mass offset, a model error — learnt on quiet samples with the same time constant, against the
estimate of ``lag_s`` before, held under a contact), with the measured spread of its yaw axis
(``spread_m_z``: the axis the contact test uses, see contacts.py); the torque residual
``r_m = m_slow - torque_bias`` lets :mod:`companion.core.supervision.contacts` see a push whose
force alone is lost in the gusts' wander.

Nothing here is the simulator's: the wind is estimated from the external force, the attitude and the
ground velocity alone (docs/SUPERVISION.md, "Wind is not touch").
"""

from __future__ import annotations

import math
from collections import deque

from companion.core.frames import Mat3, Quat, Vec3, mat_t_vec_f, mat_vec_f, rot_f

_Z3: Vec3 = (0.0, 0.0, 0.0)
SPREAD_CLIP = 3.0  # a residual sample enters the spread clipped at this many times the per-axis scale


class AeroEstimator:
    """Online wind and aerodynamic force from the slow external force (one airborne sample at a time)."""

    __slots__ = ("_alpha_dt", "_alphas", "_bounded", "_d", "_dinv", "_hist", "_k_slow", "_t_first", "_t_start",
                 "_vb_cache",
                 "aero_force_ned", "lag_s", "max_wind_m_s", "spread_tau_s", "torque_bias_b", "torque_residual_b",
                 "track_tau_s", "v_slow_ned", "var_m_z", "var_ned", "wind_ned")

    def __init__(self, drag_b: Vec3, *, k_slow_rad_s: float, track_tau_s: float, spread_tau_s: float,
                 max_wind_m_s: float, lag_s: float) -> None:
        for name, v in (("k_slow_rad_s", k_slow_rad_s), ("track_tau_s", track_tau_s), ("lag_s", lag_s),
                        ("spread_tau_s", spread_tau_s), ("max_wind_m_s", max_wind_m_s)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"AeroEstimator.{name} must be a finite number > 0, got {v!r}")
        if len(drag_b) != 3 or not all(math.isfinite(x) and x >= 0.0 for x in drag_b):
            raise ValueError(f"AeroEstimator: drag coefficients must be three finite numbers >= 0, got {drag_b!r}")
        self._d: Vec3 = (float(drag_b[0]), float(drag_b[1]), float(drag_b[2]))
        # 0: no drag model along that body axis (the slow force is tracked as it is)
        self._dinv: Vec3 = (1.0 / self._d[0] if self._d[0] > 0.0 else 0.0,
                            1.0 / self._d[1] if self._d[1] > 0.0 else 0.0,
                            1.0 / self._d[2] if self._d[2] > 0.0 else 0.0)
        self._bounded = all(x > 0.0 for x in self._d)  # a wind in m/s on every axis: bounded at max_wind_m_s
        self._k_slow = k_slow_rad_s
        self.track_tau_s = track_tau_s
        self.spread_tau_s = spread_tau_s
        self.max_wind_m_s = max_wind_m_s
        self.lag_s = lag_s
        # (t, wind, torque bias) of the last lag_s: the oldest is the reference
        self._hist: deque[tuple[float, Vec3, Vec3]] = deque()
        self.reset()

    def reset(self) -> None:
        """Forget the wind and the spread (a new run)."""
        self.wind_ned: Vec3 = _Z3  # m/s (along a drag-less axis: N)
        self.aero_force_ned: Vec3 = _Z3  # N, the aerodynamic force at the last sample
        self.v_slow_ned: Vec3 = _Z3
        self.var_ned: Vec3 = _Z3  # per-axis mean square of the quiet residual, N^2
        self.torque_bias_b: Vec3 = _Z3  # the slowly varying torque learnt on quiet samples (N m, body)
        self.torque_residual_b: Vec3 = _Z3  # the slow torque less the reference torque bias, last sample
        self.var_m_z = 0.0  # mean square of the quiet torque residual's yaw axis, (N m)^2
        self._t_start = math.nan  # first sample of the current tracking (nan: seed it on the next sample)
        self._t_first = math.nan  # first sample since the reset (the running means count from it)
        self._hist.clear()
        self._alpha_dt = math.nan
        self._alphas = (0.0, 0.0, 0.0)  # velocity low-pass, wind tracker, spread
        # (R, v_slow, R^T v_slow) of the last residual(): learn() on the same sample reuses it
        self._vb_cache: tuple[Mat3, Vec3, float, float, float] | None = None

    def restart(self) -> None:
        """A new flight (after a take-off) or a new thrust model: the wind is seeded again from the next
        sample's force; the spread is the air's and is kept."""
        self._t_start = math.nan
        self._hist.clear()

    def hold(self, t_s: float) -> None:
        """A contact opened at ``t_s``: the wind goes back to the reference its residual was measured against
        (the contact's force was not yet learnt as wind), until :meth:`learn` is called again."""
        if self._hist:
            _, self.wind_ned, self.torque_bias_b = self._hist[0]
            self._hist.clear()
        self._hist.append((t_s, self.wind_ned, self.torque_bias_b))

    @property
    def reference_wind_ned(self) -> Vec3:
        """The wind estimate of ``lag_s`` before: the one the residual is taken against (m/s, NED)."""
        return self._hist[0][1] if self._hist else self.wind_ned

    @property
    def spread_m_z(self) -> float:
        """RMS of the torque residual's yaw axis on quiet samples, N m."""
        return math.sqrt(self.var_m_z)

    @property
    def spread_ned(self) -> Vec3:
        """Per-axis RMS of the residual on quiet samples, N."""
        v = self.var_ned
        return (math.sqrt(v[0]), math.sqrt(v[1]), math.sqrt(v[2]))

    def residual(self, t_s: float, dt_s: float, f_slow_ned: Vec3, q_ned_b: Quat, vel_ned: Vec3 | None, *,
                 rot_ned_b: Mat3 | None = None, m_slow_b: Vec3 = _Z3) -> Vec3:
        """The slow force minus the aerodynamic force of the current wind estimate (N, NED); also updates
        :attr:`aero_force_ned`, the slow velocity and :attr:`torque_residual_b` (the slow torque ``m_slow_b``
        less the reference torque bias). Starts the tracker on its first sample.

        ``rot_ned_b``: ``rot_f(q_ned_b)`` when the caller has it already (the per-sample path computes it once
        for this and :meth:`learn`). The drag model is unrolled here (same operations, same order as
        :meth:`_force`): this runs on every airborne IMU sample."""
        if dt_s != self._alpha_dt:
            self._alpha_dt = dt_s
            self._alphas = (-math.expm1(-self._k_slow * dt_s), -math.expm1(-dt_s / self.track_tau_s),
                            -math.expm1(-dt_s / self.spread_tau_s))
        vs = self.v_slow_ned
        if vel_ned is not None:
            a_v = self._alphas[0]
            vs = self.v_slow_ned = (vs[0] + a_v * (vel_ned[0] - vs[0]), vs[1] + a_v * (vel_ned[1] - vs[1]),
                                    vs[2] + a_v * (vel_ned[2] - vs[2]))
        R = rot_f(q_ned_b) if rot_ned_b is None else rot_ned_b
        if not math.isfinite(self._t_start):
            self._t_start = t_s
            if not math.isfinite(self._t_first):
                self._t_first = t_s
            self.wind_ned = self._implied(R, f_slow_ned, vs)
            self.torque_bias_b = m_slow_b
            self._hist.clear()
        h = self._hist
        t_ref_s = t_s - self.lag_s
        while len(h) > 1 and h[1][0] <= t_ref_s:
            h.popleft()
        if h:
            _, w, mb = h[0]
        else:
            w, mb = self.wind_ned, self.torque_bias_b
        self.torque_residual_b = (m_slow_b[0] - mb[0], m_slow_b[1] - mb[1], m_slow_b[2] - mb[2])
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = R
        v0, v1, v2 = vs
        w0, w1, w2 = w
        # body-axis ground velocity (R^T v), kept for learn() on the same sample (same R, same v_slow)
        vb0 = r0 * v0 + r3 * v1 + r6 * v2
        vb1 = r1 * v0 + r4 * v1 + r7 * v2
        vb2 = r2 * v0 + r5 * v1 + r8 * v2
        self._vb_cache = (R, vs, vb0, vb1, vb2)
        wb0 = r0 * w0 + r3 * w1 + r6 * w2
        wb1 = r1 * w0 + r4 * w1 + r7 * w2
        wb2 = r2 * w0 + r5 * w1 + r8 * w2
        d0, d1, d2 = self._d
        x0 = d0 * (wb0 - vb0) if d0 > 0.0 else wb0
        x1 = d1 * (wb1 - vb1) if d1 > 0.0 else wb1
        x2 = d2 * (wb2 - vb2) if d2 > 0.0 else wb2
        fa0 = r0 * x0 + r1 * x1 + r2 * x2
        fa1 = r3 * x0 + r4 * x1 + r5 * x2
        fa2 = r6 * x0 + r7 * x1 + r8 * x2
        self.aero_force_ned = (fa0, fa1, fa2)
        return (f_slow_ned[0] - fa0, f_slow_ned[1] - fa1, f_slow_ned[2] - fa2)

    def learn(self, t_s: float, f_slow_ned: Vec3, q_ned_b: Quat, r_ned: Vec3, scale_ned: Vec3, *,
              rot_ned_b: Mat3 | None = None, m_slow_b: Vec3 = _Z3, scale_m: float | None = None) -> None:
        """A sample without a contact or an impact: the wind follows the slow force and the torque bias the
        slow torque ``m_slow_b``; the spreads take the residuals :meth:`residual` computed for it, clipped at
        ``SPREAD_CLIP`` times ``scale_ned`` (force, per axis) and ``scale_m`` (the yaw torque; None: its spread
        is not updated).

        ``rot_ned_b`` as in :meth:`residual`. The implied wind is unrolled (same operations, same order as
        :meth:`_implied`), reusing the body-axis velocity :meth:`residual` computed with the same rotation."""
        _, a_w, a_s = self._alphas
        alpha_dt = self._alpha_dt
        elapsed = t_s - self._t_first
        if elapsed < self.track_tau_s:  # a running mean until the time constant is reached
            a_run = alpha_dt / (elapsed + alpha_dt)
            if a_run > a_w:
                a_w = a_run
        R = rot_f(q_ned_b) if rot_ned_b is None else rot_ned_b
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = R
        vs = self.v_slow_ned
        c = self._vb_cache
        if c is not None and c[0] is R and c[1] is vs:
            vb0, vb1, vb2 = c[2], c[3], c[4]
        else:
            v0, v1, v2 = vs
            vb0 = r0 * v0 + r3 * v1 + r6 * v2
            vb1 = r1 * v0 + r4 * v1 + r7 * v2
            vb2 = r2 * v0 + r5 * v1 + r8 * v2
        f0, f1, f2 = f_slow_ned
        fb0 = r0 * f0 + r3 * f1 + r6 * f2
        fb1 = r1 * f0 + r4 * f1 + r7 * f2
        fb2 = r2 * f0 + r5 * f1 + r8 * f2
        d0, d1, d2 = self._d
        di = self._dinv
        x0 = vb0 + di[0] * fb0 if d0 > 0.0 else fb0
        x1 = vb1 + di[1] * fb1 if d1 > 0.0 else fb1
        x2 = vb2 + di[2] * fb2 if d2 > 0.0 else fb2
        wi0 = r0 * x0 + r1 * x1 + r2 * x2
        wi1 = r3 * x0 + r4 * x1 + r5 * x2
        wi2 = r6 * x0 + r7 * x1 + r8 * x2
        w0, w1, w2 = self.wind_ned
        w0 = w0 + a_w * (wi0 - w0)
        w1 = w1 + a_w * (wi1 - w1)
        w2 = w2 + a_w * (wi2 - w2)
        if self._bounded:
            n = math.sqrt(w0 ** 2 + w1 ** 2 + w2 ** 2)
            if n > self.max_wind_m_s:
                s = self.max_wind_m_s / n
                w0, w1, w2 = w0 * s, w1 * s, w2 * s
        w = self.wind_ned = (w0, w1, w2)
        b = self.torque_bias_b
        b = self.torque_bias_b = (b[0] + a_w * (m_slow_b[0] - b[0]), b[1] + a_w * (m_slow_b[1] - b[1]),
                                  b[2] + a_w * (m_slow_b[2] - b[2]))
        self._hist.append((t_s, w, b))
        if self.spread_tau_s > elapsed:
            a_run = alpha_dt / (elapsed + alpha_dt)
            if a_run > a_s:
                a_s = a_run
        v = self.var_ned
        k = SPREAD_CLIP * SPREAD_CLIP
        c0, c1, c2 = k * scale_ned[0] ** 2, k * scale_ned[1] ** 2, k * scale_ned[2] ** 2
        e0, e1, e2 = r_ned[0] ** 2, r_ned[1] ** 2, r_ned[2] ** 2
        self.var_ned = (v[0] + a_s * ((c0 if c0 < e0 else e0) - v[0]), v[1] + a_s * ((c1 if c1 < e1 else e1) - v[1]),
                        v[2] + a_s * ((c2 if c2 < e2 else e2) - v[2]))
        if scale_m is not None:
            c0 = k * scale_m * scale_m
            e2 = self.torque_residual_b[2] ** 2
            self.var_m_z += a_s * ((c0 if c0 < e2 else e2) - self.var_m_z)

    # ------------------------------------------------------------------ the drag model
    def _implied(self, R: Mat3, f_ned: Vec3, v_ned: Vec3) -> Vec3:
        """The wind that explains ``f_ned`` at ground velocity ``v_ned``: v + R D^-1 R^T f (a drag-less body
        axis keeps the force itself)."""
        fb = mat_t_vec_f(R, f_ned)
        vb = mat_t_vec_f(R, v_ned)
        d, di = self._d, self._dinv
        return mat_vec_f(R, (vb[0] + di[0] * fb[0] if d[0] > 0.0 else fb[0],
                             vb[1] + di[1] * fb[1] if d[1] > 0.0 else fb[1],
                             vb[2] + di[2] * fb[2] if d[2] > 0.0 else fb[2]))

    def _force(self, R: Mat3, w_ned: Vec3, v_ned: Vec3) -> Vec3:
        """The aerodynamic force R D R^T (w - v) (a drag-less body axis: the tracked force itself)."""
        wb = mat_t_vec_f(R, w_ned)
        vb = mat_t_vec_f(R, v_ned)
        d = self._d
        return mat_vec_f(R, (d[0] * (wb[0] - vb[0]) if d[0] > 0.0 else wb[0],
                             d[1] * (wb[1] - vb[1]) if d[1] > 0.0 else wb[1],
                             d[2] * (wb[2] - vb[2]) if d[2] > 0.0 else wb[2]))
