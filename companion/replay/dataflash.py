"""ArduPilot DataFlash (.bin) reader, through pymavlink's DFReader.

Messages: ``IMU`` (first instance: GyrX..Z, AccX..Z — the INS library's
*filtered* accel and gyro, low-passed at INS_ACCEL_FILTER / INS_GYRO_FILTER,
sampled at the logging rate), ``ATT`` (Roll, Pitch, Yaw in degrees -> quaternion),
``RCOU`` (C1..C16 PWM; the motors are the channels with SERVOn_FUNCTION 33..40),
``XKF1``/``NKF1`` (core 0: PN, PE, PD, VN, VE, VD), ``EV`` (armed, landed),
``PARM`` (MOT_PWM_MIN/MAX, MOT_SPIN_ARM/MIN/MAX, MOT_THST_EXPO, MOT_THST_HOVER,
INS_ACCEL_FILTER, INS_GYRO_FILTER, FRAME_CLASS). ``TimeUS`` is the autopilot's boot clock.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
from pymavlink import DFReader

from companion.replay.logdata import ImuSemantics, LogData, LogError, LogFormat, Stream, strictly_increasing

log = logging.getLogger(__name__)

MOTOR_FUNC_FIRST, MOTOR_FUNC_LAST = 33, 40  # SERVOn_FUNCTION Motor1..Motor8
FRAME_CLASS_MOTORS = {1: 4, 2: 6, 3: 8, 4: 8, 5: 6, 7: 3, 12: 12, 14: 8}  # quad, hexa, octa, octaquad, Y6, tri, ...
EV_ARMED, EV_DISARMED, EV_LAND_COMPLETE, EV_NOT_LANDED = 10, 11, 18, 28
WANTED = ["IMU", "ATT", "RCOU", "XKF1", "NKF1", "PARM", "EV", "MSG"]


def _euler_to_quat(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (rad) -> body-to-NED quaternions (w, x, y, z)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.column_stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def read_dataflash(path: str | Path) -> LogData:
    path = Path(path)
    if path.stat().st_size == 0:
        raise LogError("empty file")
    try:
        reader = DFReader.DFReader_binary(str(path), zero_time_base=False)
    except Exception as e:  # DFReader raises on files that are not DataFlash at all
        raise LogError(f"not a readable DataFlash log ({type(e).__name__}: {e})") from None
    rows: dict[str, list] = {k: [] for k in WANTED}
    params: dict[str, float] = {}
    n = 0
    bad = 0
    while True:
        try:
            m = reader.recv_match(type=WANTED)
        except Exception:  # a corrupt record: DFReader cannot resynchronise past some of them
            bad += 1
            break
        if m is None:
            break
        n += 1
        typ = m.get_type()
        if typ == "PARM":
            params[str(m.Name)] = float(m.Value)
        elif typ == "IMU":
            inst = getattr(m, "I", 0)
            if inst == 0:
                rows["IMU"].append((m.TimeUS, m.AccX, m.AccY, m.AccZ, m.GyrX, m.GyrY, m.GyrZ))
        elif typ == "ATT":
            rows["ATT"].append((m.TimeUS, m.Roll, m.Pitch, m.Yaw))
        elif typ == "RCOU":
            rows["RCOU"].append((m.TimeUS, *(float(getattr(m, f"C{i}", 0) or 0) for i in range(1, 17))))
        elif typ in ("XKF1", "NKF1"):
            if getattr(m, "C", 0) == 0:
                rows[typ].append((m.TimeUS, m.PN, m.PE, m.PD, m.VN, m.VE, m.VD))
        elif typ == "EV":
            rows["EV"].append((m.TimeUS, m.Id))
        elif typ == "MSG":
            rows["MSG"].append(str(m.Message))
    vehicle_type = next((s.split()[0] for s in rows["MSG"] if s.startswith(("ArduCopter", "ArduPlane", "APM:Copter",
                                                                             "ArduRover", "ArduSub", "Blimp"))), "")
    data = LogData(str(path), LogFormat.DATAFLASH, "ardupilot", ImuSemantics.FILTERED,
                   params=dict(sorted(params.items())))
    data.messages_read = n
    if vehicle_type:
        data.notes.append(f"firmware: {vehicle_type}")
    if bad:
        data.skipped.append("DataFlash: a corrupt record ended the read; the samples before it are used")
    if n == 0:
        raise LogError("no DataFlash messages (not a DataFlash log, or empty)")

    if rows["IMU"]:
        a = np.array(rows["IMU"], dtype=np.float64)
        t, (v,), dropped = strictly_increasing(a[:, 0] / 1e6, a[:, 1:7])
        data.imu = Stream(t, v)
        if dropped:
            data.skipped.append(f"IMU: {dropped} samples with repeated or non-finite values")
    else:
        data.skipped.append("no IMU messages")
    data.imu_filter_hz = params.get("INS_ACCEL_FILTER")
    data.gyro_filter_hz = params.get("INS_GYRO_FILTER")
    if data.imu_filter_hz:
        data.notes.append(f"IMU: filtered (INS_ACCEL_FILTER {data.imu_filter_hz:g} Hz, INS_GYRO_FILTER "
                          f"{data.gyro_filter_hz or 0:g} Hz); the motor outputs are filtered the same way")

    if rows["ATT"]:
        a = np.array(rows["ATT"], dtype=np.float64)
        q = _euler_to_quat(*(np.radians(a[:, k]) for k in (1, 2, 3)))
        t, (q,), _ = strictly_increasing(a[:, 0] / 1e6, q)
        data.attitude = Stream(t, q)
    else:
        data.skipped.append("no ATT messages")

    pos_rows = rows["XKF1"] or rows["NKF1"]
    if pos_rows:
        a = np.array(pos_rows, dtype=np.float64)
        t, (v,), _ = strictly_increasing(a[:, 0] / 1e6, a[:, 1:7])
        data.position = Stream(t, v)
        data.notes.append(f"position: {'XKF1' if rows['XKF1'] else 'NKF1'} core 0")
    else:
        data.skipped.append("no XKF1/NKF1: no position or velocity")

    ev = rows["EV"]
    landed = [(t / 1e6, 0.0 if i == EV_NOT_LANDED else 1.0) for t, i in ev if i in (EV_LAND_COMPLETE, EV_NOT_LANDED)]
    if landed:
        t, (v,), _ = strictly_increasing(np.array([x[0] for x in landed]), np.array([[x[1]] for x in landed]))
        data.landed = Stream(t, v)
    armed = [(t / 1e6, 1.0 if i == EV_ARMED else 0.0) for t, i in ev if i in (EV_ARMED, EV_DISARMED)]
    if armed:
        t, (v,), _ = strictly_increasing(np.array([x[0] for x in armed]), np.array([[x[1]] for x in armed]))
        data.armed = Stream(t, v)

    _motors(rows["RCOU"], params, vehicle_type, data)
    return data


def _param(params: dict[str, float], names: tuple[str, ...], default: float) -> float:
    for k in names:
        v = params.get(k)
        if v is not None and v > 0:
            return v
    return default


def _motors(rcou: list, params: dict[str, float], vehicle_type: str, data: LogData) -> None:
    if not rcou:
        data.skipped.append("no RCOU messages: no motor outputs")
        return
    funcs = {int(v): int(k[5:-9]) - 1 for k, v in params.items()
             if k.startswith("SERVO") and k.endswith("_FUNCTION") and MOTOR_FUNC_FIRST <= v <= MOTOR_FUNC_LAST}
    if funcs:
        n = max(funcs) - MOTOR_FUNC_FIRST + 1
        if any(MOTOR_FUNC_FIRST + i not in funcs for i in range(n)):
            data.skipped.append(f"SERVOn_FUNCTION: motors 1..{n} not all assigned: no motor outputs")
            return
        chans = [funcs[MOTOR_FUNC_FIRST + i] for i in range(n)]
        how = "SERVOn_FUNCTION"
    elif "Copter" in vehicle_type or ("MOT_PWM_MIN" in params and "SERVO1_FUNCTION" not in params):
        n = FRAME_CLASS_MOTORS.get(int(params.get("FRAME_CLASS", 1)), 4)
        chans = list(range(n))
        how = "C1..Cn (no SERVOn_FUNCTION parameters)"
    else:
        data.skipped.append("RCOU: no motor channels (no SERVOn_FUNCTION 33..40): not a multirotor "
                            f"({vehicle_type or 'unknown firmware'}); no motor outputs")
        return
    quadplane = any(params.get(f"SERVO{c + 1}_FUNCTION", 0) >= MOTOR_FUNC_FIRST for c in chans) and \
        "Q_M_PWM_MIN" in params
    pre = "Q_M_" if quadplane else "MOT_"
    lo = _param(params, (f"{pre}PWM_MIN", "RC3_MIN"), 1000.0)
    hi = _param(params, (f"{pre}PWM_MAX", "RC3_MAX"), 2000.0)
    spin_arm = params.get(f"{pre}SPIN_ARM", 0.1)
    spin_min = params.get(f"{pre}SPIN_MIN", 0.15)
    spin_max = params.get(f"{pre}SPIN_MAX", 0.95)
    expo = params.get(f"{pre}THST_EXPO", 0.65)
    a = np.array(rcou, dtype=np.float64)
    pwm = a[:, 1:][:, chans]
    s = (pwm - lo) / (hi - lo)
    # ArduPilot's thrust curve: actuator = spin_min + (spin_max - spin_min) * lin(thrust); the normalised output
    # here is the position within [spin_min, spin_max], whose relative thrust is (1 - expo) a + expo a^2
    act = np.clip((s - spin_min) / max(spin_max - spin_min, 1e-6), 0.0, 1.0)
    spinning = s >= 0.5 * spin_arm
    out = np.where(spinning, np.maximum(act, 1e-6), 0.0)  # spinning at idle or above; else stopped
    t, (out,), _ = strictly_increasing(a[:, 0] / 1e6, out)
    data.motors = Stream(t, out)
    data.n_motors = n
    data.thrust_model_factor = float(min(1.0, max(0.0, expo)))
    h = params.get(f"{pre}THST_HOVER")
    if h is not None and 0.05 < h < 0.95 and math.isfinite(h):
        data.hover_thrust_norm = float(h)
        data.notes.append(f"hover thrust {h:.3f} from {pre}THST_HOVER")
    data.notes.append(f"motors: RCOU channels {[c + 1 for c in chans]} ({how}), PWM {lo:.0f}..{hi:.0f} us, spin "
                      f"{spin_min:g}..{spin_max:g}, thrust expo {expo:g}")
