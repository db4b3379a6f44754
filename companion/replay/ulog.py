"""PX4 ULog (.ulg) reader, through pyulog.

Topics: ``sensor_combined`` (accelerometer_m_s2, gyro_rad: means over the
integration interval, ``*_integral_dt``), ``vehicle_attitude`` (q, at
``timestamp_sample`` when logged), ``actuator_motors`` (per-motor normalised
*thrust*, 0..1, after PX4's control allocation and before THR_MDL_FAC) or else
``actuator_outputs`` (PWM, normalised with PWM_MAIN_MIN/MAXn, PWM_MAIN_MIN/MAX or
PWM_MIN/MAX; THR_MDL_FAC is then the output's thrust curve),
``vehicle_local_position`` (x, y, z, vx, vy, vz where valid),
``vehicle_land_detected`` (landed) and ``vehicle_status`` (arming_state).
Timestamps are PX4's boot clock (``hrt_absolute_time``, µs).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from pyulog import ULog

from companion.replay.logdata import ImuSemantics, LogData, LogError, LogFormat, Stream, strictly_increasing

log = logging.getLogger(__name__)

TOPICS = ["sensor_combined", "vehicle_attitude", "actuator_motors", "actuator_outputs", "vehicle_local_position",
          "vehicle_land_detected", "vehicle_status", "hover_thrust_estimate"]
ARMING_STATE_ARMED = 2
PX4_MOTOR_FUNC_FIRST, PX4_MOTOR_FUNC_LAST = 101, 112  # PWM_MAIN_FUNCn: Motor 1..12
MAV_TYPE_MOTORS = {2: 4, 13: 6, 14: 8, 15: 8, 3: 4, 4: 4}  # quad, hexa, octo, ...; VTOLs: 4 lift motors
VTOL_MAV_TYPES = range(19, 26)


def _t(d: dict, prefer_sample: bool = True) -> np.ndarray:
    key = "timestamp_sample" if prefer_sample and "timestamp_sample" in d else "timestamp"
    # initial-state messages logged before the first sample carry a wrapped (negative) time
    return d[key].astype(np.int64).astype(np.float64) / 1e6


def _cols(d: dict, fmt: str, n: int) -> np.ndarray:
    return np.column_stack([d[fmt.format(i)].astype(np.float64) for i in range(n)])


def _dataset(ulog: ULog, name: str) -> dict | None:
    sets = sorted((x for x in ulog.data_list if x.name == name), key=lambda x: x.multi_id)
    return sets[0].data if sets else None


def read_ulog(path: str | Path) -> LogData:
    path = Path(path)
    try:
        ulog = ULog(str(path), TOPICS, parse_header_only=False)
    except Exception as e:  # pyulog raises plain Exceptions on bad headers / truncated definitions
        raise LogError(f"not a readable ULog ({type(e).__name__}: {e})") from None
    params = {k: float(v) for k, v in sorted(ulog.initial_parameters.items())}
    data = LogData(str(path), LogFormat.ULOG, "px4", ImuSemantics.INTERVAL_MEAN, params=params)
    data.messages_read = sum(len(x.data["timestamp"]) for x in ulog.data_list)
    if ulog.changed_parameters:
        data.notes.append(f"{len(ulog.changed_parameters)} parameter changes during the log ignored "
                          "(the initial values are used)")
    if getattr(ulog, "file_corruption", False):
        data.skipped.append("ULog: corrupt data in the file; pyulog skipped to the next valid message")

    sc = _dataset(ulog, "sensor_combined")
    if sc is None:
        data.skipped.append("no sensor_combined: no IMU")
    else:
        t = _t(sc, prefer_sample=False)
        vals = np.hstack([_cols(sc, "accelerometer_m_s2[{}]", 3), _cols(sc, "gyro_rad[{}]", 3)])
        t, (vals,), dropped = strictly_increasing(t, vals)
        data.imu = Stream(t, vals)
        if dropped:
            data.skipped.append(f"sensor_combined: {dropped} samples with repeated or non-finite values")
        if "gyro_integral_dt" in sc and len(t) > 1:
            idt = np.median(sc["gyro_integral_dt"].astype(np.float64))
            idt_s = idt / 1e6 if idt > 1.0 else idt  # µs in newer logs, s in older ones
            dt = float(np.median(np.diff(t)))
            data.notes.append(f"sensor_combined: integration interval {idt_s * 1e3:.2f} ms, logged every "
                              f"{dt * 1e3:.2f} ms" + (" (subsampled: each sample is the mean of its last "
                                                     "interval only)" if dt > 1.5 * idt_s else ""))

    att = _dataset(ulog, "vehicle_attitude")
    if att is None:
        data.skipped.append("no vehicle_attitude")
    else:
        t, (q,), dropped = strictly_increasing(_t(att), _cols(att, "q[{}]", 4))
        data.attitude = Stream(t, q)

    _read_motors(ulog, data)

    lp = _dataset(ulog, "vehicle_local_position")
    if lp is None:
        data.skipped.append("no vehicle_local_position: no position or velocity (no drag term, no plane points)")
    else:
        t = _t(lp)
        vals = np.column_stack([lp[k].astype(np.float64) for k in ("x", "y", "z", "vx", "vy", "vz")])
        ok = np.ones(len(t), dtype=bool)
        for k in ("z_valid", "v_z_valid"):
            if k in lp:
                ok &= lp[k] != 0
        if not np.all(ok):
            data.skipped.append(f"vehicle_local_position: {int((~ok).sum())} samples with an invalid height")
        xy_bad = np.zeros(len(t), dtype=bool)
        for k in ("xy_valid", "v_xy_valid"):
            if k in lp:
                xy_bad |= lp[k] == 0
        if np.any(xy_bad & ok):
            # no horizontal fix (no GPS): the height still gates touchdowns; horizontal terms read as zero
            vals[np.ix_(xy_bad, [0, 1, 3, 4])] = 0.0
            data.notes.append(f"vehicle_local_position: {int((xy_bad & ok).sum())} samples without a horizontal "
                              "fix: horizontal position and velocity taken as zero")
        t, (vals,), _ = strictly_increasing(t[ok], vals[ok])
        data.position = Stream(t, vals) if len(t) else None

    ld = _dataset(ulog, "vehicle_land_detected")
    if ld is not None:
        t = np.maximum(_t(ld, prefer_sample=False), ulog.start_timestamp / 1e6)
        t, (v,), _ = strictly_increasing(t, ld["landed"].astype(np.float64)[:, None])
        data.landed = Stream(t, v)
    vs = _dataset(ulog, "vehicle_status")
    if vs is not None:
        t = np.maximum(_t(vs, prefer_sample=False), ulog.start_timestamp / 1e6)
        armed = (vs["arming_state"] == ARMING_STATE_ARMED).astype(np.float64)[:, None]
        t, (v,), _ = strictly_increasing(t, armed)
        data.armed = Stream(t, v)

    hte = _dataset(ulog, "hover_thrust_estimate")
    if hte is not None and "hover_thrust" in hte:
        ok = hte["valid"] != 0 if "valid" in hte else np.ones(len(hte["hover_thrust"]), dtype=bool)
        h = hte["hover_thrust"][ok].astype(np.float64)
        h = h[np.isfinite(h) & (h > 0.05) & (h < 0.95)]
        if h.size:
            data.hover_thrust_norm = float(np.median(h))
            data.notes.append(f"hover thrust {data.hover_thrust_norm:.3f} from hover_thrust_estimate")
    if data.hover_thrust_norm is None and 0.05 < params.get("MPC_THR_HOVER", 0.0) < 0.95:
        data.hover_thrust_norm = params["MPC_THR_HOVER"]
        data.notes.append(f"hover thrust {data.hover_thrust_norm:.3f} from MPC_THR_HOVER")
    return data


def _n_motors(ulog: ULog, params: dict[str, float]) -> int | None:
    n = params.get("CA_ROTOR_COUNT")
    if n is not None and n > 0:
        return int(n)
    mt = int(params.get("MAV_TYPE", -1))
    if mt in MAV_TYPE_MOTORS:
        return MAV_TYPE_MOTORS[mt]
    if mt in VTOL_MAV_TYPES:
        return 4
    return None


def _read_motors(ulog: ULog, data: LogData) -> None:
    params = data.params
    n = _n_motors(ulog, params)
    am = _dataset(ulog, "actuator_motors")
    if am is not None:
        ctrl = _cols(am, "control[{}]", 12)
        used = [i for i in range(12) if np.any(np.isfinite(ctrl[:, i]))]
        if n is None:
            n = len(used)
        if n >= 3:
            vals = np.nan_to_num(ctrl[:, :n], nan=0.0)  # NaN: output disabled (disarmed)
            t, (vals,), _ = strictly_increasing(_t(am), np.clip(vals, 0.0, 1.0))
            data.motors = Stream(t, vals)
            data.n_motors = n
            data.thrust_model_factor = 0.0  # actuator_motors is relative thrust already
            data.notes.append(f"motors: actuator_motors control[0..{n - 1}] (relative thrust)")
            return
    outs = sorted((x for x in ulog.data_list if x.name == "actuator_outputs"), key=lambda x: x.multi_id)
    if not outs:
        data.skipped.append("no actuator_motors or actuator_outputs: no motor outputs")
        return
    if n is None:
        data.skipped.append("actuator_outputs: motor count unknown (no CA_ROTOR_COUNT, MAV_TYPE not a multirotor)")
        return
    funcs = {int(params[k]): int(k[len("PWM_MAIN_FUNC"):]) - 1 for k in params
             if k.startswith("PWM_MAIN_FUNC") and PX4_MOTOR_FUNC_FIRST <= params[k] <= PX4_MOTOR_FUNC_LAST}
    inst, chans, how = 0, list(range(n)), "outputs 1..n"
    if funcs and all(PX4_MOTOR_FUNC_FIRST + i in funcs for i in range(n)):
        chans = [funcs[PX4_MOTOR_FUNC_FIRST + i] for i in range(n)]
        how = "PWM_MAIN_FUNCn"
    else:
        # no function parameters: the lift motors are the group of n outputs whose mean varies most
        # (they move together with the collective thrust; control surfaces and constants do not)
        best = None
        for k, ds in enumerate(outs):
            o = _cols(ds.data, "output[{}]", 16)
            for start in range(0, 16 - n + 1, 4):
                var = float(np.var(o[:, start:start + n].mean(axis=1)))
                if best is None or var > best[0] + 1e-9:
                    best = (var, k, start)
        if best is not None and (best[1], best[2]) != (0, 0):
            inst, chans = best[1], list(range(best[2], best[2] + n))
            how = "largest common-mode variation (no PWM_MAIN_FUNCn parameters)"
    ds = outs[inst].data
    pwm = _cols(ds, "output[{}]", 16)[:, chans]
    lo = np.array([_pwm_param(params, "MIN", c) for c in chans])
    hi = np.array([_pwm_param(params, "MAX", c) for c in chans])
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
        data.notes.append("actuator_outputs: no PWM range parameters; the vehicle file's output map is used")
        data.motors = Stream(*_pwm_rows(_t(ds, prefer_sample=False), pwm))
        data.motors_are_pwm = True
    else:
        norm = np.clip((pwm - lo) / (hi - lo), 0.0, 1.0)
        norm[pwm < lo] = 0.0  # below the armed minimum (disarmed PWM): stopped
        t, (norm,), _ = strictly_increasing(_t(ds, prefer_sample=False), norm)
        data.motors = Stream(t, norm)
        data.notes.append(f"motors: actuator_outputs[{inst}] outputs {[c + 1 for c in chans]} ({how}), PWM "
                          f"{lo.min():.0f}..{hi.max():.0f} us")
    data.n_motors = n
    data.thrust_model_factor = float(params.get("THR_MDL_FAC", 0.0))


def _pwm_rows(t: np.ndarray, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t2, (v,), _ = strictly_increasing(t, vals)
    return t2, v


def _pwm_param(params: dict[str, float], which: str, chan: int) -> float:
    for key in (f"PWM_MAIN_{which}{chan + 1}", f"PWM_MAIN_{which}", f"PWM_{which}"):
        v = params.get(key)
        if v is not None and v > 0:
            return float(v)
    return float("nan")
