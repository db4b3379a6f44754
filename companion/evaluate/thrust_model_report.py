"""Standing bias vs contact, the thrust model learned in flight, thresholds that follow the vehicle: the
``thrust`` section of docs/SUPERVISION.md (``companion report supervision --only thrust``).

Scored against the simulator's truth (its external force, truth.csv), on flights the simulator flies with
rotors that differ from the vehicle file the companion uses (``physics.thrust_scale``,
``physics.thrust_model_factor``):

- **scale error**: ±10 % thrust, starting landed (take-off at 1 s) or in hover; the time from the start of
  flight to the first calibration finding (a THRUST_MODEL or THRUST_SCALE event with
  ``thrust_scale_error``), the scale found, and whether a 1 N push 13 s into the flight is reported as a
  ``contact``; any other ``contact`` is counted as false;
- **wrong-shape curve**: each shipped airframe with the simulated rotors on another curve (and 5 % more
  thrust), 90 s of ordinary flight (take-off, climbs, descents, legs, landing, on the ground after): the
  vertical force error of the user estimator against the first-order response of the truth while
  manoeuvring, in the first minute of flight and after it, as a fraction of the weight, learned
  (``apply = "auto"``) and with the file's model kept (``apply = "report"``); every ``contact`` and
  collision in the flight (there is none in the truth).
"""

from __future__ import annotations

import datetime as _dt
import math
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.estimation import CalibrationApply, CalibrationKind, CalibrationStatus
from companion.core.pipeline import PipelineConfig
from companion.core.supervision.events import EventType
from companion.evaluate.harness import Harness
from companion.evaluate.metrics import ideal_lowpass, truth_at, truth_wrench_ned
from companion.evaluate.sweep_impacts import airframes
from sim.scenario import Scenario, parse_scenario

SCALES = (0.9, 1.1)
STARTS = ("landed", "hover")
SCALE_AIRFRAMES = ("paper-quad", "x500-3kg")
NOISY_SCALE = 1.1  # also flown with the noisy IMU profile (MPU-6000 and frame vibration), outside the acceptance
PUSH_N = 1.0
PUSH_AFTER_FLIGHT_S = 13.0  # the push starts this long after the start of flight
PUSH_S = 3.0
REPORT_BAR_S = 10.0
CURVE_FLIGHT_S = 90.0
LEARN_S = 60.0  # "after a minute of ordinary flight"
ERROR_BAR_FRAC = 0.05
CURVE_SCALE = 1.05
TAKEOFF_T_S = 1.0
AIRBORNE_M = 0.3  # above the resting height: flying
MANOEUVRE_SPEED_M_S = 0.2  # |v| above: manoeuvring


def wrong_curve(fac_file: float) -> float:
    """The simulated rotors' THR_MDL_FAC for a file's: 0.35 away from it, inside [0, 1]."""
    return fac_file + 0.35 if fac_file <= 0.5 else fac_file - 0.35


def scale_scenario(vehicle: str, scale: float, start: str, imu: str = "icm42688") -> Scenario:
    t0 = TAKEOFF_T_S if start == "landed" else 0.0
    d: dict[str, Any] = {
        "name": f"thrust-scale-{vehicle}-{scale}-{start}", "duration_s": t0 + PUSH_AFTER_FLIGHT_S + PUSH_S + 2.0,
        "seed": 3, "vehicle": vehicle,
        "initial": {"state": start, "pos_ned_m": [0.0, 0.0, -1.5] if start == "hover" else [0.0, 0.0, 0.0]},
        "physics": {"thrust_scale": scale}, "imu": {"profile": imu, "rate_hz": 250.0},
        "applied": [{"t_start_s": t0 + PUSH_AFTER_FLIGHT_S, "t_end_s": t0 + PUSH_AFTER_FLIGHT_S + PUSH_S,
                     "force_ned_n": [PUSH_N, 0.0, 0.0], "ramp_s": 0.2}],
    }
    if start == "landed":
        d["reference"] = {"actions": [{"t_s": TAKEOFF_T_S, "action": "takeoff", "altitude_m": 1.5}]}
    return parse_scenario(d)


