"""The streaming front end shared by every estimator kind.

One IMU sample drives one step. Attitude, motor outputs / setpoint and local
position arrive separately with their own timestamps and are zero-order held
(the latest sample with ``t <= t_imu``; samples ahead of the IMU wait in a
queue), each with a freshness limit. Order of a step:

1. IMU values finite and plausible, else NON_FINITE / OUT_OF_RANGE (skipped).
2. ``dt`` from the timestamps: ``dt <= 0`` is NON_POSITIVE_DT (skipped) or, when
   time went back more than ``backwards_tol_s``, TIME_BACKWARDS (full reset:
   estimator state and all held streams); ``dt > max_gap_s`` is GAP (the run
   restarts from this sample, which yields no estimate).
3. Freshness of attitude, input wrench and (if required) velocity, else
   STALE_* (skipped).
4. Kind-specific update; a non-finite result is NUMERIC (reset).

A skipped sample leaves the state untouched; the next accepted sample
integrates over the whole interval since the last accepted one, which the
exact discretisations handle. Every accepted step returns a WrenchEstimate;
``valid`` is False for ``warmup_s`` after a (re)start. Nothing non-finite
leaves: inputs are range-gated and results checked.

Hot path in plain floats and tuples (a numpy 3-vector costs ~25x more per call).
"""

from __future__ import annotations

import logging
import math
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from companion.core.estimation.calibration import ThrustScaleCalibrator
from companion.core.estimation.enums import CalibrationStatus, EstimatorKind, InputModel, RejectReason
from companion.core.estimation.inputs import (
    ZERO6,
    HeldStream,
    InputChannel,
    MotorMap,
    Wrench6,
    allocations,
    setpoint_command,
)
from companion.core.estimation.outputs import CalibrationEvent, EstimatorStats, WrenchEstimate, make_wrench_estimate
from companion.core.estimation.params import THRUST_SCALE_MAX, THRUST_SCALE_MIN, EstimatorParams
from companion.core.frames import FloatArray, Mat3, Quat, Vec3, rot_f
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs, ThrustSetpoint
from companion.core.vehicle import VehicleParams

log = logging.getLogger(__name__)

_INF = math.inf
CALIB_PERIOD_S = 0.01  # the thrust-scale phase detector runs at <= 100 Hz (the batch form feeds it alike)
InputSample = AttitudeSample | MotorOutputs | LocalPosition | ThrustSetpoint
# what the front end hands the kind-specific part: t, dt, first sample of a run, after a gap, q, R_ned_b,
# specific force at the centre of mass, gyro, velocity (None: stale), its time, position sequence number,
# control wrench (the command's at a start, else the mean over the interval)
_Front = tuple[float, float, bool, bool, Quat, Mat3, Vec3, Vec3, "Vec3 | None", float, int, Wrench6]


class StepContext(NamedTuple):
    """One accepted IMU sample as the kind-specific update sees it (``_core_start`` / ``_core_update``).

    The interval is ``(t_s - dt_s, t_s]``; at the start of a run ``dt_s`` is 0, the ``*_prev`` fields
    equal the current ones and ``wrench_b`` is the command in effect (not a mean).
    """

    t_s: float  # IMU sample time, s
    dt_s: float  # sample period, s (0 at a start)
    R: Mat3  # attitude at t_s, body-to-NED, row-major
    R_prev: Mat3  # attitude at the previous sample
    accel_b: Vec3  # specific force at the centre of mass (lever arm removed), m/s^2, mean over the interval
    gyro_b: Vec3  # body rates, rad/s
    gyro_prev_b: Vec3  # body rates at the previous sample
    wrench_b: Wrench6  # control wrench [f_b; m_b] (N, N m), mean over the interval
    drag_b: Vec3 | None  # modelled body drag f_drag_b (N) when a fresh velocity is held and drag is on
    vel_ned: Vec3 | None  # the held velocity (m/s), None when stale
    vel_t_s: float  # its timestamp, s
    vel_new: bool  # the held velocity arrived since the previous step


_new_context = tuple.__new__  # StepContext without its keyword-checking constructor (the per-sample path)


