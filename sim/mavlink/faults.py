"""Faults the simulated autopilot can put on its own streams, for testing what a companion does
with them: ``companion sim --fault KIND@T_START[:DURATION]`` (repeatable; no duration: for good).

| kind | what the stream shows from ``T_START`` for ``DURATION`` s (simulated time) |
|---|---|
| ``imu_dropout`` | no HIGHRES_IMU at all |
| ``imu_stuck`` | HIGHRES_IMU repeats the last values before the fault (fresh timestamps), as a frozen driver does |
| ``imu_nan`` / ``imu_inf`` | every accel and gyro field NaN / +Inf |
| ``imu_implausible`` | accel 1e6 m/s^2, gyro 1e3 rad/s |
| ``imu_duplicate`` | each HIGHRES_IMU sent twice |
| ``imu_out_of_order`` | HIGHRES_IMU in swapped pairs (the later sample first) |
| ``quat_nonunit`` | ATTITUDE_QUATERNION with |q| = 1.5 |
| ``time_back`` | every timestamp 10 s earlier from ``T_START`` on (an autopilot reboot); T_START > 10 s |

The physics are untouched: only what the autopilot *says* is wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from sim.simulator import SimImuSample

TIME_BACK_S = 10.0


class StreamFaultKind(Enum):
    IMU_DROPOUT = "imu_dropout"
    IMU_STUCK = "imu_stuck"
    IMU_NAN = "imu_nan"
    IMU_INF = "imu_inf"
    IMU_IMPLAUSIBLE = "imu_implausible"
    IMU_DUPLICATE = "imu_duplicate"
    IMU_OUT_OF_ORDER = "imu_out_of_order"
    QUAT_NONUNIT = "quat_nonunit"
    TIME_BACK = "time_back"


@dataclass(frozen=True, slots=True)
class StreamFault:
    kind: StreamFaultKind
    t_start_s: float
    duration_s: float = math.inf

    def active(self, t_s: float) -> bool:
        return self.t_start_s <= t_s < self.t_start_s + self.duration_s


def parse_fault(text: str) -> StreamFault:
    """``KIND@T_START[:DURATION]``, e.g. ``imu_dropout@3.0:0.5``; ValueError naming what is wrong."""
    kind_s, sep, when = text.strip().partition("@")
    try:
        kind = StreamFaultKind(kind_s)
    except ValueError:
        known = ", ".join(k.value for k in StreamFaultKind)
        raise ValueError(f"--fault {text!r}: unknown kind {kind_s!r} (known: {known})") from None
    if not sep:
        raise ValueError(f"--fault {text!r}: expected KIND@T_START[:DURATION]")
    start_s, _, dur_s = when.partition(":")
    try:
        t0 = float(start_s)
        dur = float(dur_s) if dur_s else math.inf
    except ValueError:
        raise ValueError(f"--fault {text!r}: T_START and DURATION must be numbers (seconds)") from None
    if not (math.isfinite(t0) and t0 >= 0.0 and dur > 0.0):
        raise ValueError(f"--fault {text!r}: T_START must be >= 0 and DURATION > 0")
    if kind is StreamFaultKind.TIME_BACK and t0 <= TIME_BACK_S:
        raise ValueError(f"--fault {text!r}: time_back needs T_START > {TIME_BACK_S:g} s")
    return StreamFault(kind, t0, dur)


class FaultInjector:
    """Applies the configured faults to the IMU samples and timestamps the endpoint sends."""

    def __init__(self, faults: tuple[StreamFault, ...] = ()) -> None:
        self.faults = faults
        self._kinds = {f.kind for f in faults}
        self._stuck: SimImuSample | None = None
        self._held: SimImuSample | None = None  # out of order: the earlier sample, sent after the next
        self.applied = 0

    def __bool__(self) -> bool:
        return bool(self.faults)

    def _on(self, kind: StreamFaultKind, t_s: float) -> bool:
        return kind in self._kinds and any(f.kind is kind and f.active(t_s) for f in self.faults)

    def time_offset_s(self, t_s: float) -> float:
        return -TIME_BACK_S if self._on(StreamFaultKind.TIME_BACK, t_s) else 0.0

    def quat(self, q: np.ndarray, t_s: float) -> np.ndarray:
        if self._on(StreamFaultKind.QUAT_NONUNIT, t_s):
            self.applied += 1
            return q * 1.5
        return q

    def imu(self, s: SimImuSample) -> list[SimImuSample]:
        """The HIGHRES_IMU samples to send for ``s`` (none, one, two)."""
        t = s.t_s
        K = StreamFaultKind
        if not self.faults:
            return [s]
        out = s
        if self._on(K.IMU_DROPOUT, t):
            self.applied += 1
            return []
        if self._on(K.IMU_STUCK, t):
            if self._stuck is None:
                self._stuck = s
            out = SimImuSample(t, self._stuck.accel_b.copy(), self._stuck.gyro_b.copy())
            self.applied += 1
        else:
            self._stuck = s
        if self._on(K.IMU_NAN, t) or self._on(K.IMU_INF, t):
            v = math.nan if self._on(K.IMU_NAN, t) else math.inf
            out = SimImuSample(t, np.full(3, v), np.full(3, v))
            self.applied += 1
        elif self._on(K.IMU_IMPLAUSIBLE, t):
            out = SimImuSample(t, np.array([1e6, 1e6, 1e6]), np.array([1e3, 1e3, 1e3]))
            self.applied += 1
        if self._on(K.IMU_DUPLICATE, t):
            self.applied += 1
            return [out, out]
        if self._on(K.IMU_OUT_OF_ORDER, t):
            self.applied += 1
            if self._held is None:
                self._held = out
                return []
            first, self._held = self._held, None
            return [out, first]
        if self._held is not None:  # the fault ended with a sample held back
            first, self._held = self._held, None
            return [first, out]
        return [out]
