"""MAVLink telemetry log (.tlog) reader: pymavlink's tlog reader for the framing, the daemon's own
:class:`companion.io.decode.MavlinkDecoder` for the meaning (one decoder for live and replay).

A .tlog is a stream of 8-byte big-endian wall-clock µs stamps, each followed by one
MAVLink frame (both directions). The wall stamps are ignored: samples carry the
vehicle's clock from the messages. The samples are handed over in arrival order,
exactly as the daemon would push them (no resampling: replay is faithful to live).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

import companion.link._mav  # noqa: F401  (MAVLink 2 before pymavlink's mavutil is imported)
from companion.core.samples import (
    AttitudeSample,
    AutopilotStateSample,
    ImuSample,
    LandedState,
    LandedStateSample,
    LocalPosition,
    MotorOutputs,
)
from companion.core.vehicle import VehicleParams
from companion.io.decode import DecoderConfig, MavlinkDecoder
from companion.replay.logdata import REBOOT, ImuSemantics, LogData, LogError, LogFormat, Stream, TlogSamples

log = logging.getLogger(__name__)


def read_tlog(path: str | Path, vehicle: VehicleParams) -> TlogSamples:
    from pymavlink import mavutil

    path = Path(path)
    try:
        conn = mavutil.mavlink_connection(str(path), dialect="common", robust_parsing=True)
    except Exception as e:
        raise LogError(f"not a readable .tlog ({type(e).__name__}: {e})") from None
    dec = MavlinkDecoder(DecoderConfig(vehicle=vehicle))
    samples: list[object] = []
    n = bad = 0
    while True:
        try:
            msg = conn.recv_msg()
        except Exception:  # a truncated last frame
            bad += 1
            break
        if msg is None:
            break
        n += 1
        if msg.get_type() == "BAD_DATA":
            bad += 1
            continue
        s = dec.decode(msg)
        if dec.take_reboot():
            samples.append(REBOOT)
        if s is not None:
            samples.append(s)
    conn.close()
    if n == 0:
        raise LogError("no MAVLink frames: not a .tlog")
    info = dec.imu_stream
    interval_mean = info.is_interval_mean if info.is_interval_mean is not None else True
    kind = dec.autopilot.value if dec.autopilot is not None else "unknown"
    data = LogData(str(path), LogFormat.TLOG, kind,
                   ImuSemantics.INTERVAL_MEAN if interval_mean else ImuSemantics.FILTERED)
    data.messages_read = n
    data.n_motors = vehicle.n_rotors
    if bad:
        data.skipped.append(f"{bad} frames unreadable (corrupt or truncated)")
    c = dec.counters
    for (typ, reason), k in sorted(c.rejected.items(), key=lambda kv: (kv[0][0], kv[0][1].value)):
        data.skipped.append(f"decoder: {k} {typ} rejected ({reason.value})")
    if c.other_system:
        data.notes.append(f"{c.other_system} messages from other systems/components ignored")
    if c.reboots:
        data.notes.append(f"{c.reboots} autopilot reboots: the pipeline restarts at each")
    data.notes.append(f"IMU: {info.message or 'none'} "
                      f"({'mean over the integration interval' if interval_mean else 'low-passed'}); "
                      "inputs pushed as they arrived")
    _streams(samples, data)
    return TlogSamples(str(path), samples, data)


def _streams(samples: list[object], data: LogData) -> None:
    """The same content as arrays (counts, coverage, the plot, the land-detector comparison)."""
    imu = [(s.t_s, *s.accel_b, *s.gyro_b) for s in samples if isinstance(s, ImuSample)]
    att = [(s.t_s, *s.q_ned_b) for s in samples if isinstance(s, AttitudeSample)]
    mot = [(s.t_s, *s.outputs) for s in samples if isinstance(s, MotorOutputs)]
    pos = [(s.t_s, *s.pos_ned, *s.vel_ned) for s in samples if isinstance(s, LocalPosition)]
    landed = [(s.t_s, 1.0 if s.state is LandedState.ON_GROUND else 0.0) for s in samples
              if isinstance(s, LandedStateSample) and s.state is not LandedState.UNDEFINED]
    armed = [(s.t_s, 1.0 if s.armed else 0.0) for s in samples if isinstance(s, AutopilotStateSample)]
    for name, rows in (("imu", imu), ("attitude", att), ("motors", mot), ("position", pos), ("landed", landed),
                       ("armed", armed)):
        if rows:
            a = np.array(rows, dtype=np.float64)
            setattr(data, name, Stream(a[:, 0], a[:, 1:]))