def _mat3(a: npt.ArrayLike) -> Mat3:
    m = np.asarray(a, dtype=float)
    return (
        float(m[0, 0]),
        float(m[0, 1]),
        float(m[0, 2]),
        float(m[1, 0]),
        float(m[1, 1]),
        float(m[1, 2]),
        float(m[2, 0]),
        float(m[2, 1]),
        float(m[2, 2]),
    )


def _vec3(a: FloatArray) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))


class StreamingEstimator:
    """Base class: alignment, gating, lever arm, calibration; subclasses implement the wrench update.

    Subclass contract: ``_core_reset()``, ``_core_start(...)`` and
    ``_core_update(...)``, each given one :class:`StepContext`, set ``self._f`` (force, NED) and
    ``self._tb`` (torque, body) and, optionally, ``self._cov``.
    """

    kind: EstimatorKind = EstimatorKind.HYBRID
    needs_velocity: bool = False

    def __init__(self, vehicle: VehicleParams, params: EstimatorParams | None = None) -> None:
        if not isinstance(vehicle, VehicleParams):
            raise TypeError("vehicle must be a VehicleParams")
        p = params if params is not None else EstimatorParams()
        if not isinstance(p, EstimatorParams):
            raise TypeError("params must be an EstimatorParams")
        self.vehicle = vehicle
        self.params = p
        g = p.gating
        self._m = float(vehicle.mass_kg)
        self._I: Mat3 = _mat3(vehicle.inertia_kg_m2)
        self._I_inv: Mat3 = _mat3(np.linalg.inv(vehicle.inertia_kg_m2))
        self._kf = float(p.k_i_force_rad_s)
        self._km = float(p.k_i_torque_rad_s)
        self._max_a2 = g.max_accel_m_s2**2
        self._max_g2 = g.max_gyro_rad_s**2
        self._max_v2 = g.max_speed_m_s**2
        self._max_thrust = g.max_thrust_factor * vehicle.thrust_max_n
        self._age_att = g.max_age_attitude_s
        self._age_in = g.max_age_input_s
        self._age_pos = g.max_age_position_s
        self._max_gap = g.max_gap_s
        self._back_tol = g.backwards_tol_s
        self._quat_tol = g.quat_norm_tol
        self._warmup = p.warmup_effective_s

        r = np.asarray(vehicle.imu_pos_b, dtype=float)
        self._r_imu: Vec3 = _vec3(r)
        self.lever_arm = bool(np.any(r != 0.0)) if p.lever_arm is None else p.lever_arm
        d = np.asarray(vehicle.drag_lin_b, dtype=float)
        self._d_drag: Vec3 = _vec3(d)
        self.drag = p.drag and bool(np.any(d != 0.0))

        B_m, B_s = allocations(vehicle, p.input_model, p.thrust_scale)
        tau_up, tau_down = vehicle.tau_up_s, vehicle.tau_down_s
        self._motors = InputChannel(B_m, tau_up, tau_down, p.motor_lag, g.max_pending) if B_m is not None else None
        self._setpoint = InputChannel(B_s, tau_up, tau_down, p.motor_lag, g.max_pending) if B_s is not None else None
        self._motor_map = MotorMap(vehicle)
        if self._motors is not None:
            self._motors.fac = float(vehicle.thrust_model_factor)  # the curve its speeds are mapped through
        self._model_ratio = 1.0  # a learned thrust model's scale / params.thrust_scale (set_thrust_model)
        self.torque_known = p.input_model is not InputModel.SETPOINT
        _identity: Quat = (1.0, 0.0, 0.0, 0.0)
        self._att: HeldStream[tuple[Quat, Mat3]] = HeldStream(g.max_pending, (_identity, rot_f(_identity)))
        self._pos: HeldStream[Vec3] = HeldStream(g.max_pending, (0.0, 0.0, 0.0))
        self._calib: ThrustScaleCalibrator | None = None
        if p.calibration.enabled:
            rotors = p.input_model is InputModel.MOTOR_OUTPUTS  # the learner needs each rotor's output
            self._calib = ThrustScaleCalibrator(
                p.calibration, self._m, p.thrust_scale,
                thrust_max_per_rotor_n=vehicle.thrust_max_per_rotor_n if rotors else None,
                omega_max_rad_s=vehicle.omega_max_rad_s if rotors else None, fac=vehicle.thrust_model_factor)

        self._steps = 0
        self._accepted = 0
        self._resets = 0
        self._rej_steps: dict[RejectReason, int] = dict.fromkeys(RejectReason, 0)
        self._rej_inputs: dict[RejectReason, int] = dict.fromkeys(RejectReason, 0)
        self._renorm = 0
        self.last_reject: RejectReason | None = None

        self._running = False
        self._t_prev = 0.0
        self._t_start = 0.0
        self._g_prev: Vec3 = (0.0, 0.0, 0.0)
        self._R_prev: Mat3 = rot_f((1.0, 0.0, 0.0, 0.0))
        self._pos_seq = -1
        self._f: Vec3 = (0.0, 0.0, 0.0)
        self._tb: Vec3 = (0.0, 0.0, 0.0)
        self._cov: FloatArray | None = None
        self._drag_used = False
        self._calib_dt = 0.0
        self._leader: StreamingEstimator | None = None  # whose input streams this one uses (None: its own)
        self._follower: StreamingEstimator | None = None  # who uses this one's input streams
        self._core_reset()

    # ------------------------------------------------------------ subclass API
    def _core_reset(self) -> None:
        raise NotImplementedError

    def _core_start(self, c: StepContext) -> None:
        """The first sample of a run (``c.dt_s == 0``): set the residuals' initial state."""
        raise NotImplementedError

    def _core_update(self, c: StepContext) -> None:
        """One interval: update ``self._f`` / ``self._tb`` (and ``self._cov``)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ inputs
    def push(self, sample: InputSample, twin: StreamingEstimator | None = None) -> RejectReason | None:
        """Queue an attitude, motor-output, setpoint or position sample; the reason if rejected.

        ``twin``: another estimator for which :meth:`shares_inputs_with` holds; the sample is
        checked and converted once and queued in both (each counts its own rejections).
        """
        if isinstance(sample, AttitudeSample):
            return self.push_attitude(sample, twin)
        if isinstance(sample, MotorOutputs):
            return self.push_motors(sample, twin)
        if isinstance(sample, LocalPosition):
            return self.push_position(sample, twin)
        if isinstance(sample, ThrustSetpoint):
            return self.push_setpoint(sample, twin)
        raise TypeError(f"cannot push a {type(sample).__name__}; IMU samples go to step()")

    def shares_inputs_with(self, other: StreamingEstimator) -> bool:
        """True when ``other`` checks and converts every input sample exactly as this estimator does
        (same vehicle, input gates and allocation), so one push may feed both (``twin``)."""
        def same(a: InputChannel | None, b: InputChannel | None) -> bool:
            return (a is None) == (b is None) and (a is None or b is None or a.cols == b.cols)

        return (
            self.vehicle is other.vehicle
            and self._quat_tol == other._quat_tol
            and self._max_v2 == other._max_v2
            and self._max_thrust == other._max_thrust
            and same(self._motors, other._motors)
            and same(self._setpoint, other._setpoint)
        )

    def _reject_input(self, reason: RejectReason, twin: StreamingEstimator | None = None) -> RejectReason:
        self._rej_inputs[reason] += 1
        if twin is not None:
            twin._rej_inputs[reason] += 1
        return reason

    def push_attitude(self, s: AttitudeSample, twin: StreamingEstimator | None = None) -> RejectReason | None:
        t = s.t_s
        w, x, y, z = s.q_ned_b
        n2 = w * w + x * x + y * y + z * z
        # a finite sum means finite terms; else look closer (huge finite values overflow)
        if not math.isfinite(t + n2) and not (math.isfinite(t) and math.isfinite(w) and math.isfinite(x)
                                              and math.isfinite(y) and math.isfinite(z)):
            return self._reject_input(RejectReason.NON_FINITE, twin)
        n = math.sqrt(n2)
        if not abs(n - 1.0) <= self._quat_tol:
            return self._reject_input(RejectReason.BAD_QUATERNION, twin)
        q: Quat = s.q_ned_b
        if abs(n - 1.0) > 1e-12:
            q = (w / n, x / n, y / n, z / n)
            self._renorm += 1
            if twin is not None:
                twin._renorm += 1
        payload = (q, rot_f(q))
        if twin is None and (self._follower is not None or self._leader is not None):
            self._unshare()
        self._att.push(t, payload)
        if twin is not None and twin._att is not self._att:
            twin._att.push(t, payload)
        return None

    def push_motors(self, s: MotorOutputs, twin: StreamingEstimator | None = None) -> RejectReason | None:
        ch = self._motors
        if ch is None:
            return None  # not used by this input model
        t = s.t_s
        if not math.isfinite(t):
            return self._reject_input(RejectReason.NON_FINITE, twin)
        if not math.isfinite(t + sum(s.outputs)):  # a finite sum means finite terms; else look closer
            for v in s.outputs:
                if not math.isfinite(v):
                    return self._reject_input(RejectReason.NON_FINITE, twin)
        cmd = self._motor_map.commands(s.outputs)
        if cmd is None:
            return self._reject_input(RejectReason.WRONG_SIZE, twin)
        if twin is None and (self._follower is not None or self._leader is not None):
            self._unshare()
        entry = ch.push(t, cmd)
        if twin is not None and twin._motors is not None and twin._motors is not ch:
            twin._motors.push_entry(entry)
        return None

    def push_setpoint(self, s: ThrustSetpoint, twin: StreamingEstimator | None = None) -> RejectReason | None:
        ch = self._setpoint
        if ch is None:
            return None
        t, thrust = s.t_s, s.thrust_n
        if not (math.isfinite(t) and math.isfinite(thrust)):
            return self._reject_input(RejectReason.NON_FINITE, twin)
        if not -1e-6 <= thrust <= self._max_thrust:
            return self._reject_input(RejectReason.OUT_OF_RANGE, twin)
        if twin is None and (self._follower is not None or self._leader is not None):
            self._unshare()
        entry = ch.push(t, setpoint_command(self.vehicle, thrust))
        if twin is not None and twin._setpoint is not None and twin._setpoint is not ch:
            twin._setpoint.push_entry(entry)
        return None

    def push_position(self, s: LocalPosition, twin: StreamingEstimator | None = None) -> RejectReason | None:
        t = s.t_s
        vx, vy, vz = s.vel_ned
        px, py, pz = s.pos_ned
        # (a sum of huge finite values can overflow: look closer before calling it non-finite)
        if not (math.isfinite(t) and math.isfinite(vx + vy + vz) and math.isfinite(px + py + pz)) and not all(
            math.isfinite(v) for v in (t, vx, vy, vz, px, py, pz)
        ):
            return self._reject_input(RejectReason.NON_FINITE, twin)
        if not vx * vx + vy * vy + vz * vz <= self._max_v2:
            return self._reject_input(RejectReason.OUT_OF_RANGE, twin)
        if twin is None and (self._follower is not None or self._leader is not None):
            self._unshare()
        self._pos.push(t, s.vel_ned)
        if twin is not None and twin._pos is not self._pos:
            twin._pos.push(t, s.vel_ned)
        return None

    # ------------------------------------------------------------------- step
    def _reject(self, reason: RejectReason) -> WrenchEstimate | None:
        self._rej_steps[reason] += 1
        self.last_reject = reason
        return None

    def _reject_front(self, reason: RejectReason) -> _Front | None:
        self._reject(reason)
        return None

    def _reset_run(self) -> None:
        if self._running:
            self._resets += 1
            log.debug("%s estimator reset", self.kind.value)
        self._running = False
        self._calib_dt = 0.0
        self._core_reset()
        if self._calib is not None:
            self._calib.reset_phase()

    def reset(self) -> None:
        """Forget the estimator state and every held input sample (counters are kept). Idempotent."""
        self._unshare()
        self._reset_all()

    def _reset_all(self) -> None:
        self._reset_run()
        self._att.clear()
        self._pos.clear()
        if self._motors is not None:
            self._motors.clear()
        if self._setpoint is not None:
            self._setpoint.clear()

    # ------------------------------------------------- a follower's input streams
    # A *follower* (the pipeline's per-sample estimator) may share the input front end of a *leader* (the
    # user's estimator): same streams, so every sample is queued, aligned and integrated once
    # (:meth:`step_pair`). Any other call on either of them first gives the follower its own copy of the
    # streams (:meth:`_unshare`), after which the two run independently, as if never shared.
    def front_end_matches(self, other: StreamingEstimator) -> bool:
        """True when ``other``'s front end (input checks, alignment, freshness, input integration,
        lever arm) is configured as this one's; only the IMU range gates may differ."""
        def same(a: InputChannel | None, b: InputChannel | None) -> bool:
            if a is None or b is None:
                return a is b
            return a.cols == b.cols and a.config == b.config

        return (
            self.shares_inputs_with(other)
            and same(self._motors, other._motors)
            and same(self._setpoint, other._setpoint)
            and (self._age_att, self._age_in, self._age_pos, self._max_gap, self._back_tol)
            == (other._age_att, other._age_in, other._age_pos, other._max_gap, other._back_tol)
            and self.lever_arm == other.lever_arm
            and self._r_imu == other._r_imu
            and self.needs_velocity == other.needs_velocity
            and self._att.max_pending == other._att.max_pending
            and self._pos.max_pending == other._pos.max_pending
        )

    def share_front_end(self, follower: StreamingEstimator) -> bool:
        """Let ``follower`` use this estimator's input streams (both freshly reset or in the same state).

        Only between two estimators that are new or reset (no run, no held sample) and
        :meth:`front_end_matches`; returns whether the streams are now shared.
        """
        if (follower is self or self._follower is not None or self._leader is not None
                or follower._leader is not None or follower._follower is not None
                or self._running or follower._running or not self._streams_empty() or not follower._streams_empty()
                or not self.front_end_matches(follower)):
            return False
        follower._att, follower._pos = self._att, self._pos
        follower._motors, follower._setpoint = self._motors, self._setpoint
        follower._leader = self
        self._follower = follower
        return True

    def _streams_empty(self) -> bool:
        chans = [c for c in (self._motors, self._setpoint) if c is not None]
        return (not self._att.pending and self._att.held_t == -_INF and not self._pos.pending
                and self._pos.held_t == -_INF and all(not c.pending and c.held_t == -_INF for c in chans))

    @property
    def sharing(self) -> bool:
        """Input streams shared with a leader or a follower."""
        return self._follower is not None or self._leader is not None

    def _unshare(self) -> None:
        lead = self._leader if self._leader is not None else self
        f = lead._follower
        if f is None:
            return
        f._att = lead._att.copy()
        f._pos = lead._pos.copy()
        f._motors = lead._motors.copy() if lead._motors is not None else None
        f._setpoint = lead._setpoint.copy() if lead._setpoint is not None else None
        f._leader = None
        lead._follower = None

    # ------------------------------------------------------------------- step
    def step(
        self,
        imu: ImuSample,
        attitude: AttitudeSample | None = None,
        motors: MotorOutputs | None = None,
        position: LocalPosition | None = None,
        setpoint: ThrustSetpoint | None = None,
    ) -> WrenchEstimate | None:
        """Push any given input samples, then run one estimator step on ``imu``.

        Returns None when the step is rejected (``last_reject`` says why).
        """
        if self._follower is not None or self._leader is not None:
            self._unshare()
        if attitude is not None:
            self.push_attitude(attitude)
        if motors is not None:
            self.push_motors(motors)
        if position is not None:
            self.push_position(position)
        if setpoint is not None:
            self.push_setpoint(setpoint)
        self._steps += 1
        reason = self._gate(imu)
        if reason is not None:
            return self._reject(reason)
        fr = self._front(imu)
        if fr is None:
            return None
        return self._back(fr)

    def step_pair(self, imu: ImuSample, follower: StreamingEstimator
                  ) -> tuple[WrenchEstimate | None, WrenchEstimate | None]:
        """``(self.step(imu), follower.step(imu))``, the shared front end run once when the two share it."""
        f = follower
        if self._follower is not f:
            return self.step(imu), f.step(imu)
        self._steps += 1
        f._steps += 1
        rl = self._gate(imu)
        rf = f._gate(imu)
        if rl is not rf:  # the range gates differ (an impact): from here on, each its own streams
            self._unshare()
            el = self._reject(rl) if rl is not None else self._step_gated(imu)
            ef = f._reject(rf) if rf is not None else f._step_gated(imu)
            return el, ef
        if rl is not None:
            return self._reject(rl), f._reject(rl)
        fr = self._front(imu)
        if fr is None:  # rejected by the front end: the follower's would have done the same
            r = self.last_reject
            assert r is not None
            if r is RejectReason.TIME_BACKWARDS or r is RejectReason.GAP:
                f._reset_run()  # as its own front end would have (the shared streams are already cleared)
            return None, f._reject(r)
        if fr[3]:  # a gap: the front end restarted the run
            f._reset_run()
        el = self._back(fr)
        ef = f._back(fr)
        if self._running is not f._running or self._t_prev != f._t_prev:
            self._unshare()  # one of them reset (a non-finite result): their front ends part from here
        return el, ef

    def _step_gated(self, imu: ImuSample) -> WrenchEstimate | None:
        fr = self._front(imu)
        if fr is None:
            return None
        return self._back(fr)

    def _gate(self, imu: ImuSample) -> RejectReason | None:
        """IMU values finite and in range (NaN fails every comparison, so one chained test covers both)."""
        ax, ay, az = imu.accel_b
        gx, gy, gz = imu.gyro_b
        if not (ax * ax + ay * ay + az * az <= self._max_a2 and gx * gx + gy * gy + gz * gz <= self._max_g2):
            finite = all(math.isfinite(v) for v in (ax, ay, az, gx, gy, gz))
            return RejectReason.OUT_OF_RANGE if finite else RejectReason.NON_FINITE
        if not -_INF < imu.t_s < _INF:
            return RejectReason.NON_FINITE
        return None

    def _front(self, imu: ImuSample) -> _Front | None:
        """Time, alignment, freshness, input integration and lever arm of a gated sample (None: rejected)."""
        t = imu.t_s
        a = imu.accel_b
        g = imu.gyro_b
        gap = False
        if self._running:
            dt = t - self._t_prev
            if dt <= 0.0:
                if dt < -self._back_tol:  # autopilot reboot: old held samples are on the old clock
                    self._reset_all()
                    return self._reject_front(RejectReason.TIME_BACKWARDS)
                return self._reject_front(RejectReason.NON_POSITIVE_DT)
            if dt > self._max_gap:
                self._reset_run()
                gap = True
        else:
            dt = 0.0

        att = self._att
        pend = att.pending
        while pend and pend[0][0] <= t:  # HeldStream.advance_to, inlined (hot path)
            att.held_t, att.held = pend.popleft()
            att.seq += 1
        if not 0.0 <= t - att.held_t <= self._age_att:
            return self._reject_front(RejectReason.GAP if gap else RejectReason.STALE_ATTITUDE)
        q, R = att.held
        ch_m = self._motors
        if ch_m is not None:
            cp = ch_m.pending
            ts = ch_m.held_t if not cp or cp[0][0] > t else ch_m.time_at(t)
            if not 0.0 <= t - ts <= self._age_in:
                return self._reject_front(RejectReason.GAP if gap else RejectReason.STALE_INPUT)
        ch_s = self._setpoint
        if ch_s is not None and not 0.0 <= t - ch_s.time_at(t) <= self._age_in:
            return self._reject_front(RejectReason.GAP if gap else RejectReason.STALE_INPUT)
        pos = self._pos
        ppend = pos.pending
        while ppend and ppend[0][0] <= t:
            pos.held_t, pos.held = ppend.popleft()
            pos.seq += 1
        vel_t = pos.held_t
        vel: Vec3 | None = pos.held if 0.0 <= t - vel_t <= self._age_pos else None
        if vel is None and self.needs_velocity:
            return self._reject_front(RejectReason.GAP if gap else RejectReason.STALE_VELOCITY)

        if not self._running or gap:
            w = ZERO6  # the wrench of the command in effect now
            if ch_m is not None:
                w = ch_m.start(t)
            if ch_s is not None:
                ns = ch_s.start(t)
                w = (w[0] + ns[0], w[1] + ns[1], w[2] + ns[2], w[3], w[4], w[5])
            a_cm = self._lever(a, g, 0.0, 0.0, 0.0) if self.lever_arm else a
            return (t, dt, True, gap, q, R, a_cm, g, vel, vel_t, pos.seq, w)

        t_prev = self._t_prev
        if ch_m is not None:  # the mean over the interval
            w = ch_m.advance(t_prev, t)
            if ch_s is not None:
                avs = ch_s.advance(t_prev, t)
                w = (w[0] + avs[0], w[1] + avs[1], w[2] + avs[2], w[3], w[4], w[5])
        elif ch_s is not None:
            w = ch_s.advance(t_prev, t)
        else:  # pragma: no cover - every input model has a channel
            w = ZERO6
        if self.lever_arm:
            g_prev = self._g_prev
            inv = 1.0 / dt
            a_cm = self._lever(a, g, (g[0] - g_prev[0]) * inv, (g[1] - g_prev[1]) * inv, (g[2] - g_prev[2]) * inv)
        else:
            a_cm = a
        return (t, dt, False, gap, q, R, a_cm, g, vel, vel_t, pos.seq, w)

    def _back(self, fr: _Front) -> WrenchEstimate | None:
        """The kind-specific update on a front end's result, calibration and the estimate."""
        t, dt, first, gap, q, R, a_cm, g, vel, vel_t, seq, w = fr
        drag_b: Vec3 | None = None
        if vel is not None and self.drag:
            vx, vy, vz = vel
            dx, dy, dz = self._d_drag
            # f_drag_b = -diag(d) R^T v
            drag_b = (
                -dx * (R[0] * vx + R[3] * vy + R[6] * vz),
                -dy * (R[1] * vx + R[4] * vy + R[7] * vz),
                -dz * (R[2] * vx + R[5] * vy + R[8] * vz),
            )
        self._drag_used = drag_b is not None
        if first:
            self._core_start(_new_context(StepContext, (t, 0.0, R, R, a_cm, g, g, w, drag_b, vel, vel_t, False)))
            self._pos_seq = seq
            self._running = True
            self._t_start = self._t_prev = t
            self._g_prev = g
            self._R_prev = R
            if gap:
                return self._reject(RejectReason.GAP)
            return self._emit(t, 0.0, q, R)

        vel_new = seq != self._pos_seq and vel is not None
        self._core_update(_new_context(StepContext, (t, dt, R, self._R_prev, a_cm, g, self._g_prev, w, drag_b, vel,
                                                     vel_t, vel_new)))
        if vel_new:
            self._pos_seq = seq
        return self._finish(t, dt, q, R, a_cm, g, w, vel)

    def _finish(self, t: float, dt: float, q: Quat, R: Mat3, a: Vec3, g: Vec3, w: Wrench6, vel: Vec3 | None
                ) -> WrenchEstimate | None:
        """After an accepted update (the general and the fused path alike): the previous-sample state, the
        calibrator, the estimate."""
        self._t_prev = t
        self._g_prev = g
        self._R_prev = R
        calib = self._calib
        if calib is not None:
            # The phase detector needs ~100 Hz, not the IMU rate: sub-sample it, each update
            # weighted by the time since the previous one.
            self._calib_dt += dt
            if self._calib_dt >= CALIB_PERIOD_S:
                speed2 = None if vel is None else vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2]
                calib.update(t, self._calib_dt, a, g, R, -w[2], speed2)
                ch = self._motors
                if calib.learner is not None and ch is not None:
                    drag_z = 0.0
                    if vel is not None and self.drag:
                        drag_z = -self._d_drag[2] * (R[2] * vel[0] + R[5] * vel[1] + R[8] * vel[2])
                    calib.learn(t, self._calib_dt, a[2], drag_z, -w[2], R[8], ch.omega if ch.lag else ch.held_cmd)
                self._calib_dt = 0.0
        return self._emit(t, dt, q, R)

    def _lever(self, a: Vec3, g: Vec3, wdx: float, wdy: float, wdz: float) -> Vec3:
        """Specific force at the centre of mass: ``a_cm = a_imu - w' x r - w x (w x r)``."""
        rx, ry, rz = self._r_imu
        gx, gy, gz = g
        cx = gy * rz - gz * ry  # w x r
        cy = gz * rx - gx * rz
        cz = gx * ry - gy * rx
        return (
            a[0] - (wdy * rz - wdz * ry) - (gy * cz - gz * cy),
            a[1] - (wdz * rx - wdx * rz) - (gz * cx - gx * cz),
            a[2] - (wdx * ry - wdy * rx) - (gx * cy - gy * cx),
        )

    def _emit(self, t: float, dt: float, q: Quat, R: Mat3) -> WrenchEstimate | None:
        f = self._f
        tb = self._tb
        fx, fy, fz = f
        tx, ty, tz = tb
        if not math.isfinite(fx + fy + fz + tx + ty + tz):
            self._reset_run()
            return self._reject(RejectReason.NUMERIC)
        self._accepted += 1
        self.last_reject = None
        calib = self._calib
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = R  # one unpacking: cheaper than eighteen subscripts
        return make_wrench_estimate(
            t,
            f,
            (r0 * tx + r1 * ty + r2 * tz, r3 * tx + r4 * ty + r5 * tz, r6 * tx + r7 * ty + r8 * tz),
            tb,
            (r0 * fx + r3 * fy + r6 * fz, r1 * fx + r4 * fy + r7 * fz, r2 * fx + r5 * fy + r8 * fz),
            q,
            dt,
            t - self._t_start >= self._warmup,
            self.torque_known,
            self._drag_used,
            calib.status if calib is not None else CalibrationStatus.UNKNOWN,
            self.kind,
            self._cov,
        )

    # ------------------------------------------------------------- reporting
    @property
    def stats(self) -> EstimatorStats:
        late = dropped = 0
        for ch in (self._motors, self._setpoint):
            if ch is not None:
                late += ch.late
                dropped += ch.dropped
        dropped += self._att.dropped + self._pos.dropped
        return EstimatorStats(
            steps=self._steps,
            accepted=self._accepted,
            resets=self._resets,
            rejected_steps=dict(self._rej_steps),
            rejected_inputs=dict(self._rej_inputs),
            renormalised_quaternions=self._renorm,
            late_inputs=late,
            dropped_inputs=dropped,
        )

    @property
    def rotation_ned_b(self) -> Mat3:
        """``rot_f`` of the attitude of the last accepted step (its estimate's ``q_ned_b``), body to NED."""
        return self._R_prev

    @property
    def calibrator(self) -> ThrustScaleCalibrator | None:
        """The thrust-scale check and thrust-model learner (None: calibration disabled)."""
        return self._calib

    @property
    def thrust_model(self) -> tuple[float, float]:
        """The rotor model in use: (scale x the file's k_f omega_max^2, THR_MDL_FAC)."""
        return (self.params.thrust_scale * self._model_ratio, self._motor_map.fac)

    def set_thrust_model(self, scale: float, fac: float) -> None:
        """Model the rotors as ``scale`` x the vehicle file's thrust on the curve ``fac`` from now on (a learned
        model applied in flight; the calibrator's learner follows it). Channels shared with a leader or
        follower are set once."""
        if not (math.isfinite(scale) and THRUST_SCALE_MIN <= scale <= THRUST_SCALE_MAX):
            raise ValueError(f"thrust model scale must be within [{THRUST_SCALE_MIN:g}, {THRUST_SCALE_MAX:g}], "
                             f"got {scale!r}")
        self._motor_map.set_fac(fac)
        self._model_ratio = scale / self.params.thrust_scale
        for ch in (self._motors, self._setpoint):
            if ch is not None:
                ch.set_scale(self._model_ratio)
        if self._motors is not None:
            v = self.vehicle
            self._motors.remap_curve(fac, v.omega_min_rad_s, v.omega_max_rad_s)
        if self._calib is not None:
            self._calib.set_model(scale, fac)

    @property
    def modelled_thrust_n(self) -> float:
        """The modelled collective thrust of the command held now (N)."""
        ch = self._motors if self._motors is not None else self._setpoint
        return -ch.held_w[2] if ch is not None else 0.0

    @property
    def calibration_status(self) -> CalibrationStatus:
        return self._calib.status if self._calib is not None else CalibrationStatus.UNKNOWN

    @property
    def thrust_scale_estimate(self) -> float | None:
        """The last absolute thrust-scale estimate from a hover window (None before the first)."""
        return self._calib.thrust_scale if self._calib is not None else None

    def drain_events(self) -> list[CalibrationEvent]:
        """Calibration events since the last call, oldest first."""
        if self._calib is None or not self._calib.events:
            return []
        ev = list(self._calib.events)
        self._calib.events.clear()
        return ev

    @property
    def running(self) -> bool:
        return self._running
