"""Enums of the estimation package: estimator kinds, input models, reasons, statuses."""

from __future__ import annotations

from enum import Enum


class EstimatorKind(Enum):
    """Which wrench estimator (paper Section III)."""

    HYBRID = "hybrid"  # (11)-(13): acceleration-based force, momentum-observer torque
    MOMENTUM = "momentum"  # (7)-(9): momentum observer on [m v; I w], needs velocity
    ACCELERATION = "acceleration"  # (10): filtered accelerations, numerical w'
    KALMAN = "kalman"  # random-walk wrench states fusing accelerometer, gyro, velocity


class InputModel(Enum):
    """Where the estimator takes the control wrench ``[f_b; m_b]`` from (docs/THEORY.md, "Rotor output map
    and input wrench")."""

    MOTOR_OUTPUTS = "motor_outputs"  # MotorOutputs -> Omega -> u = Omega^2 -> B u; force and torque
    SETPOINT = "setpoint"  # ThrustSetpoint: force only; the attitude loop's torque is unknown
    SETPOINT_WITH_MOTOR_TORQUE = "setpoint_with_motor_torque"  # force from setpoint, torque from motors


class RejectReason(Enum):
    """Why a sample was rejected (an input at push time, or an IMU step)."""

    NON_FINITE = "non_finite"  # NaN or Inf in a value or a timestamp
    OUT_OF_RANGE = "out_of_range"  # beyond the plausibility limits of GatingParams
    BAD_QUATERNION = "bad_quaternion"  # | |q| - 1 | above GatingParams.quat_norm_tol
    WRONG_SIZE = "wrong_size"  # fewer motor outputs than rotors
    NON_POSITIVE_DT = "non_positive_dt"  # duplicate or slightly reordered IMU timestamp: skipped
    TIME_BACKWARDS = "time_backwards"  # time went back further (autopilot reboot): reset
    GAP = "gap"  # IMU gap longer than GatingParams.max_gap_s: reset, the sample starts a new run
    STALE_ATTITUDE = "stale_attitude"  # no attitude sample within its freshness limit
    STALE_INPUT = "stale_input"  # no motor-output / setpoint sample within its freshness limit
    STALE_VELOCITY = "stale_velocity"  # the momentum observer needs a fresh LocalPosition
    NUMERIC = "numeric"  # the update produced a non-finite value: reset (never emitted)


class CalibrationStatus(Enum):
    """Thrust-scale calibration status reported with every estimate."""

    UNKNOWN = "unknown"  # no complete hover window yet
    OK = "ok"  # thrust scale within CalibrationParams.scale_tolerance of the applied scale
    THRUST_SCALE_ERROR = "thrust_scale_error"  # hover shows a force offset proportional to thrust


class CalibrationKind(Enum):
    THRUST_SCALE = "thrust_scale"  # from a hover window
    ACCEL_OFFSET = "accel_offset"  # from a landed (at rest, low thrust) window
    THRUST_MODEL = "thrust_model"  # the in-flight learner's fit of the rotor curve (scale and THR_MDL_FAC)
    THRUST_MODEL_APPLIED = "thrust_model_applied"  # that fit, now the model both estimators use
