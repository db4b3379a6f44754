"""Wind is not touch: false contacts in gusty wind and pushes in that wind, scored against the simulator.

Each cell flies one shipped airframe with the realistic IMU (ICM-42688 at 250 Hz) in a mean wind from a
seeded random horizontal direction with Dryden gusts (L = 50 m): a hover at 1.5 m with slow legs of
1-3 m (the drag model sees the vehicle's own velocity as well as the wind's). Two runs per cell:

- *wind only*: every `collision` and `contact` event is false (the simulator's truth has no obstacle and no
  applied force);
- *pushes*: the same flight with a 1 N push (0.2 s ramps, held 3 s) on the airframe's rearmost contact
  point every 15 s, along a seeded random horizontal direction; a push is detected when a `contact` starts
  while it acts (from its start to the end of its ramp down), and every other `contact` is false.

``python -m companion.evaluate.wind_touch --minutes 10`` prints the table; ``companion report supervision``
writes it to docs/SUPERVISION.md (:func:`section`).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import platform
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.config.vehicle import load_vehicle
from companion.core.pipeline import PipelineConfig
from companion.core.supervision.events import CollisionEvent, ContactEvent, EventType
from companion.core.supervision.supervisor import SupervisorParams
from companion.evaluate.harness import Harness
from sim.scenario import Scenario, parse_scenario

AIRFRAMES = ("paper-quad", "hummingbird", "hexa-x", "x500-3kg")
# (mean wind m/s, Dryden sigma m/s): calm, then the 3-8 m/s with gusts growing with the wind
WINDS: tuple[tuple[float, float], ...] = ((0.0, 0.0), (3.0, 1.0), (5.0, 1.5), (8.0, 2.0))
GUST_LENGTH_M = 50.0
PUSH_N = 1.0
PUSH_HOLD_S = 3.0
PUSH_RAMP_S = 0.2
PUSH_EVERY_S = 15.0
# a contact is dated when its step first crossed the bar: one dated after the push has gone (its ramp down
# ended) is its release, not the push (a false contact)
PUSH_DETECT_AFTER_END_S = PUSH_RAMP_S
HOVER_ALT_M = 1.5
LEG_EVERY_S = 12.0


@dataclass(frozen=True, slots=True)
class Push:
    t_start_s: float
    t_end_s: float  # the end of the hold (the ramp down follows)
    force_ned_n: tuple[float, float, float]


def rear_point_b(vehicle: str) -> list[float]:
    """The airframe's rearmost contact point (on the hull: an arm tip or a rotor guard)."""
    v = load_vehicle(vehicle)
    pts = np.asarray(v.contact_points_b, dtype=float)
    return [float(x) for x in pts[int(np.argmin(pts[:, 0]))]]


def wind_scenario(vehicle: str, wind_m_s: float, sigma_m_s: float, duration_s: float, seed: int,
                  pushes: bool) -> tuple[Scenario, list[Push]]:
    rng = np.random.default_rng(seed)
    heading = float(rng.uniform(0.0, 2.0 * math.pi))
    wind = [wind_m_s * math.cos(heading), wind_m_s * math.sin(heading), 0.0]
    home = np.array([0.0, 0.0, -HOVER_ALT_M])
    waypoints: list[dict[str, Any]] = [{"t_s": 0.0, "pos_ned_m": home.tolist(), "vel_ned_m_s": [0.0, 0.0, 0.0]}]
    t = 0.0
    p = home.copy()
    while t + LEG_EVERY_S < duration_s:
        t += LEG_EVERY_S
        p = home + np.concatenate([rng.uniform(-1.5, 1.5, 2), rng.uniform(-0.3, 0.3, 1)])
        waypoints.append({"t_s": t, "pos_ned_m": p.tolist(), "vel_ned_m_s": [0.0, 0.0, 0.0],
                          "yaw_deg": float(rng.uniform(-60.0, 60.0))})
    d: dict[str, Any] = {
        "name": f"wind-{vehicle}-{wind_m_s:g}", "vehicle": vehicle, "duration_s": duration_s, "seed": seed,
        "initial": {"state": "hover", "pos_ned_m": home.tolist()},
        "reference": {"waypoints": waypoints, "actions": [{"t_s": 0.0, "action": "mission"}]},
        "imu": {"profile": "icm42688", "rate_hz": 250},
    }
    if wind_m_s > 0.0 or sigma_m_s > 0.0:
        d["wind"] = {"mean_ned_m_s": wind, "gust_model": "dryden" if sigma_m_s > 0.0 else "none",
                     "gust_sigma_m_s": sigma_m_s, "gust_length_m": GUST_LENGTH_M}
    plist: list[Push] = []
    if pushes:
        point = rear_point_b(vehicle)
        t = PUSH_EVERY_S / 2.0
        applied = []
        while t + PUSH_HOLD_S + PUSH_RAMP_S + 2.0 < duration_s:
            a = float(rng.uniform(0.0, 2.0 * math.pi))
            f = (PUSH_N * math.cos(a), PUSH_N * math.sin(a), 0.0)
            applied.append({"t_start_s": t, "t_end_s": t + PUSH_HOLD_S + PUSH_RAMP_S, "force_ned_n": list(f),
                            "point_b_m": point, "ramp_s": PUSH_RAMP_S})
            plist.append(Push(t, t + PUSH_HOLD_S + PUSH_RAMP_S, f))
            t += PUSH_EVERY_S
        d["applied"] = applied
    return parse_scenario(d), plist