def curve_scenario(vehicle: str, fac_true: float, imu: str = "icm42688") -> Scenario:
    """Take off, then climbs and descents of 1.5 m and legs of 3 m for a minute and more, land, stay landed."""
    wps: list[dict[str, Any]] = []
    t = TAKEOFF_T_S + 5.0
    legs = [(0, 0, -2.0), (3, 0, -2.0), (3, 0, -3.5), (0, 2, -3.5), (0, 2, -2.0), (-2, 0, -2.5), (-2, -2, -1.2),
            (0, 0, -3.0), (2, 2, -3.0), (2, 2, -1.5), (0, 0, -1.5)]
    for k in range(2):
        for x, y, z in legs[: len(legs) if k == 0 else 8]:
            wps.append({"t_s": t, "pos_ned_m": [float(x), float(y), z], "vel_ned_m_s": [0.0, 0.0, 0.0]})
            t += 3.5
    land_t = t + 1.0
    return parse_scenario({
        "name": f"thrust-curve-{vehicle}", "duration_s": CURVE_FLIGHT_S, "seed": 5, "vehicle": vehicle,
        "initial": {"state": "landed", "pos_ned_m": [0.0, 0.0, 0.0]},
        "physics": {"thrust_scale": CURVE_SCALE, "thrust_model_factor": fac_true},
        "imu": {"profile": imu, "rate_hz": 250.0},
        "reference": {"waypoints": wps, "actions": [
            {"t_s": TAKEOFF_T_S, "action": "takeoff", "altitude_m": 2.0},
            {"t_s": TAKEOFF_T_S + 5.0, "action": "mission"},
            {"t_s": min(land_t, CURVE_FLIGHT_S - 15.0), "action": "land"}]},
    })


def _config(apply: CalibrationApply) -> PipelineConfig:
    pc = PipelineConfig()
    ep = pc.estimator_params
    return replace(pc, estimator_params=replace(ep, calibration=replace(ep.calibration, apply=apply)))


@dataclass(frozen=True, slots=True)
class _Run:
    harness: Harness
    estimates: np.ndarray  # rows of harness.ESTIMATE_COLUMNS
    calibration: list[Any]
    t_flight_s: float  # the truth's start of flight (0 when starting in the air)


def _run(sc: Scenario, apply: CalibrationApply) -> _Run:
    h = Harness(sc, _config(apply))
    cal: list[Any] = []
    h.output_listeners.append(lambda o: cal.extend(o.calibration))
    res = h.run()
    sim = h.sim
    assert sim.truth is not None
    z = sim.truth.column("pos_ned_z")
    t = sim.truth.column("t_s")
    up = np.flatnonzero(z < z[0] - 0.03)
    t_flight = 0.0 if sc.initial.state.value == "hover" else (float(t[up[0]]) if up.size else math.inf)
    return _Run(h, res.estimates, cal, t_flight)


def scale_job(args: tuple[str, float, str, str]) -> dict[str, Any]:
    vehicle, scale, start, imu = args
    sc = scale_scenario(vehicle, scale, start, imu)
    r = _run(sc, CalibrationApply.AUTO)
    finding = [c for c in r.calibration if c.status is CalibrationStatus.THRUST_SCALE_ERROR
               and c.kind in (CalibrationKind.THRUST_MODEL, CalibrationKind.THRUST_SCALE)]
    push_t = sc.applied[0].t_start_s
    contacts = [e for e in r.harness.events if e.type is EventType.CONTACT_START]
    push = [e for e in contacts if push_t <= e.t_s <= push_t + PUSH_S]
    applied = [c for c in r.calibration if c.kind is CalibrationKind.THRUST_MODEL_APPLIED]
    return {
        "vehicle": vehicle, "scale": scale, "start": start, "imu": imu,
        "report_s": finding[0].t_s - r.t_flight_s if finding else math.nan,
        "found_scale": finding[0].thrust_scale if finding else math.nan,
        "applied_scale": applied[-1].thrust_scale if applied else math.nan,
        "applied_fac": applied[-1].thrust_model_factor if applied else math.nan,
        "push_contact": bool(push),
        "push_force_n": math.sqrt(sum(x * x for x in push[0].force_ned)) if push else math.nan,
        "false_contacts": len(contacts) - len(push),
        "collisions": sum(e.type is EventType.COLLISION for e in r.harness.events),
    }


