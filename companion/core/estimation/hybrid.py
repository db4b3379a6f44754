"""The paper's hybrid wrench estimator, (11)-(13), in docs/THEORY.md's convention.

Force (11), acceleration-based, then a first-order low-pass with ``K_I^f``:

    f_raw = m R a_b - R f_b  [ - R f_drag_b ]      (= m (r'' - g e3) - R f_b - f_drag)
    d/dt f_hat = K_f (f_raw - f_hat)

``a_b`` is the specific force at the centre of mass (lever arm removed by the
front end), averaged over the sample interval as a delta-velocity IMU reports
it, and ``f_b = [0, 0, -T]`` the control force averaged over the same interval.

Torque (12)-(13), momentum observer in body axes (``p = I w``):

    m_hat_b = K_m [ p(t) - p(0) - int_0^t ( m_b - w x (I w) + m_hat_b ) ds ],   m_hat_ned = R m_hat_b

so that ``d/dt m_hat_b = K_m (m_e_b - m_hat_b)``.

Exact discretisation. Over one sample interval ``(t_{k-1}, t_k]`` the rigid
body gives ``p_k - p_{k-1} = int (m_b - w x I w) ds + int m_e ds``, so the mean
external torque over the interval is known exactly from the measurements:

    m_bar_k = (p_k - p_{k-1}) / dt - mean(m_b) + mean(w x I w)

(mean control torque from the input model's exact ZOH / motor-lag integral;
``w x I w`` by the trapezoid rule). For a true torque that is constant over the
interval, ``m_e = m_bar_k``, and the residual ODE ``x' = K (m_e - x)`` has the
exact solution ``x_k = x_{k-1} + (1 - e^{-K dt}) (m_bar_k - x_{k-1})``. Forward
Euler on the integral form of (12) gives the same update with ``K dt`` in place
of ``1 - e^{-K dt}``, which is why it is unstable for ``K dt > 2``; the exact
form is a convex combination for every ``dt``.
"""

from __future__ import annotations

import math

from companion.core.estimation.enums import EstimatorKind, RejectReason
from companion.core.estimation.inputs import Wrench6
from companion.core.estimation.outputs import WrenchEstimate
from companion.core.estimation.params import EstimatorParams
from companion.core.estimation.streaming import StepContext, StreamingEstimator
from companion.core.frames import Mat3, Vec3
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs, ThrustSetpoint
from companion.core.vehicle import VehicleParams