@dataclass(frozen=True, slots=True)
class CellRun:
    vehicle: str
    wind_m_s: float
    sigma_m_s: float
    pushes: bool
    duration_s: float
    collisions: int
    contacts: int  # contact starts
    false_contacts: int  # contact starts not matched to a push
    pushes_total: int
    pushes_detected: int
    delays_s: tuple[float, ...]  # contact start minus push start, per detected push
    longest_false_s: float  # the longest false contact (its end minus start; nan when none)
    wind_error_m_s: float  # RMS of |wind estimate - the simulator's wind| over the second half, outside contacts
    wall_s: float
    thrust_learning: bool = True  # the pipeline's in-flight thrust-model learner on (the default)


def _config(thrust_learning: bool, supervisor: SupervisorParams | None = None) -> PipelineConfig:
    c = PipelineConfig() if supervisor is None else PipelineConfig(supervisor=supervisor)
    if thrust_learning:
        return c
    ep = c.estimator_params
    cal = replace(ep.calibration, learning=replace(ep.calibration.learning, enabled=False))
    return replace(c, estimator_params=replace(ep, calibration=cal))


def run_cell(vehicle: str, wind_m_s: float, sigma_m_s: float, duration_s: float, seed: int = 1,
             pushes: bool = False, thrust_learning: bool = True, supervisor: SupervisorParams | None = None
             ) -> CellRun:
    """One flight of a cell (``supervisor``: the supervisor's parameters, default the pipeline's)."""
    import time

    sc, plist = wind_scenario(vehicle, wind_m_s, sigma_m_s, duration_s, seed, pushes)
    h = Harness(sc, _config(thrust_learning, supervisor))
    sup = h.pipeline.supervisor
    winds: list[float] = []
    every = max(1, round(0.1 / h.sim.dt_s))
    t0 = time.perf_counter()
    n_max = round(sc.duration_s / h.sim.dt_s)
    done = 0
    while done < n_max:
        done += h.step(min(every, n_max - done))
        if h.sim.t_s > duration_s / 2.0 and not sup.in_contact:
            w_est, w_true = sup.wind_ned, h.sim.wind_ned
            winds.append(math.dist(w_est, (float(w_true[0]), float(w_true[1]), float(w_true[2]))))
    wall = time.perf_counter() - t0
    h.sim.finish()
    events = h.events
    starts = [e for e in events if isinstance(e, ContactEvent) and e.type is EventType.CONTACT_START]
    ends = {e.contact_id: e.t_s for e in events if isinstance(e, ContactEvent) and e.type is EventType.CONTACT_END}
    detected: list[float] = []
    matched: set[int] = set()
    for p in plist:
        hit = [e for e in starts if p.t_start_s <= e.t_s <= p.t_end_s + PUSH_DETECT_AFTER_END_S
               and e.contact_id not in matched]
        if hit:
            matched.add(hit[0].contact_id)
            detected.append(hit[0].t_s - p.t_start_s)
    false = [e for e in starts if e.contact_id not in matched]
    durations = [ends.get(e.contact_id, sc.duration_s) - e.t_s for e in false]
    werr = float(np.sqrt(np.mean(np.square(winds)))) if winds else math.nan
    return CellRun(vehicle, wind_m_s, sigma_m_s, pushes, duration_s,
                   sum(1 for e in events if isinstance(e, CollisionEvent)), len(starts), len(false), len(plist),
                   len(detected), tuple(detected), max(durations) if durations else math.nan, werr, wall,
                   thrust_learning)


