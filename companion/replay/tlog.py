"""MAVLink telemetry log (.tlog) reader: the frames through pymavlink's ``MAVLink.decode``, the daemon's own
:class:`companion.io.decode.MavlinkDecoder` for the meaning (one decoder for live and replay).

A .tlog is a stream of 8-byte big-endian wall-clock µs stamps, each followed by one
MAVLink frame (both directions). The wall stamps are ignored: samples carry the
vehicle's clock from the messages. The samples are handed over in arrival order,
exactly as the daemon would push them (no resampling: replay is faithful to live).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

import companion.link._mav as _mav  # MAVLink 2 before pymavlink is imported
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


TLOG_STAMP_BYTES = 8  # the big-endian wall-clock µs before every frame
MARKER_V1, MARKER_V2 = 0xFE, 0xFD
FRAME_OVERHEAD_V1 = 8  # header 6 + checksum 2
FRAME_OVERHEAD_V2 = 12  # header 10 + checksum 2
SIGNATURE_BYTES = 13
IFLAG_SIGNED = 0x01


def iter_tlog_frames(buf: bytes, mav: Any) -> Iterator[Any | None]:
    """The MAVLink messages of a .tlog's bytes, in file order, each through pymavlink's own
    ``MAVLink.decode`` (header, length, checksum, payload); ``None`` once for each unreadable stretch.

    The framing is that of pymavlink's tlog index (``mavutil.mavmmaplog``): an 8-byte stamp, then a frame
    whose length its header gives. Where no valid frame follows (garbage, a corrupted or cut frame) the
    reader moves to the next byte that could start a frame (a MAVLink marker 8 bytes on) and tries again,
    as a robust parser resynchronises (a frame of an unknown message, which carries no checksum pymavlink can
    check, does not end a resynchronisation)."""
    n = len(buf)
    ofs = 0
    in_bad = False
    decode = mav.decode
    unknown = _mav.mav.MAVLink_unknown
    while ofs + TLOG_STAMP_BYTES + 3 <= n:
        start = ofs + TLOG_STAMP_BYTES
        marker = buf[start]
        if marker == MARKER_V2:
            end = start + buf[start + 1] + FRAME_OVERHEAD_V2 + (SIGNATURE_BYTES if buf[start + 2] & IFLAG_SIGNED else 0)
        elif marker == MARKER_V1:
            end = start + buf[start + 1] + FRAME_OVERHEAD_V1
        else:
            end = -1
        msg = None
        if 0 < end <= n:
            try:
                msg = decode(bytearray(buf[start:end]))
            except Exception:  # pymavlink's MAVError, or struct errors on a bad header
                msg = None
        if msg is not None and in_bad and isinstance(msg, unknown):
            msg = None  # while resynchronising, an unknown message id is no evidence of a frame (no checksum)
        if msg is not None:
            in_bad = False
            ofs = end
            yield msg
            continue
        if not in_bad:
            in_bad = True
            yield None
        # the next byte that could be a marker, 8 bytes after a stamp's start
        nxt = [j for j in (buf.find(b"\xfd", start + 1), buf.find(b"\xfe", start + 1)) if j >= 0]
        if not nxt:
            break
        ofs = min(nxt) - TLOG_STAMP_BYTES


def read_tlog(path: str | Path, vehicle: VehicleParams) -> TlogSamples:
    from companion.link._mav import MAVLink

    path = Path(path)
    try:
        buf = path.read_bytes()
    except OSError as e:
        raise LogError(f"not a readable .tlog ({type(e).__name__}: {e})") from None
    dec = MavlinkDecoder(DecoderConfig(vehicle=vehicle))
    samples: list[object] = []
    n = bad = 0
    for msg in iter_tlog_frames(buf, MAVLink(None)):
        if msg is None:
            bad += 1
            continue
        n += 1
        s = dec.decode(msg)
        if dec.take_reboot():
            samples.append(REBOOT)
        if s is not None:
            samples.append(s)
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
        data.skipped.append(f"{bad} unreadable stretches (corrupt or truncated frames, garbage)")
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
    imu: list[tuple[float, ...]] = []
    att: list[tuple[float, ...]] = []
    mot: list[tuple[float, ...]] = []
    pos: list[tuple[float, ...]] = []
    landed: list[tuple[float, float]] = []
    armed: list[tuple[float, float]] = []
    width = 0
    for s in samples:  # one pass, by exact type (the decoder's sample classes)
        tp = type(s)
        if tp is ImuSample:
            imu.append((s.t_s, *s.accel_b, *s.gyro_b))  # type: ignore[attr-defined]
        elif tp is AttitudeSample:
            att.append((s.t_s, *s.q_ned_b))  # type: ignore[attr-defined]
        elif tp is MotorOutputs:
            mot.append((s.t_s, *s.outputs))  # type: ignore[attr-defined]
            width = max(width, len(s.outputs))  # type: ignore[attr-defined]
        elif tp is LocalPosition:
            pos.append((s.t_s, *s.pos_ned, *s.vel_ned))  # type: ignore[attr-defined]
        elif tp is LandedStateSample and s.state is not LandedState.UNDEFINED:  # type: ignore[attr-defined]
            landed.append((s.t_s, 1.0 if s.state is LandedState.ON_GROUND else 0.0))  # type: ignore[attr-defined]
        elif tp is AutopilotStateSample:
            armed.append((s.t_s, 1.0 if s.armed else 0.0))  # type: ignore[attr-defined]
    if mot and any(len(r) != width + 1 for r in mot):  # channel counts changed: pad with stopped motors
        mot = [r + (0.0,) * (width + 1 - len(r)) for r in mot]
    for name, rows in (("imu", imu), ("attitude", att), ("motors", mot), ("position", pos), ("landed", landed),
                       ("armed", armed)):
        if rows:
            a = np.array(rows, dtype=np.float64)
            setattr(data, name, Stream(a[:, 0], a[:, 1:]))
