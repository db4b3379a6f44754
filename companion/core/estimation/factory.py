"""Pick an estimator by kind; the protocol every kind satisfies."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from companion.core.estimation.acceleration import AccelerationEstimator
from companion.core.estimation.enums import CalibrationStatus, EstimatorKind, RejectReason
from companion.core.estimation.hybrid import HybridEstimator
from companion.core.estimation.kalman import KalmanEstimator
from companion.core.estimation.momentum import MomentumEstimator
from companion.core.estimation.outputs import CalibrationEvent, EstimatorStats, WrenchEstimate
from companion.core.estimation.params import EstimatorParams
from companion.core.estimation.streaming import InputSample, StreamingEstimator
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs, ThrustSetpoint
from companion.core.vehicle import VehicleParams


@runtime_checkable
class WrenchEstimator(Protocol):
    """What callers rely on, whatever the kind."""

    kind: EstimatorKind
    last_reject: RejectReason | None

    def push(self, sample: InputSample) -> RejectReason | None: ...

    def step(
        self,
        imu: ImuSample,
        attitude: AttitudeSample | None = None,
        motors: MotorOutputs | None = None,
        position: LocalPosition | None = None,
        setpoint: ThrustSetpoint | None = None,
    ) -> WrenchEstimate | None: ...

    def reset(self) -> None: ...

    @property
    def stats(self) -> EstimatorStats: ...

    @property
    def calibration_status(self) -> CalibrationStatus: ...

    def drain_events(self) -> list[CalibrationEvent]: ...


_KINDS: dict[EstimatorKind, type[StreamingEstimator]] = {
    EstimatorKind.HYBRID: HybridEstimator,
    EstimatorKind.MOMENTUM: MomentumEstimator,
    EstimatorKind.ACCELERATION: AccelerationEstimator,
    EstimatorKind.KALMAN: KalmanEstimator,
}


def parse_kind(kind: EstimatorKind | str) -> EstimatorKind:
    """``EstimatorKind`` from itself or its value (``"hybrid"``, ...); ValueError naming the choices."""
    if isinstance(kind, EstimatorKind):
        return kind
    try:
        return EstimatorKind(str(kind).strip().lower())
    except ValueError:
        choices = ", ".join(k.value for k in EstimatorKind)
        raise ValueError(f"unknown estimator kind {kind!r}; choose one of: {choices}") from None


def make_estimator(
    kind: EstimatorKind | str, vehicle: VehicleParams, params: EstimatorParams | None = None
) -> StreamingEstimator:
    """A streaming estimator of ``kind`` (hybrid | momentum | acceleration | kalman)."""
    return _KINDS[parse_kind(kind)](vehicle, params)
