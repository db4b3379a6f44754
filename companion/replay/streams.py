"""Offline input alignment for ULog and DataFlash logs: the inputs resampled onto the IMU clock.

Logs store attitude, motor outputs and position at their own (often low, 10-50 Hz)
rates. Held as they are, a 10 Hz motor stream turns every thrust change into a
0.1 s step the accelerometer never saw, i.e. a spurious force pulse. A log is
offline, so each input is interpolated onto the IMU samples from the samples on
both sides (the live daemon can only hold the latest):

- attitude at each IMU time ``t_i`` (normalised linear interpolation of the
  quaternions, the IMU's own timestamp);
- motor outputs as the value at the middle of ``[t_i, t_{i+1}]``, stamped
  ``t_i``: the zero-order hold the estimator applies over that interval then
  carries the interval's mean command;
- a filtered IMU (ArduPilot's INS_ACCEL_FILTER) gets its motor outputs through
  the same 2nd-order Butterworth low-pass at the IMU rate, so the modelled thrust
  has the measured acceleration's delay and smoothing;
- position and velocity stay at their own times (the supervisor extrapolates them).

No input is interpolated across a gap longer than ``MAX_INTERP_GAP_S``; after
the last sample of a stream it is held for at most ``MAX_HOLD_S``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, lfilter, lfilter_zi

from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs
from companion.replay.logdata import FloatArray, ImuSemantics, LogData, Stream

MAX_INTERP_GAP_S = 0.5  # a longer hole in an input stream is not bridged
MAX_HOLD_S = 0.1  # after a stream's last sample (the estimator's freshness limit)

Sample = AttitudeSample | MotorOutputs | LocalPosition | ImuSample


@dataclass(slots=True)
class Aligned:
    """Inputs on the IMU clock (row i belongs to IMU sample i)."""

    t_s: FloatArray  # (n,) IMU times
    imu: FloatArray  # (n, 6)
    q: FloatArray  # (n, 4)
    q_ok: np.ndarray  # (n,) bool
    u: FloatArray  # (n, m) motor outputs, normalised
    u_ok: np.ndarray  # (n,) bool
    position: Stream | None


def _bracket(t_src: FloatArray, t: FloatArray) -> tuple[np.ndarray, np.ndarray, FloatArray, np.ndarray]:
    """Indices j0, j1 of the samples around each ``t``, the weight of j1 and a validity mask."""
    n = t_src.shape[0]
    j1 = np.searchsorted(t_src, t, side="right")
    j0 = np.clip(j1 - 1, 0, n - 1)
    j1c = np.clip(j1, 0, n - 1)
    span = t_src[j1c] - t_src[j0]
    inside = (j1 > 0) & (j1 < n)
    w = np.where(inside & (span > 0), (t - t_src[j0]) / np.where(span > 0, span, 1.0), 0.0)
    ok = inside & (span <= MAX_INTERP_GAP_S)
    after = j1 >= n
    ok |= after & (t - t_src[n - 1] <= MAX_HOLD_S)  # held briefly after the last sample
    return j0, j1c, np.clip(w, 0.0, 1.0), ok


def interp_quat(src: Stream, t: FloatArray) -> tuple[FloatArray, np.ndarray]:
    if len(src) == 0:
        return np.zeros((t.shape[0], 4)), np.zeros(t.shape[0], dtype=bool)
    j0, j1, w, ok = _bracket(src.t_s, t)
    q0 = src.values[j0]
    q1 = src.values[j1]
    q1 = np.where((np.sum(q0 * q1, axis=1) < 0.0)[:, None], -q1, q1)  # the shorter way round
    q = (1.0 - w)[:, None] * q0 + w[:, None] * q1
    nrm = np.linalg.norm(q, axis=1)
    ok &= nrm > 0.5
    q = q / np.where(nrm > 0, nrm, 1.0)[:, None]
    q = np.where((q[:, :1] < 0.0), -q, q)  # w >= 0: one representation, whatever the log used
    return q, ok


def interp_linear(src: Stream, t: FloatArray) -> tuple[FloatArray, np.ndarray]:
    if len(src) == 0:
        return np.zeros((t.shape[0], src.values.shape[1])), np.zeros(t.shape[0], dtype=bool)
    j0, j1, w, ok = _bracket(src.t_s, t)
    v = (1.0 - w)[:, None] * src.values[j0] + w[:, None] * src.values[j1]
    return v, ok


def lowpass2(x: FloatArray, ok: np.ndarray, cutoff_hz: float, fs_hz: float) -> FloatArray:
    """2nd-order Butterworth low-pass along axis 0, restarted (at steady state) after every invalid stretch."""
    if not (0.0 < cutoff_hz < 0.45 * fs_hz):
        return x
    b, a = butter(2, cutoff_hz / (0.5 * fs_hz))
    zi = lfilter_zi(b, a)
    y = x.copy()
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return y
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate(([0], breaks + 1))
    ends = np.concatenate((breaks + 1, [idx.size]))
    for s, e in zip(starts, ends):
        seg = slice(idx[s], idx[e - 1] + 1)
        for k in range(x.shape[1]):
            y[seg, k], _ = lfilter(b, a, x[seg, k], zi=zi * x[seg][0, k])
    return y


def align(data: LogData, motors: Stream | None) -> Aligned:
    """Resample attitude and (already normalised) motor outputs onto the IMU clock."""
    assert data.imu is not None
    t = data.imu.t_s
    n = t.shape[0]
    if data.attitude is not None:
        q, q_ok = interp_quat(data.attitude, t)
    else:
        q, q_ok = np.zeros((n, 4)), np.zeros(n, dtype=bool)
    if motors is not None and len(motors):
        t_mid = np.empty_like(t)
        t_mid[:-1] = 0.5 * (t[:-1] + t[1:])
        t_mid[-1:] = t[-1:]
        u, u_ok = interp_linear(motors, t_mid)
        if data.imu_semantics is ImuSemantics.FILTERED and data.imu_filter_hz and n > 2:
            fs = 1.0 / float(np.median(np.diff(t)))
            u = lowpass2(u, u_ok, float(data.imu_filter_hz), fs)
    else:
        u, u_ok = np.zeros((n, 0)), np.zeros(n, dtype=bool)
    return Aligned(t, data.imu.values, q, q_ok, u, u_ok, data.position)


def iter_samples(al: Aligned) -> Iterator[Sample]:
    """Typed samples in time order: per IMU sample its attitude and motor outputs, the positions up to it,
    then the IMU sample itself."""
    t = al.t_s.tolist()
    imu = al.imu.tolist()
    q = al.q.tolist()
    u = al.u.tolist()
    q_ok = al.q_ok.tolist()
    u_ok = al.u_ok.tolist()
    pos = al.position
    pt: list[float] = pos.t_s.tolist() if pos is not None else []
    pv: list[list[float]] = pos.values.tolist() if pos is not None else []
    j = 0
    npos = len(pt)
    for i, ti in enumerate(t):
        if q_ok[i]:
            qi = q[i]
            yield AttitudeSample(ti, (qi[0], qi[1], qi[2], qi[3]))
        if u_ok[i]:
            yield MotorOutputs(ti, tuple(u[i]))
        while j < npos and pt[j] <= ti:
            v = pv[j]
            yield LocalPosition(pt[j], (v[0], v[1], v[2]), (v[3], v[4], v[5]))
            j += 1
        a = imu[i]
        yield ImuSample(ti, (a[0], a[1], a[2]), (a[3], a[4], a[5]))
