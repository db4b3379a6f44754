"""The one driver loop between the pipeline and the interaction controller.

Every driver (the daemon on a live link, ``companion evaluate`` coupled to the
simulator in process) hands each :class:`PipelineOutput` to one :class:`Driver`
and sends what it returns. The driver

- latches the last valid wrench estimate, the attitude and the gyro rate (a
  rejected or warming-up sample keeps the previous values);
- turns the supervisor's prompt detections into reflex :class:`Collision` s;
- runs a control tick every ``1 / rate_hz`` of *vehicle* time, or at once when a
  collision is pending (a collision pre-empts the schedule: the reflex's first
  setpoint leaves with the IMU sample that detected it, and its later ticks
  follow that one a period apart);
- hands the reflex the estimated force's impulse from the collision's onset to
  that tick (the detection comes one IMU period or more after the onset: what the
  impedance reflex's target dynamics would have integrated meanwhile, so that its
  glide does not depend on the IMU rate);
- assembles the :class:`VehicleState` from the pipeline's latest local position,
  extrapolated to the tick's time with its velocity (the position stream is
  slower than the IMU);
- chooses the reference (the mission reference only when the companion flies
  the vehicle from the start, ``fly_reference``);
- emits a :class:`SetpointCommand` in attitude or body-rate form, and says when
  the companion wants control: when the controller is engaged (a reflex, the
  interaction modes, flying the reference) and setpoints have streamed for
  ``prestream_s`` (PX4 refuses OFFBOARD without a stream of more than 1 s; in
  monitor mode the hold-here stream runs from the start, so a reflex is never
  delayed by it; ArduPilot's GUIDED needs none: ``prestream_s = 0``).

No clock, socket or file: time comes with the samples; ``tick(t)`` may also be
called directly by a driver with its own schedule.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from companion.core.control.command import SetpointCommand
from companion.core.control.controller import (
    Collision,
    ControllerParams,
    ControlOutput,
    ControlState,
    InteractionController,
    Reference,
    ReferenceRefused,
    Transition,
    VehicleState,
)
from companion.core.frames import Quat, Vec3
from companion.core.pipeline import PipelineOutput
from companion.core.vehicle import VehicleParams

PRESTREAM_S = 1.1  # PX4: setpoints for more than 1 s before OFFBOARD is accepted
PRESTREAM_MAX_GAP_S = 0.5  # PX4 counts a stream faster than 2 Hz: a longer gap between ticks restarts the count
POSITION_MAX_EXTRAPOLATION_S = 0.5  # older positions are used as they are (the stream has stalled)
CLIMB_RATE_GAIN_1_S = 1.0  # climb-rate form: vertical position error (m) to climb rate (m/s)
# the onset impulse: the estimates of at most this long before the reflex's tick (a detection is due within
# a few IMU periods of the onset; a reflex that could not start for longer begins from what it finds)
ONSET_IMPULSE_WINDOW_S = 0.05
ONSET_IMPULSE_MAX_STEP_S = 0.02  # no integration across a longer gap between estimates
# latched estimates kept for it: the window and the step before it, by time whatever the IMU rate; the count
# bounds the memory against a stream with bad timestamps (0.07 s of a 50 kHz stream fits)
_HISTORY_S = ONSET_IMPULSE_WINDOW_S + ONSET_IMPULSE_MAX_STEP_S
_HISTORY_MAX_SAMPLES = 4096

ReferenceSource = Callable[[float], Reference | None]


@dataclass(frozen=True, slots=True)
class DriverParams:
    fly_reference: bool = False  # the companion flies the reference from the start (the paper's set-up)
    prestream_s: float = PRESTREAM_S

    def __post_init__(self) -> None:
        if not (math.isfinite(self.prestream_s) and self.prestream_s >= 0.0):
            raise ValueError(f"DriverParams.prestream_s must be a finite number >= 0, got {self.prestream_s!r}")


@dataclass(frozen=True, slots=True)
class DriverTick:
    """One control tick's result."""

    command: SetpointCommand
    output: ControlOutput
    want_control: bool  # the companion must be flying the vehicle now (OFFBOARD / GUIDED)
    transitions: tuple[Transition, ...] = field(default=())


