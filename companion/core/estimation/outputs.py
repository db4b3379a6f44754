"""What the estimators hand out: estimates, calibration events, counters (all frozen)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields

from companion.core.estimation.enums import (
    CalibrationKind,
    CalibrationStatus,
    EstimatorKind,
    RejectReason,
)
from companion.core.frames import FloatArray, Quat, Vec3


@dataclass(frozen=True, slots=True)
class WrenchEstimate:
    """The estimated external wrench at IMU time ``t_s``.

    Signs: the force and torque the environment applies to the vehicle, torque
    about the centre of mass. Landed with motors stopped: ``force_ned == (0, 0, -m g)``.
    """

    t_s: float  # vehicle time of the IMU sample, s
    force_ned: Vec3  # N, NED
    torque_ned: Vec3  # N m, NED axes (= R torque_b, paper (13))
    torque_b: Vec3  # N m, body FRD axes
    force_b: Vec3  # N, body axes (= R.T force_ned; collision isolation (19) works here)
    q_ned_b: Quat  # the attitude used for this step, (w, x, y, z) body-to-NED
    dt_s: float  # sample period of this step, s (0 on the first sample of a run)
    valid: bool  # False during warm-up after a (re)start
    torque_valid: bool  # False when the control torque is unknown (InputModel.SETPOINT)
    drag_compensated: bool  # a fresh velocity was used for the D(v) v term
    calibration: CalibrationStatus
    kind: EstimatorKind
    covariance: FloatArray | None = None  # Kalman only: (6, 6) of [force_ned (N); torque_b (N m)]


def _fast_factory(cls: type[WrenchEstimate]) -> Callable[..., WrenchEstimate]:
    """A positional constructor that fills the slots directly.

    The frozen dataclass ``__init__`` goes through ``object.__setattr__`` per field
    (~2.3 us for WrenchEstimate on these machines); setting the slot descriptors
    gives an identical (==) object in about half the time. Hot path only.
    """
    names = tuple(f.name for f in fields(cls))
    if names != cls.__slots__:  # pragma: no cover - guards the positional order below
        raise RuntimeError("WrenchEstimate slots and fields disagree")
    new = object.__new__
    setters = tuple(getattr(cls, name).__set__ for name in names)
    s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11, s12 = setters

    def make(
        t_s: float,
        force_ned: Vec3,
        torque_ned: Vec3,
        torque_b: Vec3,
        force_b: Vec3,
        q_ned_b: Quat,
        dt_s: float,
        valid: bool,
        torque_valid: bool,
        drag_compensated: bool,
        calibration: CalibrationStatus,
        kind: EstimatorKind,
        covariance: FloatArray | None,
    ) -> WrenchEstimate:
        o = new(cls)
        s0(o, t_s)
        s1(o, force_ned)
        s2(o, torque_ned)
        s3(o, torque_b)
        s4(o, force_b)
        s5(o, q_ned_b)
        s6(o, dt_s)
        s7(o, valid)
        s8(o, torque_valid)
        s9(o, drag_compensated)
        s10(o, calibration)
        s11(o, kind)
        s12(o, covariance)
        return o

    return make


make_wrench_estimate = _fast_factory(WrenchEstimate)


@dataclass(frozen=True, slots=True)
class CalibrationEvent:
    """A completed calibration window, or a thrust-model fit and its application (docs/ESTIMATION.md).

    THRUST_SCALE: ``thrust_scale`` is the factor the modelled thrust must be
    multiplied by (true = scale x model), absolute, i.e. already including
    ``applied_scale``; ``relative_scale`` is the part still missing.
    ACCEL_OFFSET: ``accel_offset_n`` is ``m`` times the body-z accelerometer
    offset seen at rest (subtracted from later hover windows).
    THRUST_MODEL / THRUST_MODEL_APPLIED: the learner's curve, ``thrust_scale`` x the
    file's thrust on ``thrust_model_factor``; ``duration_s`` is the data fitted,
    ``applied_scale`` the scale in use before it; ``force_offset_b_z_n`` is NaN.
    """

    t_s: float
    kind: CalibrationKind
    status: CalibrationStatus
    duration_s: float
    n_samples: int
    thrust_scale: float  # absolute scale estimate (THRUST_SCALE), 1.0 for ACCEL_OFFSET
    relative_scale: float  # estimate / applied_scale
    applied_scale: float  # EstimatorParams.thrust_scale
    mean_thrust_n: float  # modelled thrust during the window, N (scale applied)
    force_offset_b_z_n: float  # mean body-z force residual during the window, N
    accel_offset_n: float  # landed reference offset in use, N (0 if none yet)
    landed_reference: bool  # a landed window has supplied accel_offset_n
    # THRUST_MODEL / THRUST_MODEL_APPLIED (the learner, docs/ESTIMATION.md): the learned THR_MDL_FAC, the
    # 1-sigma of scale and fac, the fit's residual (N, RMS of the low-passed thrust); None otherwise
    thrust_model_factor: float | None = None
    scale_sigma: float | None = None
    fac_sigma: float | None = None
    residual_n: float | None = None


@dataclass(frozen=True, slots=True)
class EstimatorStats:
    """Counters since construction (``reset()`` keeps them)."""

    steps: int  # IMU samples offered to step()
    accepted: int  # steps that produced a WrenchEstimate
    resets: int
    rejected_steps: Mapping[RejectReason, int]
    rejected_inputs: Mapping[RejectReason, int]  # attitude / motor / setpoint / position pushes
    renormalised_quaternions: int  # small norm errors fixed silently
    late_inputs: int  # input samples older than the last accepted step (applied from then on)
    dropped_inputs: int  # pending input samples folded because the queue was full

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected_steps.values())