def _vertical_errors(r: _Run) -> tuple[float, float, float, float]:
    """(max, RMS) of |f_z error| / weight while manoeuvring, in the first minute of flight and after it."""
    h = r.harness
    sim = h.sim
    est = r.estimates[r.estimates[:, 10] > 0.5]  # valid
    t_tr, f_tr, _ = truth_wrench_ned(sim)
    k = h.pipeline.config.estimator_params.k_i_force_rad_s
    ideal_z = ideal_lowpass(t_tr, f_tr[:, 2], k)
    idx = np.clip(np.searchsorted(t_tr, est[:, 0] - 1e-9), 0, len(t_tr) - 1)
    err = np.abs(est[:, 3] - ideal_z[idx]) / sim.vehicle.weight_n
    tr = truth_at(sim, est[:, 0])
    z0 = float(sim.truth.column("pos_ned_z")[0]) if sim.truth is not None else 0.0
    speed = np.sqrt(tr["vel_ned_x"] ** 2 + tr["vel_ned_y"] ** 2 + tr["vel_ned_z"] ** 2)
    # airborne, moving, and a second clear of the ground (take-off and touchdown are the ground's force)
    flying = (tr["pos_ned_z"] < z0 - AIRBORNE_M) & (speed > MANOEUVRE_SPEED_M_S)
    t = est[:, 0] - r.t_flight_s
    early = flying & (t > 1.0) & (t <= LEARN_S)
    late = flying & (t > LEARN_S)

    def mx(m: np.ndarray) -> tuple[float, float]:
        return (float(np.max(err[m])), float(np.sqrt(np.mean(err[m] ** 2)))) if m.any() else (math.nan, math.nan)

    return (*mx(early), *mx(late))


def curve_job(args: tuple[str, str]) -> dict[str, Any]:
    vehicle, apply = args
    from companion.config.vehicle import load_vehicle

    fac_file = load_vehicle(vehicle).thrust_model_factor
    fac_true = wrong_curve(fac_file)
    r = _run(curve_scenario(vehicle, fac_true), CalibrationApply(apply))
    e_max, e_rms, l_max, l_rms = _vertical_errors(r)
    ev = r.harness.events
    landing = [e.t_s for e in ev if e.type is EventType.LANDING]
    contacts = [e.t_s for e in ev if e.type is EventType.CONTACT_START]
    applied = [c for c in r.calibration if c.kind is CalibrationKind.THRUST_MODEL_APPLIED]
    model = r.harness.pipeline.estimator.thrust_model
    sup = r.harness.pipeline.supervisor
    return {
        "vehicle": vehicle, "apply": apply, "fac_file": fac_file, "fac_true": fac_true,
        "scale_true": CURVE_SCALE, "scale_used": model[0], "fac_used": model[1], "applications": len(applied),
        "early_max": e_max, "early_rms": e_rms, "late_max": l_max, "late_rms": l_rms,
        "contacts": len(contacts), "contacts_after_landing": sum(1 for t in contacts if landing and t >= landing[0]),
        "contacts_after_minute": sum(1 for t in contacts if t - r.t_flight_s > LEARN_S),
        "collisions": sum(e.type is EventType.COLLISION for e in ev),
        "weight_n": sup.mg, "f_c_floor_n": max(sup.f_c_n), "f_c_n": max(sup.noise.f_c_n),
        "sigma_n": max(sup.noise.sigma_ned), "f_contact_n": sup.f_contact_n,
    }


def _f(x: float, scale: float = 1.0, nd: int = 1) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x * scale:.{nd}f}"


