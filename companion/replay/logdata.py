"""What a log reader hands to the driver: per-stream arrays on the vehicle clock, the log's
parameters, and notes on what was skipped.

ULog and DataFlash readers fill :class:`LogData` (whole arrays, so inputs can be
resampled onto the IMU clock, see :mod:`companion.replay.streams`); the .tlog
reader hands over decoded samples in arrival order instead, as the daemon sees them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
LOG_SUFFIXES = (".ulg", ".bin", ".tlog")  # what a directory is searched for
REBOOT = "reboot"  # in a .tlog's sample list: the autopilot restarted, reset the pipeline here


class LogFormat(Enum):
    ULOG = "ulog"
    DATAFLASH = "dataflash"
    TLOG = "tlog"


class ImuSemantics(Enum):
    """What one logged IMU sample means."""

    INTERVAL_MEAN = "interval_mean"  # delta velocity / delta angle over the integration interval, divided by dt
    FILTERED = "filtered"  # an instantaneous value of a low-passed signal (ArduPilot INS_*_FILTER)


class LogError(Exception):
    """The file is not a log this reader can use at all (one-line reason)."""


@dataclass(slots=True)
class Stream:
    """One stream: times (s, vehicle clock, strictly increasing) and values (rows)."""

    t_s: FloatArray  # (n,)
    values: FloatArray  # (n, k)

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(slots=True)
class LogData:
    path: str
    format: LogFormat
    autopilot: str  # "px4", "ardupilot", "unknown"
    imu_semantics: ImuSemantics
    imu: Stream | None = None  # values: accel_b (3) m/s^2, gyro_b (3) rad/s
    attitude: Stream | None = None  # values: q_ned_b (w, x, y, z)
    motors: Stream | None = None  # values: normalised outputs 0..1 in autopilot motor order (0: stopped)
    position: Stream | None = None  # values: pos_ned (3) m, vel_ned (3) m/s
    landed: Stream | None = None  # values: (landed 0/1,) from the autopilot's own land detector
    armed: Stream | None = None  # values: (armed 0/1,)
    params: dict[str, float] = field(default_factory=dict)
    # the output map the motor stream went through: thrust model factor of the *normalised* outputs, etc.
    thrust_model_factor: float | None = None  # None: the vehicle file's
    hover_thrust_norm: float | None = None  # the autopilot's own hover-thrust estimate (relative thrust, 0..1)
    imu_filter_hz: float | None = None  # FILTERED: the low-pass corner of the logged accelerometer
    gyro_filter_hz: float | None = None
    n_motors: int | None = None
    motors_are_pwm: bool = False  # motor values are raw PWM (µs): the driver maps them through the vehicle file
    notes: list[str] = field(default_factory=list)  # what was read, and how
    skipped: list[str] = field(default_factory=list)  # what was skipped, and why
    messages_read: int = 0


def strictly_increasing(t: FloatArray, *arrays: FloatArray) -> tuple[FloatArray, list[FloatArray], int]:
    """Sort by time (stable) and drop repeated or non-finite timestamps; returns the count dropped."""
    ok = np.isfinite(t)
    for a in arrays:
        ok &= np.all(np.isfinite(a.reshape(a.shape[0], int(np.prod(a.shape[1:])))), axis=1)
    t2 = t[ok]
    arrs = [a[ok] for a in arrays]
    order = np.argsort(t2, kind="stable")
    t2 = t2[order]
    arrs = [a[order] for a in arrs]
    if t2.size:
        keep = np.concatenate(([True], np.diff(t2) > 0.0))
        t2 = t2[keep]
        arrs = [a[keep] for a in arrs]
    return t2, arrs, int(t.shape[0] - t2.shape[0])


@dataclass(slots=True)
class TlogSamples:
    """A .tlog decoded in arrival order, as the daemon would see it (no resampling)."""

    path: str
    samples: list[object]  # typed samples in arrival order (and ``"reboot"`` markers)
    data: LogData  # the same content as streams (for the checks, the summary and the plot)