class HybridEstimator(StreamingEstimator):
    """Paper (11)-(13): acceleration-based force, momentum-observer torque. Streaming; see batch.py."""

    kind = EstimatorKind.HYBRID

    def __init__(self, vehicle: VehicleParams, params: EstimatorParams | None = None) -> None:
        super().__init__(vehicle, params)
        # the fused step() covers this configuration (subclasses with their own update use the general path)
        self._fused = (type(self)._core_update is HybridEstimator._core_update and self._setpoint is None
                       and self._motors is not None and not self.lever_arm)

    def _core_reset(self) -> None:
        self._f = (0.0, 0.0, 0.0)
        self._tb = (0.0, 0.0, 0.0)
        self._p_prev: Vec3 = (0.0, 0.0, 0.0)  # I w at the previous step
        self._c_prev: Vec3 = (0.0, 0.0, 0.0)  # w x I w at the previous step
        self._al_dt = math.nan  # the sample period self._al_fm was computed for
        self._al_fm = (0.0, 0.0)

    def _momentum_start(self, g: Vec3) -> None:
        I = self._I
        gx, gy, gz = g
        px = I[0] * gx + I[1] * gy + I[2] * gz
        py = I[3] * gx + I[4] * gy + I[5] * gz
        pz = I[6] * gx + I[7] * gy + I[8] * gz
        self._p_prev = (px, py, pz)
        self._c_prev = (gy * pz - gz * py, gz * px - gx * pz, gx * py - gy * px)
        self._tb = (0.0, 0.0, 0.0)

    def _core_start(self, c: StepContext) -> None:
        g = c.gyro_b
        self._f = (0.0, 0.0, 0.0)  # both residuals start at zero, as the integral of (12) does
        self._momentum_start(g)

    def _momentum_update(self, dt: float, g: Vec3, avg: Wrench6) -> None:
        """Body-axes momentum residual (12), exact for a piecewise-constant external torque."""
        I = self._I
        gx, gy, gz = g
        px = I[0] * gx + I[1] * gy + I[2] * gz
        py = I[3] * gx + I[4] * gy + I[5] * gz
        pz = I[6] * gx + I[7] * gy + I[8] * gz
        cx = gy * pz - gz * py  # w x (I w)
        cy = gz * px - gx * pz
        cz = gx * py - gy * px
        ppx, ppy, ppz = self._p_prev
        cpx, cpy, cpz = self._c_prev
        inv = 1.0 / dt
        # mean external torque over the interval: dp/dt - mean(m_b) + mean(w x I w)
        ex = (px - ppx) * inv - avg[3] + 0.5 * (cx + cpx)
        ey = (py - ppy) * inv - avg[4] + 0.5 * (cy + cpy)
        ez = (pz - ppz) * inv - avg[5] + 0.5 * (cz + cpz)
        al = -math.expm1(-self._km * dt)
        tx, ty, tz = self._tb
        self._tb = (tx + al * (ex - tx), ty + al * (ey - ty), tz + al * (ez - tz))
        self._p_prev = (px, py, pz)
        self._c_prev = (cx, cy, cz)

    def _core_update(self, c: StepContext) -> None:
        self._update(c.dt_s, c.R, c.accel_b, c.gyro_b, c.wrench_b, c.drag_b)

    def _update(self, dt: float, R: Mat3, a: Vec3, g: Vec3, avg: Wrench6, drag_b: Vec3 | None) -> None:
        """(11) and (12)-(13) over one interval: the one definition, for the general and the fused path."""
        m = self._m
        ax, ay, az = a
        f0, f1, f2, m0, m1, m2 = avg
        # (11) in body axes first: R^T f_e = m a_b - f_b - f_drag_b; one rotation to NED.
        bx = m * ax - f0
        by = m * ay - f1
        bz = m * az - f2
        if drag_b is not None:
            bx -= drag_b[0]
            by -= drag_b[1]
            bz -= drag_b[2]
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = R  # one unpacking: cheaper than nine subscripts
        rx = r0 * bx + r1 * by + r2 * bz
        ry = r3 * bx + r4 * by + r5 * bz
        rz = r6 * bx + r7 * by + r8 * bz
        if dt != self._al_dt:  # 1 - e^{-K dt} of force and torque for this sample period (usually the last one's)
            self._al_dt = dt
            self._al_fm = (-math.expm1(-self._kf * dt), -math.expm1(-self._km * dt))
        al, al_m = self._al_fm
        fx, fy, fz = self._f
        self._f = (fx + al * (rx - fx), fy + al * (ry - fy), fz + al * (rz - fz))
        # (12): _momentum_update inlined (the hot path); test_estimation_* checks they agree.
        i0, i1, i2, i3, i4, i5, i6, i7, i8 = self._I
        gx, gy, gz = g
        px = i0 * gx + i1 * gy + i2 * gz
        py = i3 * gx + i4 * gy + i5 * gz
        pz = i6 * gx + i7 * gy + i8 * gz
        cx = gy * pz - gz * py
        cy = gz * px - gx * pz
        cz = gx * py - gy * px
        ppx, ppy, ppz = self._p_prev
        cpx, cpy, cpz = self._c_prev
        inv = 1.0 / dt
        ex = (px - ppx) * inv - m0 + 0.5 * (cx + cpx)
        ey = (py - ppy) * inv - m1 + 0.5 * (cy + cpy)
        ez = (pz - ppz) * inv - m2 + 0.5 * (cz + cpz)
        tx, ty, tz = self._tb
        self._tb = (tx + al_m * (ex - tx), ty + al_m * (ey - ty), tz + al_m * (ez - tz))
        self._p_prev = (px, py, pz)
        self._c_prev = (cx, cy, cz)

    def _update_pair(self, o: HybridEstimator, dt: float, R: Mat3, a: Vec3, g: Vec3, avg: Wrench6,
                     drag_b: Vec3 | None, drag_o: Vec3 | None) -> None:
        """:meth:`_update` of ``self`` (with ``drag_b``) and of ``o`` (with ``drag_o``) on one interval, each
        term the two share (the body force before drag, ``I w``, ``w x I w``, the mean external torque when
        their previous momenta are the same objects) computed once: the same arithmetic as two
        :meth:`_update` calls (tests/unit/test_estimation_hybrid.py compares them bit for bit)."""
        # Unrolled on purpose, like _update: the pipeline's per-sample hot path (docs/PERFORMANCE.md), where a
        # Python helper per rotation costs ~50 ns more a call than the inline lines (timeit on this machine).
        m = self._m  # == o._m: one vehicle (step_pair's condition)
        ax, ay, az = a
        f0, f1, f2, m0, m1, m2 = avg
        bx = m * ax - f0
        by = m * ay - f1
        bz = m * az - f2
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = R
        if drag_b is None:
            rx = r0 * bx + r1 * by + r2 * bz
            ry = r3 * bx + r4 * by + r5 * bz
            rz = r6 * bx + r7 * by + r8 * bz
        else:
            lx = bx - drag_b[0]
            ly = by - drag_b[1]
            lz = bz - drag_b[2]
            rx = r0 * lx + r1 * ly + r2 * lz
            ry = r3 * lx + r4 * ly + r5 * lz
            rz = r6 * lx + r7 * ly + r8 * lz
        if drag_o is None:
            if drag_b is None:
                sx, sy, sz = rx, ry, rz
            else:
                sx = r0 * bx + r1 * by + r2 * bz
                sy = r3 * bx + r4 * by + r5 * bz
                sz = r6 * bx + r7 * by + r8 * bz
        else:
            lx = bx - drag_o[0]
            ly = by - drag_o[1]
            lz = bz - drag_o[2]
            sx = r0 * lx + r1 * ly + r2 * lz
            sy = r3 * lx + r4 * ly + r5 * lz
            sz = r6 * lx + r7 * ly + r8 * lz
        if dt != self._al_dt:
            self._al_dt = dt
            self._al_fm = (-math.expm1(-self._kf * dt), -math.expm1(-self._km * dt))
        if dt != o._al_dt:
            o._al_dt = dt
            o._al_fm = (-math.expm1(-o._kf * dt), -math.expm1(-o._km * dt))
        al, al_m = self._al_fm
        bl, bl_m = o._al_fm
        fx, fy, fz = self._f
        self._f = (fx + al * (rx - fx), fy + al * (ry - fy), fz + al * (rz - fz))
        fx, fy, fz = o._f
        o._f = (fx + bl * (sx - fx), fy + bl * (sy - fy), fz + bl * (sz - fz))
        i0, i1, i2, i3, i4, i5, i6, i7, i8 = self._I
        gx, gy, gz = g
        px = i0 * gx + i1 * gy + i2 * gz
        py = i3 * gx + i4 * gy + i5 * gz
        pz = i6 * gx + i7 * gy + i8 * gz
        cx = gy * pz - gz * py
        cy = gz * px - gx * pz
        cz = gx * py - gy * px
        inv = 1.0 / dt
        p_prev = self._p_prev
        c_prev = self._c_prev
        ppx, ppy, ppz = p_prev
        cpx, cpy, cpz = c_prev
        ex = (px - ppx) * inv - m0 + 0.5 * (cx + cpx)
        ey = (py - ppy) * inv - m1 + 0.5 * (cy + cpy)
        ez = (pz - ppz) * inv - m2 + 0.5 * (cz + cpz)
        tx, ty, tz = self._tb
        self._tb = (tx + al_m * (ex - tx), ty + al_m * (ey - ty), tz + al_m * (ez - tz))
        if o._p_prev is not p_prev or o._c_prev is not c_prev:  # (after a start or a reset of one of them)
            ppx, ppy, ppz = o._p_prev
            cpx, cpy, cpz = o._c_prev
            ex = (px - ppx) * inv - m0 + 0.5 * (cx + cpx)
            ey = (py - ppy) * inv - m1 + 0.5 * (cy + cpy)
            ez = (pz - ppz) * inv - m2 + 0.5 * (cz + cpz)
        tx, ty, tz = o._tb
        o._tb = (tx + bl_m * (ex - tx), ty + bl_m * (ey - ty), tz + bl_m * (ez - tz))
        self._p_prev = o._p_prev = (px, py, pz)
        self._c_prev = o._c_prev = (cx, cy, cz)

    def step_pair(self, imu: ImuSample, follower: StreamingEstimator
                  ) -> tuple[WrenchEstimate | None, WrenchEstimate | None]:
        """:meth:`StreamingEstimator.step_pair` with the common case in one function: two fused-path hybrid
        estimators of one vehicle sharing this one's streams, both in the same run, the next IMU interval
        inside both range gates. Same steps in the same order as the general pair (gates, hold, freshness,
        input mean, each one's drag, both updates, each one's calibration and estimate); everything else
        goes the general way (tests/unit/test_estimation_hybrid.py compares them)."""
        o = follower
        if (self._follower is not o or not self._fused or not self._running or not isinstance(o, HybridEstimator)
                or not o._fused or not o._running or o._t_prev != self._t_prev or o.vehicle is not self.vehicle):
            return StreamingEstimator.step_pair(self, imu, o)
        t = imu.t_s
        t_prev = self._t_prev
        dt = t - t_prev
        a = imu.accel_b
        g = imu.gyro_b
        ax, ay, az = a
        gx, gy, gz = g
        a2 = ax * ax + ay * ay + az * az
        g2 = gx * gx + gy * gy + gz * gz
        if not (0.0 < dt <= self._max_gap and a2 <= self._max_a2 and g2 <= self._max_g2 and a2 <= o._max_a2
                and g2 <= o._max_g2):
            return StreamingEstimator.step_pair(self, imu, o)  # a rejection, a gap, a reset, one gate only
        self._steps += 1
        o._steps += 1
        att = self._att
        pend = att.pending
        while pend and pend[0][0] <= t:  # HeldStream.advance_to
            att.held_t, att.held = pend.popleft()
            att.seq += 1
        if not 0.0 <= t - att.held_t <= self._age_att:
            r = self._reject(RejectReason.STALE_ATTITUDE)
            return r, o._reject(RejectReason.STALE_ATTITUDE)
        q, R = att.held
        ch = self._motors
        assert ch is not None  # _fused
        cp = ch.pending
        # InputChannel.time_at, with its usual cases inline: nothing new, or one new sample (the stream at the IMU rate)
        ts = ch.held_t if not cp or cp[0][0] > t else cp[0][0] if len(cp) == 1 else ch.time_at(t)
        if not 0.0 <= t - ts <= self._age_in:
            r = self._reject(RejectReason.STALE_INPUT)
            return r, o._reject(RejectReason.STALE_INPUT)
        pos = self._pos
        ppend = pos.pending
        while ppend and ppend[0][0] <= t:
            pos.held_t, pos.held = ppend.popleft()
            pos.seq += 1
        vel = pos.held if 0.0 <= t - pos.held_t <= self._age_pos else None
        w = ch.advance(t_prev, t)
        drag_b: Vec3 | None = None
        drag_o: Vec3 | None = None
        if vel is not None and (self.drag or o.drag):
            vx, vy, vz = vel
            r0, r1, r2, r3, r4, r5, r6, r7, r8 = R
            if self.drag:
                dx, dy, dz = self._d_drag
                drag_b = (
                    -dx * (r0 * vx + r3 * vy + r6 * vz),
                    -dy * (r1 * vx + r4 * vy + r7 * vz),
                    -dz * (r2 * vx + r5 * vy + r8 * vz),
                )
            if o.drag:
                dx, dy, dz = o._d_drag
                drag_o = (
                    -dx * (r0 * vx + r3 * vy + r6 * vz),
                    -dy * (r1 * vx + r4 * vy + r7 * vz),
                    -dz * (r2 * vx + r5 * vy + r8 * vz),
                )
        self._drag_used = drag_b is not None
        o._drag_used = drag_o is not None
        self._update_pair(o, dt, R, a, g, w, drag_b, drag_o)
        if vel is not None:
            seq = pos.seq
            if seq != self._pos_seq:
                self._pos_seq = seq
            if seq != o._pos_seq:
                o._pos_seq = seq
        el = self._finish(t, dt, q, R, a, g, w, vel)
        ef = o._finish(t, dt, q, R, a, g, w, vel)
        if self._running is not o._running:
            self._unshare()  # one of them reset (a non-finite result): their front ends part from here
        return el, ef

    # ------------------------------------------------------------------ fused hot path
    def step(
        self,
        imu: ImuSample,
        attitude: AttitudeSample | None = None,
        motors: MotorOutputs | None = None,
        position: LocalPosition | None = None,
        setpoint: ThrustSetpoint | None = None,
    ) -> WrenchEstimate | None:
        """:meth:`StreamingEstimator.step`, with the common case in one function: a run in progress, the
        next IMU interval, motor outputs the only input, no lever arm, no shared streams. Same steps in the
        same order (gate, hold, freshness, input mean, drag, :meth:`_update`, calibration, emit) as the
        general path, which handles everything else (tests/unit/test_estimation_hybrid.py compares them)."""
        if (not self._fused or not self._running or attitude is not None or motors is not None
                or position is not None or setpoint is not None or self._follower is not None
                or self._leader is not None):
            return StreamingEstimator.step(self, imu, attitude, motors, position, setpoint)
        t = imu.t_s
        t_prev = self._t_prev
        dt = t - t_prev
        a = imu.accel_b
        g = imu.gyro_b
        ax, ay, az = a
        gx, gy, gz = g
        if not (0.0 < dt <= self._max_gap and ax * ax + ay * ay + az * az <= self._max_a2
                and gx * gx + gy * gy + gz * gz <= self._max_g2):
            return StreamingEstimator.step(self, imu)  # a rejection, a gap or a reset: the general path
        self._steps += 1
        att = self._att
        pend = att.pending
        while pend and pend[0][0] <= t:  # HeldStream.advance_to
            att.held_t, att.held = pend.popleft()
            att.seq += 1
        if not 0.0 <= t - att.held_t <= self._age_att:
            return self._reject(RejectReason.STALE_ATTITUDE)
        q, R = att.held
        ch = self._motors
        assert ch is not None  # _fused
        cp = ch.pending
        # InputChannel.time_at, with its usual cases inline: nothing new, or one new sample (the stream at the IMU rate)
        ts = ch.held_t if not cp or cp[0][0] > t else cp[0][0] if len(cp) == 1 else ch.time_at(t)
        if not 0.0 <= t - ts <= self._age_in:
            return self._reject(RejectReason.STALE_INPUT)
        pos = self._pos
        ppend = pos.pending
        while ppend and ppend[0][0] <= t:
            pos.held_t, pos.held = ppend.popleft()
            pos.seq += 1
        vel_t = pos.held_t
        vel = pos.held if 0.0 <= t - vel_t <= self._age_pos else None
        w = ch.advance(t_prev, t)
        drag_b: Vec3 | None = None
        if vel is not None and self.drag:
            vx, vy, vz = vel
            dx, dy, dz = self._d_drag
            r0, r1, r2, r3, r4, r5, r6, r7, r8 = R
            drag_b = (
                -dx * (r0 * vx + r3 * vy + r6 * vz),
                -dy * (r1 * vx + r4 * vy + r7 * vz),
                -dz * (r2 * vx + r5 * vy + r8 * vz),
            )
        self._drag_used = drag_b is not None
        self._update(dt, R, a, g, w, drag_b)
        if vel is not None and pos.seq != self._pos_seq:
            self._pos_seq = pos.seq
        return self._finish(t, dt, q, R, a, g, w, vel)