def build_thrust_section(out_dir: Path, workers: int) -> str:
    t0 = time.perf_counter()
    frames = airframes()
    scale_jobs = [(v, s, st, "icm42688") for v in SCALE_AIRFRAMES if v in frames for s in SCALES for st in STARTS]
    scale_jobs += [(v, NOISY_SCALE, st, "noisy") for v in SCALE_AIRFRAMES if v in frames for st in STARTS]
    curve_jobs = [(v, a) for v in frames for a in ("auto", "report")]
    with ProcessPoolExecutor(max_workers=workers) as ex:
        scale_rows = list(ex.map(scale_job, scale_jobs))
        curve_rows = list(ex.map(curve_job, curve_jobs))
    wall = time.perf_counter() - t0
    return markdown(scale_rows, curve_rows, wall)


def markdown(scale_rows: list[dict[str, Any]], curve_rows: list[dict[str, Any]], wall_s: float) -> str:
    L = ["## Standing bias, the thrust model learned in flight, thresholds that follow the vehicle", "",
         "`companion report supervision --only thrust` (companion/evaluate/thrust_model_report.py), scored "
         "against the simulator's truth (its external force). ICM-42688 IMU at 250 Hz, the default pipeline "
         "(`[estimator.calibration] apply = \"auto\"`). The simulated rotors differ from the vehicle file the "
         "companion uses (scenario `physics.thrust_scale`, `physics.thrust_model_factor`); the learner and the "
         "policy are described in docs/ESTIMATION.md.", "",
         f"### Thrust-scale error ±10 %: found within {REPORT_BAR_S:.0f} s of flight, then a {PUSH_N:.0f} N push "
         "is a contact", "",
         "Flight starts at the take-off (1 s) or, starting in hover, at 0. The push is "
         f"{PUSH_N:.0f} N along north for {PUSH_S:.0f} s, {PUSH_AFTER_FLIGHT_S:.0f} s into the flight.", "",
         "| airframe | IMU | true scale | start | finding after s | scale found | applied (scale, THR_MDL_FAC) | "
         "push a contact | its force N | other contacts | collisions |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in scale_rows:
        L.append(f"| {r['vehicle']} | {r['imu']} | {r['scale']:.2f} | {r['start']} | {_f(r['report_s'], nd=2)} | "
                 f"{_f(r['found_scale'], nd=3)} | {_f(r['applied_scale'], nd=3)}, {_f(r['applied_fac'], nd=2)} | "
                 f"{'yes' if r['push_contact'] else 'no'} | {_f(r['push_force_n'], nd=2)} | "
                 f"{r['false_contacts']} | {r['collisions']} |")
    ok_scale = all(r["report_s"] <= REPORT_BAR_S and r["push_contact"] and r["false_contacts"] == 0
                   for r in scale_rows if r["imu"] == "icm42688")
    L += ["", f"ICM-42688: all found within {REPORT_BAR_S:.0f} s, every push a contact and no other: "
          f"**{'yes' if ok_scale else 'no'}**. The `noisy` rows (MPU-6000 densities and frame vibration, scaled "
          "with the airframe) are outside the acceptance: on the 3 kg airframe the contact tracker's bar, raised "
          "by the measured spread, stands above a 1 N push.", "",
          f"### Wrong-shape thrust curve: vertical force error under {ERROR_BAR_FRAC:.0%} of the weight after "
          "a minute; no contact in climbs, descents or after landing", "",
          f"{CURVE_FLIGHT_S:.0f} s: take-off, climbs and descents of 1.5 m, legs of 2-3 m (waypoints 3.5 s apart), "
          "landing, on the ground to the end. The simulated rotors have "
          f"{CURVE_SCALE:.2f} x the file's thrust on a curve 0.35 away from the file's THR_MDL_FAC. Error: the "
          "user estimator's vertical force (K = 3 rad/s) against the same first-order response of the truth's, "
          f"airborne (> {AIRBORNE_M} m) and moving (> {MANOEUVRE_SPEED_M_S} m/s), as % of the weight: in the first "
          f"minute of flight, and after {LEARN_S:.0f} s. `report`: the file's model kept (the learner only "
          "reports), for comparison.", "",
          "| airframe | policy | THR_MDL_FAC file → true | model used at the end (scale, fac) | applications | "
          "max error, 1st minute | RMS, 1st minute | max error after | RMS after | contacts | after a minute | "
          "after landing | collisions |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in curve_rows:
        L.append(f"| {r['vehicle']} | {r['apply']} | {r['fac_file']:.2f} → {r['fac_true']:.2f} | "
                 f"{r['scale_used']:.3f}, {r['fac_used']:.2f} | {r['applications']} | "
                 f"{_f(r['early_max'], 100)} % | {_f(r['early_rms'], 100)} % | {_f(r['late_max'], 100)} % | "
                 f"{_f(r['late_rms'], 100)} % | {r['contacts']} | {r['contacts_after_minute']} | "
                 f"{r['contacts_after_landing']} | "
                 f"{r['collisions']} |")
    auto = [r for r in curve_rows if r["apply"] == "auto"]
    ok_err = all(r["late_max"] < ERROR_BAR_FRAC for r in auto)
    ok_contacts = all(r["contacts"] == 0 for r in auto)
    ok_late = all(r["contacts_after_minute"] == 0 for r in auto)
    L += ["", f"Learned, every airframe under {ERROR_BAR_FRAC:.0%} after a minute: **{'yes' if ok_err else 'no'}**; "
          f"no contact after the first minute on any airframe: **{'yes' if ok_late else 'no'}**; none at all: "
          f"**{'yes' if ok_contacts else 'no'}**.", "",
          "### Thresholds that follow the vehicle", "",
          "The configured thresholds (`f_c_n` 0.6 N, `f_contact_n` 0.4 N) raised to the vehicle's weight "
          "(`collision_weight_frac` 3 %, `contact_weight_frac` 2 %) and `f_c` to 5 x the RMS of the band-passed "
          "force measured on airborne samples outside impacts (companion/core/supervision/thresholds.py); the contact "
          "tracker raises its bar further with its own measured spread (the wind's). At the end of each learned "
          "flight above:", "",
          "| airframe | weight N | f_c from the weight N | measured RMS N | f_c in force N | f_contact N |",
          "|---|---|---|---|---|---|"]
    for r in auto:
        L.append(f"| {r['vehicle']} | {r['weight_n']:.2f} | {r['f_c_floor_n']:.2f} | {r['sigma_n']:.3f} | "
                 f"{r['f_c_n']:.2f} | {r['f_contact_n']:.2f} |")
    L += ["",
          f"{len(scale_rows) + len(curve_rows)} flights, {wall_s:.0f} s wall on {platform.machine()}, Python "
          f"{platform.python_version()}, {_dt.datetime.now(_dt.UTC):%Y-%m-%d %H:%M} UTC.", ""]
    return "\n".join(L)


# The learner's documentation in docs/ESTIMATION.md (``companion report estimation`` writes it after its results).
ESTIMATION_SECTION = """## Thrust model learned in flight

A wrong rotor model puts a body-z force proportional to thrust into every estimate: true thrust
`T = s T_model` reads as an external `-(s - 1) T_model` along body z (docs/THEORY.md, "Rotor output map and
input wrench"). In hover it is a standing force that a supervisor takes for a contact that never ends, and that
hides a real push. Two parts of `companion/core/estimation` deal with it:

- **The hover / landed check** (`calibration.py`): a 2 s hover window (still, level, thrust near the weight)
  gives the relative scale `(-m a_z + c) / T_model`, a 1 s landed window the accelerometer's body-z offset `c`
  (`thrust_scale` and `accel_offset` calibration events).
- **The learner** (`thrust_learning.py`): the curve itself, thrust against normalised output, identified from
  ordinary flight. Each rotor is modelled as the vehicle file's `T_i = T_max_rot scale (fac s_i^2 + (1 - fac) s_i)`
  (PX4's THR_MDL_FAC, ArduPilot's MOT_THST_EXPO; `rotor_map.py`), i.e. linear in `(c2, c1) = scale (fac, 1 - fac)`
  with the regressors `sum s_i^2`, `sum s_i`; the measurement is `T = -m a_z + f_drag_z + c` (body z, centre of
  mass). Both sides are low-passed alike (0.1 s) and fitted by recursive least squares in information form with
  exponential forgetting (60 s), each sample weighted as one independent sample per filter time constant and
  entering the fit 1 s after it was taken (`commit_delay_s`: the samples still waiting when the gate closes,
  the moments before a contact is detected or a touchdown, are dropped); the
  vehicle file's curve is a prior that is never forgotten (1-sigma 0.2 on the scale, 0.1 on the factor), so a
  direction the flight has not excited (hover only: the shape) stays at the file's value instead of winding
  up. The fit comes with its 1-sigma (scale, factor, and the thrust predicted at the operating point; the
  noise taken as the larger of 1 % of the weight and the fit's residual over the discounted data) and its
  residual. It runs on the calibrator's 100 Hz sub-sampled stream of the user estimator (its drag model and
  lever arm), off the per-sample path; the outputs behind the modelled, lagged rotor speeds are recovered
  through the curve in use.

**When it learns.** The pipeline opens the learner's gate while the supervisor says airborne and no contact
*of the flight's own* is open; samples also need a modelled thrust of 0.5–2.5 x the weight and a tilt under
0.8 rad, and the first 0.5 s after the gate opens are skipped. A contact that opens within 1.5 s
(`standing_s`) of the flight's start (the take-off, or the first airborne sample of a flight that starts in
the air) is a bias present from the start, a calibration matter (a thrust-model error, a payload): the learner
learns through it. A bare `StreamingEstimator` keeps the gate closed (it cannot know contacts) and only runs
the hover / landed check.

**What is reported.** `thrust_model` calibration events: the first confident fit, then one every 10 s while
learning, with `thrust_scale`, `thrust_model_factor`, `scale_sigma`, `fac_sigma`, `residual_n`, and status
`thrust_scale_error` when the learned curve differs from the one in use by more than `scale_tolerance` (3 %)
somewhere on the outputs in use (0.7–1.3 x the recent mean output).

**What is applied: an explicit, logged, configurable policy** (`CalibrationParams.apply`, the daemon's
`[estimator.calibration] apply`, docs/CONFIG.md):

- `auto` (the default): a fit that is confident (1-sigma of the thrust at the operating point at most 1 %,
  at least 1 s of data) and has differed from the model in use by more than 3 % (`scale_tolerance`) on the
  outputs in use for 2 s (`apply_confirm_s`: the slow vertical force of gusts makes the fit wander by a few
  per cent for seconds; a difference over twice that is not waited for) is applied by the pipeline to both
  estimators at once (the motor map's THR_MDL_FAC and the allocation's scale,
  `StreamingEstimator.set_thrust_model`; the rotor speeds held, queued and in the motor-lag state are mapped
  again through the new curve, so the modelled lag makes no transient), at most every 2 s, only while the
  vehicle is steady (the hover detector's "still") and never while an impact is being measured; it is logged
  (INFO) and reported (`thrust_model_applied`). The force steps by
  the bias removed: the supervisor neither detects nor tracks contacts for the next 50 ms (five time
  constants of its detection filter), then restarts its baseline, slow filters and wind estimate from the
  detection filter, as after a take-off (`Supervisor.thrust_model_changing` / `thrust_model_changed`);
- `report`: nothing is applied; the vehicle file's model and `thrust_scale` stay. The replay uses `report`:
  it calibrates its own way (docs/REPLAY.md).

**Limits.** A push that starts within about half a second after an application is taken into the restarted
wind estimate (as after a take-off). A payload present from the take-off is learned into the model (it is a
standing bias, and along body z in hover it looks exactly like one); a push that starts within `standing_s` of
the take-off and lasts is learned too. The shape is identified only over the outputs flown: the thrust near
full output is the prior's extrapolation. With a thrust-setpoint input model there are no per-rotor outputs:
only the hover / landed check runs. Results against the simulator's truth: docs/SUPERVISION.md, "Standing
bias, the thrust model learned in flight, thresholds that follow the vehicle".
"""