def _job(args: tuple[str, float, float, float, int, bool, bool]) -> CellRun:
    return run_cell(*args)


def sweep(minutes: float, push_minutes: float, workers: int = 2, seed: int = 1,
          airframes: tuple[str, ...] = AIRFRAMES, winds: tuple[tuple[float, float], ...] = WINDS) -> list[CellRun]:
    jobs = [(v, w, s, 60.0 * minutes, seed, False, True) for v in airframes for w, s in winds]
    jobs += [(v, w, s, 60.0 * push_minutes, seed + 1, True, learn) for learn in (True, False) for v in airframes
             for w, s in winds]
    # the long runs first: the pool's two workers finish together
    with ProcessPoolExecutor(max_workers=workers) as ex:
        return list(ex.map(_job, jobs))


def _f(x: float, nd: int = 2) -> str:
    return "–" if not math.isfinite(x) else f"{x:.{nd}f}"


def markdown(runs: list[CellRun]) -> list[str]:
    quiet = {(r.vehicle, r.wind_m_s): r for r in runs if not r.pushes}
    pushed = {(r.vehicle, r.wind_m_s): r for r in runs if r.pushes and r.thrust_learning}
    alone = {(r.vehicle, r.wind_m_s): r for r in runs if r.pushes and not r.thrust_learning}
    L = ["| airframe | wind m/s | gust σ m/s | flight min | collisions | contacts | longest false contact s | "
         "wind estimate error m/s | 1 N pushes detected | push delay median s | false contacts with pushes | "
         "pushes detected, thrust learner off | false contacts, learner off |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(quiet, key=lambda k: (AIRFRAMES.index(k[0]) if k[0] in AIRFRAMES else 99, k[1])):
        q = quiet[key]
        p = pushed.get(key)
        push_cols = ("– | – | –" if p is None else
                     f"{p.pushes_detected}/{p.pushes_total} | "
                     f"{_f(float(np.median(p.delays_s)) if p.delays_s else math.nan)} | {p.false_contacts}")
        a = alone.get(key)
        alone_cols = "– | –" if a is None else f"{a.pushes_detected}/{a.pushes_total} | {a.false_contacts}"
        L.append(f"| {q.vehicle} | {q.wind_m_s:g} | {q.sigma_m_s:g} | {q.duration_s / 60.0:g} | {q.collisions} | "
                 f"{q.contacts} | {_f(q.longest_false_s)} | {_f(q.wind_error_m_s)} | {push_cols} | {alone_cols} |")
    return L


def section(minutes: float = 10.0, push_minutes: float = 2.0, workers: int = 2) -> list[str]:
    """The docs/SUPERVISION.md section "Wind is not touch" (a section builder of ``companion report
    supervision``)."""
    return section_text(sweep(minutes, push_minutes, workers), minutes, push_minutes)


def section_text(runs: list[CellRun], minutes: float, push_minutes: float) -> list[str]:
    """The section's markdown from the runs of :func:`sweep`."""
    L = ["## Wind is not touch", "",
         f"Produced by `python -m companion.evaluate.wind_touch --minutes {minutes:g} --push-minutes "
         f"{push_minutes:g}` (also `companion report supervision --only wind`) on "
         f"{_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M UTC')} ({platform.machine()}, 2 workers on a "
         "shared 2-core machine). Each airframe hovers at "
         f"{HOVER_ALT_M:g} m and flies slow legs of 1-3 m every {LEG_EVERY_S:g} s in a mean wind from a random "
         f"horizontal direction with Dryden gusts (L = {GUST_LENGTH_M:g} m), ICM-42688 IMU at 250 Hz. "
         "Wind only: every `collision` or `contact` is false. With pushes: the same flight with a 1 N push "
         f"(held {PUSH_HOLD_S:g} s, {PUSH_RAMP_S:g} s ramps) every {PUSH_EVERY_S:g} s at the rearmost contact "
         "point in a random horizontal direction; detected when a `contact` is dated while the push acts (from "
         "its start to the end of its ramp down; a contact dated after that is its release, a false one). The "
         "wind estimate error is the RMS of the distance between the supervisor's wind estimate and the "
         "simulator's wind (gusts included) over the second half of the flight, outside contacts.", ""]
    L += markdown(runs)
    L += ["", "Method (`companion/core/supervision/aero.py`, `contacts.py`): the aerodynamic force is the "
          "vehicle file's linear drag on the air-relative velocity, with the wind estimated online from the "
          "slow external force, the attitude and LOCAL_POSITION_NED's velocity on contact-free samples (time "
          "constant 0.5 s); the contact residual (what the wind does not explain) is taken against the wind "
          "estimate of 0.5 s before, so a push's ramp is not learnt as wind before it is confirmed. A contact "
          "is a step of the residual that stands out of its measured per-axis spread (5 σ, never below the "
          "0.4 N floor: the still-air behaviour) and holds for 0.25 s; while a contact is open the wind "
          "estimate is held, and a step on top of an open contact is a contact of its own (docs/EVENTS.md). "
          "The Dryden gusts' fast tail (their spectrum falls as 1/ω² above V/L, so a tracked wind still wanders) "
          "is what raises the bar in strong wind on the draggier airframes. Where the force acts is the second "
          "test: the wind acts about the centre of pressure, on the body z axis of a symmetric airframe, so its "
          "torque is roll and pitch only, while a push on the hull's rim twists the vehicle about z; the yaw "
          "torque residual (the slow yaw torque less a torque bias learnt like the wind) against its own "
          "measured spread (5 σ, never below f_contact times half the rim radius) opens a contact too, and such "
          "a contact ends when its twist and its force have gone. The simulator applies the drag's torque about "
          "the vehicle file's centre of pressure (the x500-3kg's 6 cm above its centre of mass; the others' at "
          "it). The last two columns repeat the push runs with the pipeline's in-flight thrust-model learner "
          "off: the separation alone.", "",
          "Limits (what the supervisor cannot tell apart, with IMU, motor outputs, attitude and position alone):",
          "",
          "- a push that builds up slower than the wind tracker (over more than ~1 s) is learnt as wind, and a "
          "contact already present at a take-off or when a learned thrust model is applied is taken for wind;",
          "- under an open contact the wind estimate is held: in strong gusts the wind can change under a long "
          "push by more than the bar, so the contact may end late (when its remainder falls below half the bar "
          "or the wind comes back) or a gust may open a second contact on top of it;",
          "- the drag coefficients are the vehicle file's (not identified online); a wrong drag shows as a wind "
          "estimate that changes with the vehicle's own velocity;",
          "- the wind estimate has a vertical component (bounded only by `max_wind_m_s`), so a standing vertical "
          "bias is taken for vertical wind until the thrust model's calibration removes it;",
          "- the force bar grows with the airframe's drag: on the x500-3kg (0.25 / 0.4 N/(m/s)) the gusts' wander "
          "in 5-8 m/s puts it above 1 N, so a 1 N push is found there only by its twist: one that points at "
          "the centre of mass (radial) has none and is missed in 8 m/s; a vehicle that cannot hold its yaw "
          "against a push's twist (weak yaw authority) turns under it, and its changing twist is taken for the "
          "same contact's level;",
          "- applying a learned thrust model restarts the slow filters and the wind estimate, so the pipeline "
          "applies one only while no contact of the flight's own is open or being timed "
          "(`companion/core/pipeline.py`); a push that begins while a model is being applied "
          "(within ~0.5 s of it) is still taken in (the push columns with and without the learner show the two "
          "together).",
          ""]
    return L


def build_wind_section(out_dir: Path, workers: int) -> str:
    """The section builder of ``companion report supervision`` (``--only wind``): the full 10 minutes per
    cell (``out_dir`` unused: no figures)."""
    del out_dir
    return "\n".join(section(10.0, 2.0, workers))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--minutes", type=float, default=10.0, help="wind-only flight per cell (default 10)")
    ap.add_argument("--push-minutes", type=float, default=2.0, help="flight with pushes per cell (default 2)")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    for line in section(a.minutes, a.push_minutes, a.workers):
        print(line)


if __name__ == "__main__":
    main()