class Driver:
    def __init__(self, vehicle: VehicleParams, params: ControllerParams | None = None,
                 driver_params: DriverParams | None = None, reference: ReferenceSource | None = None) -> None:
        self.vehicle = vehicle
        self.params = params or ControllerParams()
        self.dp = driver_params or DriverParams()
        self.reference = reference
        self.period_s = 1.0 / self.params.rate_hz
        self.controller = InteractionController(vehicle, self.params, offboard=self.dp.fly_reference)
        self.ticks = 0
        self.hand_backs = 0
        self._reset_state()

    def _reset_state(self) -> None:
        self._next_t = -math.inf
        self._last_t: float | None = None
        self._f_hat: Vec3 = (0.0, 0.0, 0.0)
        self._m_hat_z = 0.0
        self._m_hat_b: Vec3 = (0.0, 0.0, 0.0)
        self._gyro: Vec3 = (0.0, 0.0, 0.0)
        self._att: Quat | None = None
        self._pending: list[Collision] = []
        self._t_stream0: float | None = None
        self._pos: tuple[float, Vec3, Vec3] | None = None  # t, pos, vel
        # (t, f_hat_ned) of the latest valid estimates, for the onset impulse
        self._f_hist: deque[tuple[float, Vec3]] = deque(maxlen=_HISTORY_MAX_SAMPLES)
        self.last: DriverTick | None = None

    # ---------------------------------------------------------------- inputs
    def on_gyro(self, gyro_b: Vec3) -> None:
        """The latest IMU angular rate (used by the rotational impedance of impedance-full)."""
        if all(math.isfinite(x) for x in gyro_b):
            self._gyro = gyro_b

    def on_output(self, out: PipelineOutput) -> DriverTick | None:
        """Latch the pipeline's output; run a tick when one is due or a collision is pending."""
        e = out.estimate
        if e is not None and e.valid:
            self._f_hat = e.force_ned
            self._m_hat_z = e.torque_ned[2]
            self._m_hat_b = e.torque_b
            h = self._f_hist
            h.append((e.t_s, e.force_ned))
            while h[0][0] < e.t_s - _HISTORY_S:
                h.popleft()
        if out.per_sample is not None:
            self._att = out.per_sample.q_ned_b
        pos = out.position
        if pos is not None:
            self._pos = (pos.t_s, pos.pos_ned, pos.vel_ned)
        for d in out.detections:
            self._pending.append(Collision(d.t_s, d.plane_normal_ned, d.plane_point_ned,
                                           contact_point_b=d.contact_point_b))
        t = out.t_s
        if out.armed is False:
            return None  # nothing to fly: no setpoint stream, no reflex (detections wait for the next tick)
        if t + 1e-9 < self._next_t and not self._pending:
            return None
        return self.tick(t)

    @property
    def next_tick_t_s(self) -> float:
        """Vehicle time from which the next scheduled tick runs (on the first sample at or after it; -inf before
        the first tick)."""
        return self._next_t

    @property
    def ready(self) -> bool:
        """An attitude and a position have been seen: a tick can build a vehicle state."""
        return self._att is not None and self._pos is not None

    # ------------------------------------------------------------------ tick
    def state(self, t_s: float) -> VehicleState | None:
        if self._att is None or self._pos is None:
            return None
        pt, p, v = self._pos
        lag = t_s - pt
        if 0.0 < lag < POSITION_MAX_EXTRAPOLATION_S:
            p = (p[0] + v[0] * lag, p[1] + v[1] * lag, p[2] + v[2] * lag)
        w, x, y, z = self._att
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return VehicleState(t_s, p, v, self._att, yaw)

    def tick(self, t_s: float) -> DriverTick | None:
        """One control step at vehicle time ``t_s`` (None until a vehicle state can be built)."""
        s = self.state(t_s)
        if s is None:
            return None
        # anchored schedule: the mean rate is rate_hz even when the IMU period does not divide the control period.
        # A tick a collision pre-empts starts the schedule anew: the reflex's ticks follow it a period apart,
        # whatever the phase of the stream before it (the first setpoint is held for one period, never longer; the
        # interaction reflexes integrate every difference in those first ticks: an impedance glide's rest point
        # moved 3.5 cm with the phase of the old schedule)
        if self._pending:
            self._next_t = t_s + self.period_s
        elif t_s + 1e-9 >= self._next_t:
            nxt = self._next_t + self.period_s
            self._next_t = nxt if nxt > t_s else t_s + self.period_s
        ctrl = self.controller
        for c in self._pending:
            ctrl.collide(replace(c, impulse_ned=self.onset_impulse(c.t_s, t_s)), s)
        self._pending = []
        prev_t = self._last_t
        dt = t_s - prev_t if prev_t is not None else self.period_s
        if not dt > 0.0:
            dt = self.period_s
        self._last_t = t_s
        ref = None
        if self.dp.fly_reference and self.reference is not None:
            ref = self.reference(t_s)
        out = ctrl.step(s, self._f_hat, self._m_hat_z, ref, dt, self._m_hat_b, self._gyro)
        sp = out.setpoint
        r = out.reference
        climb = -(r.vel_ned[2] + CLIMB_RATE_GAIN_1_S * (r.pos_ned[2] - s.pos_ned[2]))
        cmd = SetpointCommand(t_s, sp.q_ned_b, sp.thrust_n, sp.thrust_norm, climb, out.rates_b, out.engaged)
        if self._t_stream0 is None or prev_t is None or t_s - prev_t > PRESTREAM_MAX_GAP_S:
            self._t_stream0 = t_s  # (no ticks while the daemon's input was inhibited: the autopilot saw no stream)
        # engaged, and setpoints have streamed long enough for the autopilot to accept the switch
        want = out.engaged and t_s - self._t_stream0 >= self.dp.prestream_s - 1e-9
        self.ticks += 1
        tick = DriverTick(cmd, out, want, out.transitions)
        self.last = tick
        return tick

    def onset_impulse(self, t_onset_s: float, t_s: float) -> Vec3:
        """The integral of the latched force estimate (N s, NED) from the estimate before the onset sample (the
        pulse may lie anywhere in the onset sample's interval) to ``t_s``: trapezoid rule between estimates,
        none across a gap longer than ONSET_IMPULSE_MAX_STEP_S, at most ONSET_IMPULSE_WINDOW_S before ``t_s``."""
        t0 = max(t_onset_s, t_s - ONSET_IMPULSE_WINDOW_S)
        ix = iy = iz = 0.0
        prev: tuple[float, Vec3] | None = None
        for t, f in self._f_hist:
            if t > t_s + 1e-9:
                break
            if prev is not None and t >= t0 - 1e-9:
                h = t - prev[0]
                if 0.0 < h <= ONSET_IMPULSE_MAX_STEP_S:
                    pf = prev[1]
                    ix += 0.5 * h * (pf[0] + f[0])
                    iy += 0.5 * h * (pf[1] + f[1])
                    iz += 0.5 * h * (pf[2] + f[2])
            prev = (t, f)
        return (ix, iy, iz)

    # --------------------------------------------------------------- control
    def set_interaction_reference(self, pos_ned: Vec3, yaw_rad: float | None, t_s: float, *,
                                  max_step_m: float) -> Reference:
        """The reference the interaction mode flies around, moved to ``pos_ned`` (m NED, ``yaw_rad`` or None:
        the current yaw), checked against the vehicle state at ``t_s``
        (:meth:`InteractionController.set_interaction_reference`). Refused
        (:class:`~companion.core.control.controller.ReferenceRefused`) without a vehicle state and while
        the driver flies its own reference source (``fly_reference``: that reference is the home)."""
        s = self.state(t_s)
        if s is None:
            raise ReferenceRefused("no vehicle state yet (attitude and position)")
        if self.dp.fly_reference and self.reference is not None:
            raise ReferenceRefused("the companion flies its mission reference (fly_reference): that is the home")
        return self.controller.set_interaction_reference(pos_ned, yaw_rad, s, max_step_m=max_step_m)

    @property
    def engaged(self) -> bool:
        return self.controller.state is not ControlState.MONITOR

    def hand_back(self) -> None:
        """The companion gives up control (stale input, a reboot, shutdown): a fresh controller in its base
        state, nothing latched. Reflexes restart only from new detections on fresh data."""
        self.controller = InteractionController(self.vehicle, self.params, offboard=self.dp.fly_reference)
        self.hand_backs += 1
        self._reset_state()
