"""External wrench estimation (Tomić & Haddadin, IROS 2014, Section III) — pure, no I/O, no clocks.

Streaming (one sample at a time, plain floats)::

    est = make_estimator("hybrid", vehicle, EstimatorParams(k_i_force_rad_s=10.0))
    est.push(attitude_sample); est.push(motor_outputs)     # whenever they arrive
    estimate = est.step(imu_sample)                        # WrenchEstimate | None (rejected)

Batch (whole arrays, vectorised, for replay)::

    result = estimate_batch("hybrid", vehicle, params, BatchInputs(...))

Conventions: docs/THEORY.md (NED / FRD, ``R`` body-to-NED). API: docs/ESTIMATION_API.md.
"""

from companion.core.estimation.acceleration import AccelerationEstimator
from companion.core.estimation.calibration import ThrustScaleCalibrator
from companion.core.estimation.enums import (
    CalibrationKind,
    CalibrationStatus,
    EstimatorKind,
    InputModel,
    RejectReason,
)
from companion.core.estimation.factory import WrenchEstimator, make_estimator, parse_kind
from companion.core.estimation.hybrid import HybridEstimator
from companion.core.estimation.kalman import KalmanEstimator
from companion.core.estimation.momentum import MomentumEstimator
from companion.core.estimation.outputs import CalibrationEvent, EstimatorStats, WrenchEstimate
from companion.core.estimation.params import (
    CalibrationApply,
    CalibrationParams,
    EstimatorParams,
    GatingParams,
    KalmanParams,
    ThrustLearningParams,
)
from companion.core.estimation.streaming import StreamingEstimator
from companion.core.estimation.thrust_learning import ThrustModelFit, ThrustModelLearner

__all__ = [
    "AccelerationEstimator",
    "CalibrationApply",
    "CalibrationEvent",
    "CalibrationKind",
    "CalibrationParams",
    "CalibrationStatus",
    "EstimatorKind",
    "EstimatorParams",
    "EstimatorStats",
    "GatingParams",
    "HybridEstimator",
    "InputModel",
    "KalmanEstimator",
    "KalmanParams",
    "MomentumEstimator",
    "RejectReason",
    "StreamingEstimator",
    "ThrustLearningParams",
    "ThrustModelFit",
    "ThrustModelLearner",
    "ThrustScaleCalibrator",
    "WrenchEstimate",
    "WrenchEstimator",
    "make_estimator",
    "parse_kind",
]
