"""The one pipeline every driver runs (daemon, replay, ``companion evaluate``):
samples in, wrench estimate and supervision events out.

Two estimators see the same inputs:

- the *user* estimator (kind and gains from the config: what interaction
  control and the published wrench stream use);
- a *per-sample* hybrid estimator whose gains are so high (``1 - e^{-K dt} = 1``)
  that each step returns the mean external wrench over its IMU interval; the
  supervisor filters it itself, with identical dynamics for force and torque,
  as collision isolation (19) requires.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace

from companion.core.estimation import (
    CalibrationApply,
    CalibrationEvent,
    EstimatorKind,
    EstimatorParams,
    StreamingEstimator,
    WrenchEstimate,
    make_estimator,
)
from companion.core.samples import (
    AttitudeSample,
    AutopilotStateSample,
    ImuSample,
    LandedState,
    LandedStateSample,
    LocalPosition,
    MotorOutputs,
    ThrustSetpoint,
)
from companion.core.supervision.events import Event, EventType
from companion.core.supervision.phase import FlightPhase
from companion.core.supervision.supervisor import Detection, Supervisor, SupervisorParams
from companion.core.vehicle import VehicleParams

PER_SAMPLE_GAIN_RAD_S = 1.0e6  # 1 - exp(-K dt) == 1 for any dt above 40 us
# a learned thrust model is applied at once; the supervisor looks away (no detection, no contacts) until its
# detection filter has settled on the new force, five of its time constants (SupervisorParams.k_detect_rad_s),
# then restarts its slow states from it
MODEL_CHANGE_SETTLE_TAU = 5.0
LEARN_GROUND_CLEARANCE_M = 0.3  # nothing is learnt closer than this to the resting height (ground effect, gear)
LEARN_GATE_PERIOD_S = 0.1  # the clearance is checked this often
LEARN_AFTER_IMPACT_S = 1.0  # a detected impact closes the learner's gate (drops its uncommitted samples) this long
IMPACT_ACCEL_LIMIT_M_S2 = 5.0e4


@dataclass(frozen=True, slots=True)
class PipelineConfig:
    estimator: EstimatorKind = EstimatorKind.HYBRID
    estimator_params: EstimatorParams = field(default_factory=lambda: EstimatorParams(k_i_force_rad_s=3.0,
                                                                                         k_i_torque_rad_s=12.0))
    supervisor: SupervisorParams = field(default_factory=SupervisorParams)


@dataclass(frozen=True, slots=True)
class PipelineOutput:
    t_s: float
    estimate: WrenchEstimate | None  # the user estimator's (None: rejected or warming up)
    per_sample: WrenchEstimate | None
    events: list[Event]
    calibration: list[CalibrationEvent]
    detections: list[Detection] = field(default_factory=list)
    position: LocalPosition | None = None  # the latest finite local position at this sample
    armed: bool | None = None  # the autopilot's armed state (None: not known)


def _output_factory() -> Callable[..., PipelineOutput]:
    """A positional PipelineOutput constructor that fills the slots directly (per IMU sample: the frozen
    dataclass ``__init__`` goes through ``object.__setattr__`` per field); the object is identical (==)."""
    names = tuple(f.name for f in fields(PipelineOutput))
    if names != PipelineOutput.__slots__:  # pragma: no cover - guards the positional order below
        raise RuntimeError("PipelineOutput slots and fields disagree")
    new = object.__new__
    s0, s1, s2, s3, s4, s5, s6, s7 = (getattr(PipelineOutput, n).__set__ for n in names)

    def make(t_s: float, estimate: WrenchEstimate | None, per_sample: WrenchEstimate | None, events: list[Event],
             calibration: list[CalibrationEvent], detections: list[Detection], position: LocalPosition | None,
             armed: bool | None) -> PipelineOutput:
        o = new(PipelineOutput)
        s0(o, t_s)
        s1(o, estimate)
        s2(o, per_sample)
        s3(o, events)
        s4(o, calibration)
        s5(o, detections)
        s6(o, position)
        s7(o, armed)
        return o

    return make


_make_output = _output_factory()


class Pipeline:
    def __init__(self, vehicle: VehicleParams, config: PipelineConfig | None = None) -> None:
        self.vehicle = vehicle
        self.config = config or PipelineConfig()
        self.estimator: StreamingEstimator = make_estimator(self.config.estimator, vehicle,
                                                            self.config.estimator_params)
        ep = self.config.estimator_params
        raw_params = EstimatorParams(
            k_i_force_rad_s=PER_SAMPLE_GAIN_RAD_S, k_i_torque_rad_s=PER_SAMPLE_GAIN_RAD_S,
            input_model=ep.input_model, motor_lag=ep.motor_lag, thrust_scale=ep.thrust_scale,
            # slow forces (drag among them) are the supervisor's baseline; a stale velocity right after an
            # impact would only add error to the impulse
            lever_arm=ep.lever_arm, drag=False, warmup_s=0.0,
            # the thrust-scale check is the user estimator's (its events are the ones drained): none here
            calibration=replace(ep.calibration, enabled=False),
            # a rigid impact at 2 m/s averages ~4000 m/s^2 over a 1 ms IMU sample: plausible here
            gating=replace(ep.gating, max_accel_m_s2=max(ep.gating.max_accel_m_s2, IMPACT_ACCEL_LIMIT_M_S2)),
        )
        self.raw = make_estimator(EstimatorKind.HYBRID, vehicle, raw_params)
        # both estimators check and convert inputs alike (the usual case): each sample is converted once, and
        # with the same front end too (the usual case again) aligned and integrated once (step_pair)
        self._twin: StreamingEstimator | None = self.raw if self.estimator.shares_inputs_with(self.raw) else None
        self.estimator.share_front_end(self.raw)
        self._push_attitude = self.estimator.push_attitude
        self._push_motors = self.estimator.push_motors
        self.supervisor = Supervisor(vehicle, self.config.supervisor)
        self._pos: LocalPosition | None = None
        self.autopilot: AutopilotStateSample | None = None  # latest armed state and mode (None: not heard yet)
        self.landed_state = LandedState.UNDEFINED  # the autopilot's own land detector
        self.resets = 0
        self._calib = self.estimator.calibrator
        self._apply = self.config.estimator_params.calibration.apply is CalibrationApply.AUTO
        self._standing_s = self.config.estimator_params.calibration.learning.standing_s
        self._model_settle_s = MODEL_CHANGE_SETTLE_TAU / self.config.supervisor.k_detect_rad_s
        self._model_restart_t = math.inf  # when the supervisor's slow states restart on the applied model
        self._reset_learning_gate()

    def _reset_learning_gate(self) -> None:
        self._phase_seen = FlightPhase.UNKNOWN
        self._flight_t = -math.inf  # take-off (or the first airborne sample): the start of a flight
        self._contact_own = False  # a contact of the flight's own (not a bias present from its start)
        self._flying = False  # airborne and clear of the ground: the learner may learn
        self._gate_t = -math.inf  # the last periodic gate check
        self._quiet_t = -math.inf  # no learning before this (an impact)
        self._model_restart_t = math.inf
        if self._calib is not None:
            self._calib.learning_gate = False

    def _update_learning_gate(self, t_s: float, events: list[Event]) -> None:
        """The thrust-model learner learns airborne, clear of the ground, not within LEARN_AFTER_IMPACT_S of a
        detected impact, outside contacts; a contact that opened within
        ``standing_s`` of the flight's start is a bias present from the start (a thrust-model error, a payload):
        a calibration matter, learned through (docs/ESTIMATION.md)."""
        sup = self.supervisor
        phase = sup.phase
        self._gate_t = t_s
        pos = self._pos
        if phase is not self._phase_seen:
            if phase is FlightPhase.AIRBORNE:
                self._flight_t = t_s
            self._phase_seen = phase
        z0 = sup.phases.z_rest
        # height above where it was last found resting (unknown: a flight that started in the air)
        clear = pos is None or z0 is None or z0 - pos.pos_ned[2] > LEARN_GROUND_CLEARANCE_M
        flying = phase is FlightPhase.AIRBORNE and clear
        self._flying = flying
        for ev in events:
            if ev.type is EventType.TAKEOFF:
                self._flight_t = ev.t_s
            elif ev.type is EventType.CONTACT_START:
                self._contact_own = ev.t_s - self._flight_t > self._standing_s
        if not sup.in_contact:
            self._contact_own = False
        assert self._calib is not None
        self._calib.learning_gate = flying and not self._contact_own and t_s >= self._quiet_t

    def reset(self) -> None:
        """Forget everything (an autopilot reboot: its clock starts again); the configuration stays."""
        self.estimator.reset()
        self.raw.reset()
        self.estimator.share_front_end(self.raw)
        self.supervisor.reset()
        self._pos = None
        self.autopilot = None
        self.landed_state = LandedState.UNDEFINED
        self.resets += 1
        self._reset_learning_gate()

    @property
    def position(self) -> LocalPosition | None:
        """The latest finite local position (None before the first)."""
        return self._pos

    @property
    def armed(self) -> bool | None:
        """The autopilot's armed state (None: no HEARTBEAT decoded yet)."""
        return None if self.autopilot is None else self.autopilot.armed

    def push(self, sample: AttitudeSample | MotorOutputs | LocalPosition | ThrustSetpoint | AutopilotStateSample
             | LandedStateSample) -> None:
        tp = type(sample)
        twin = self._twin
        if twin is not None:
            # the per-sample path: one conversion feeds both estimators
            if tp is AttitudeSample:
                self._push_attitude(sample, twin)  # type: ignore[arg-type]
                return
            if tp is MotorOutputs:
                self._push_motors(sample, twin)  # type: ignore[arg-type]
                return
        if isinstance(sample, AutopilotStateSample):
            self.autopilot = sample
            return
        if isinstance(sample, LandedStateSample):
            self.landed_state = sample.state
            return
        if twin is not None:
            self.estimator.push(sample, twin)
        else:
            self.estimator.push(sample)
            self.raw.push(sample)
        if isinstance(sample, LocalPosition):
            t = sample.t_s
            p = sample.pos_ned
            v = sample.vel_ned
            # a finite sum means every term is finite; otherwise look closer (a sum of huge values can overflow)
            if math.isfinite(t + p[0] + p[1] + p[2] + v[0] + v[1] + v[2]) or all(
                    math.isfinite(x) for x in (t, *p, *v)):
                self._pos = sample

    def step(self, imu: ImuSample) -> PipelineOutput:
        est, raw = self.estimator.step_pair(imu, self.raw)
        events: list[Event] = []
        sup = self.supervisor
        pos = self._pos
        if raw is not None and raw.valid and raw.dt_s > 0.0:
            # (the per-sample estimator's rotation of that attitude: the supervisor need not compute it again)
            if pos is not None:
                events = sup.step(raw.t_s, raw.dt_s, raw.force_ned, raw.torque_b, raw.q_ned_b,
                                  pos.pos_ned, pos.vel_ned, pos.t_s, self.raw.rotation_ned_b)
            else:
                events = sup.step(raw.t_s, raw.dt_s, raw.force_ned, raw.torque_b, raw.q_ned_b, None, None, None,
                                  self.raw.rotation_ned_b)
        detections = sup.drain_detections()
        calib = self._calib
        if calib is not None:
            if detections:
                self._quiet_t = imu.t_s + LEARN_AFTER_IMPACT_S
            if (events or detections or sup.phase is not self._phase_seen
                    or imu.t_s - self._gate_t >= LEARN_GATE_PERIOD_S):
                self._update_learning_gate(imu.t_s, events)
            fit = calib.due
            # never while a contact of the flight's own is open or one is being timed: applying restarts the
            # supervisor's slow filters and its wind estimate, which would take the push in as the new normal
            if (fit is not None and self._apply and self._flying and calib.steady
                    and self._model_restart_t == math.inf and not sup.contact_pending
                    and not (self._contact_own and sup.in_contact) and sup.thrust_model_changing()):
                # the learned rotor model, applied to both estimators (logged and reported by the calibrator);
                # the force steps by the bias it removes, which the supervisor does not take for a force. Only
                # while the vehicle is steady: the supervisor's slow states restart from the force of that moment
                calib.model_applied(imu.t_s, fit, self.estimator.modelled_thrust_n)
                self.estimator.set_thrust_model(fit.scale, fit.fac)
                self.raw.set_thrust_model(fit.scale, fit.fac)
                self._model_restart_t = imu.t_s + self._model_settle_s
            elif imu.t_s >= self._model_restart_t:
                self._model_restart_t = math.inf
                sup.thrust_model_changed()
        ap = self.autopilot
        armed = None if ap is None else ap.armed
        if detections and armed is False:
            # a disarmed vehicle is not flying: a knock on the bench is reported (events) but starts no reflex
            detections = []
        return _make_output(imu.t_s, est, raw, events, self.estimator.drain_events(), detections, pos, armed)
