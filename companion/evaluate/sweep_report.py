"""The impact sweep's section of docs/SUPERVISION.md (``companion report supervision --only sweep``)."""

from __future__ import annotations

import csv
import datetime as _dt
import math
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.supervision.friction_normal import MU_MAX_DEFAULT, NORMAL_NOISE_FLOOR_DEG
from companion.evaluate.sweep_impacts import (
    ANGLES_DEG,
    FRICTIONS,
    IMUS,
    NORMAL_SPEEDS_M_S,
    SURFACES,
    ImpactScore,
    MapScore,
    airframes,
    job,
    jobs,
    summarise,
)

SWEEP_SEEDS = 2  # runs per cell (the normal speeds alternate)
POINT_BAR_M = 0.02
COVERAGE_BAR = 0.95
NORMAL_AIM_DEG = 3.0


def _f(x: float, scale: float = 1.0, nd: int = 1) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x * scale:.{nd}f}"


def _table(rows: list[dict[str, Any]], keys: tuple[str, ...]) -> list[str]:
    head = " | ".join(keys)
    L = [f"| {head} | impacts | own event | median normal error ° | p95 ° | median stated ° | coverage | "
         "median point error cm | p95 cm | several points | median vs centre of pressure cm | p95 cm |",
         "|" + "---|" * (len(keys) + 11)]
    for r in rows:
        L.append("| " + " | ".join(str(r[k]) for k in keys) + f" | {r['impacts']} | "
                 f"{100 * r['detected'] / r['impacts']:.0f} % | {_f(r['median_normal_error_deg'])} | "
                 f"{_f(r['p95_normal_error_deg'])} | {_f(r['median_uncertainty_deg'])} | "
                 f"{_f(r['coverage'], 100, 0)} % | {_f(r['median_point_error_m'], 100, 2)} | "
                 f"{_f(r['p95_point_error_m'], 100, 2)} | {r['multi_point']} | "
                 f"{_f(r['median_cop_error_m'], 100, 2)} | {_f(r['p95_cop_error_m'], 100, 2)} |")
    return L


def build_sweep_section(out_dir: Path, workers: int) -> str:
    frames = airframes()
    js = jobs(SWEEP_SEEDS, frames)
    started = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as ex:
        runs = list(ex.map(job, js, chunksize=4))
    scores: list[ImpactScore] = [s for run, _ in runs for s in run]
    maps: list[MapScore] = [m for _, m in runs if m is not None]
    wall_s = time.perf_counter() - t0
    load_after = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    cell_keys = ("imu", "airframe", "surface", "angle_deg", "friction")
    cells = summarise(scores, cell_keys)
    with (fig_dir / "impact_sweep_cells.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(cells[0].keys()))
        w.writeheader()
        w.writerows(cells)
    det = [s for s in scores if s.detected]
    L = ["## Impact sweep: oblique, frictional, every airframe (beside Fig. 7)", "",
         f"Produced by `companion report supervision --out docs --only sweep --workers {workers}` on {started} "
         f"({platform.machine()}, Python {platform.python_version()}, {os.cpu_count()} cores shared; 1-minute load "
         f"{load_before:.1f} before, {load_after:.1f} after).", "",
         f"{len(js)} runs ({SWEEP_SEEDS} per cell), {len(scores)} truth impacts ≥ 0.3 m/s; "
         f"{wall_s:.0f} s on {workers} workers. Each run: the vehicle at speed flies into one surface "
         f"whose normal is 0–60° off its flight (normal approach {' or '.join(f'{v:g}' for v in NORMAL_SPEEDS_M_S)} "
         "m/s), Coulomb friction 0–0.6 (polycarbonate's stiffness), and flies on 0.6 s (the autopilot keeps "
         "pushing: rebounds and cartwheels onto other arms are scored too). Surfaces: `wall` (vertical plane, "
         "sideways slip), `ceiling` (plane above, flown into upwards and forwards), `box` (side of a 2 m box). "
         f"Airframes: {', '.join(frames)}. IMUs: " + ", ".join(f"{i} at {r:g} Hz" for i, r in IMUS) + ". "
         "Builder: `companion/evaluate/sweep_impacts.py`; every cell in `figures/impact_sweep_cells.csv`.", "",
         "Truth: every contact episode with the surface at ≥ 0.3 m/s (`sim/truth.py`: first point, normal, "
         "time). *Own event*: matched one to one, in time order, to a collision event from one IMU period "
         "before to five periods + 10 ms after it. *Normal error*: the reported `plane_normal_ned` against the "
         "true normal. *Coverage*: share of the matched impacts whose `normal_uncertainty_deg` is at least "
         "that error. *Point error*: |`contact_point_b` − the truth's first point| (body axes). *Several "
         "points*: impacts where the truth's centre of pressure (its contact wrench over the two IMU samples "
         "the isolation sums — the one holding the onset and the next — met with the surface) lies ≥ 1 cm "
         "from its first point — several points touched "
         "at once (a level vehicle's flat top on a ceiling), where a single wrench locates only their centre "
         "of pressure and which point the truth names first is arbitrary; *vs centre of pressure*: "
         "|`contact_point_b` − that centre|. "
         f"Supervisor defaults: friction_max = {MU_MAX_DEFAULT} (the cone atan 0.6 = 31°), noise floor "
         f"{NORMAL_NOISE_FLOOR_DEG}°.", ""]
    for imu, _ in IMUS:
        d_i = [s for s in scores if s.imu == imu]
        m_i = [s for s in d_i if s.detected]
        if not d_i:
            continue
        L.append(f"- **{imu}**: own event {len(m_i)}/{len(d_i)} ({100 * len(m_i) / len(d_i):.1f} %, bar 100 %); "
                 f"coverage {100 * np.mean([s.covered for s in m_i]):.1f} % (bar {100 * COVERAGE_BAR:.0f} %); "
                 f"median normal error {np.median([s.normal_error_deg for s in m_i]):.2f}° "
                 f"(aim {NORMAL_AIM_DEG:g}° per cell; cells at or below it: "
                 f"{sum(1 for c in cells if c['imu'] == imu and c['median_normal_error_deg'] <= NORMAL_AIM_DEG)}"
                 f"/{sum(1 for c in cells if c['imu'] == imu)}); contact point within "
                 f"{100 * POINT_BAR_M:.0f} cm of the first point: "
                 f"{100 * np.mean([s.point_error_m <= POINT_BAR_M for s in m_i]):.1f} %, of the centre of pressure: "
                 f"{100 * np.mean([s.cop_error_m <= POINT_BAR_M for s in m_i]):.1f} % "
                 f"({sum(s.multi_point for s in m_i)} impacts on several points); "
                 f"median stated uncertainty {np.median([s.uncertainty_deg for s in m_i]):.1f}°.")
    L += ["", "By airframe and surface (all angles and frictions):", ""]
    L += _table(summarise(scores, ("imu", "airframe", "surface")), ("imu", "airframe", "surface"))
    L += ["", "By angle and friction (all airframes and surfaces):", ""]
    L += _table(summarise(scores, ("imu", "angle_deg", "friction")), ("imu", "angle_deg", "friction"))
    L += ["", "The contact map after each run (its most-touched surface; touches in NED from the autopilot's "
          "position): the normal from the touch points where they span a plane (`points`), perpendicular to "
          "the line of two or more (`line`), else the mean of the collisions' normals (`impulse`).", "",
          "| imu | friction | normal source | runs | median hits | median map normal error ° | "
          "median impulse-mean error ° |", "|---|---|---|---|---|---|---|"]
    for imu, _ in IMUS:
        for mu in FRICTIONS:
            for src in ("points", "line", "impulse"):
                ms = [m for m in maps if m.imu == imu and m.friction == mu and m.normal_source == src]
                if ms:
                    L.append(f"| {imu} | {mu:g} | {src} | {len(ms)} | {np.median([m.hits for m in ms]):.0f} | "
                             f"{np.median([m.normal_error_deg for m in ms]):.1f} | "
                             f"{np.median([m.impulse_normal_error_deg for m in ms]):.1f} |")
    first = [s for s in det if s.first]
    later = [s for s in det if not s.first]
    L += ["", f"First impacts of a run: {len(first)} matched of {sum(1 for s in scores if s.first)}; later ones "
          f"(rebounds, cartwheels): {len(later)} of {sum(1 for s in scores if not s.first)}.", "",
          "Reading: with friction the impulse leaves the normal by up to atan(μ); the stated uncertainty is "
          "the friction cone narrowed where the contact point's approach and rebound exclude part of it, "
          "measured from the reported normal (docs/THEORY.md, \"Frictional impacts\"). The reported normal "
          "is the contact point's departure direction `v_c + K J` where that is admissible (a sticking "
          "contact leaves along the normal), else the impulse direction (sliding, frictionless). What "
          "remains: sliding impacts (40–60° at μ 0.3, 60° at μ 0.6) keep the full friction angle, since "
          "one impact cannot tell μ; a sticking contact leaves with a little tangential speed the other way "
          "(the bumper's tangential compliance), 1–5° of error; later impacts read a less certain pre-impact "
          "velocity (the 50 Hz local position while the vehicle accelerates between knocks). The heavy quad's "
          "flat top on a ceiling rattles: its rim points knock in turn 1–3 ms apart, so the two IMU samples "
          "the isolation sums hold several knocks, and one late in them is wholly in the accelerometer's "
          "velocity increment but only partly in the gyro's interval mean (the rest falls in the next "
          "sample): force and torque disagree and the centre of pressure comes out centimetres off; "
          "which rim point the truth names first is then arbitrary. Repeated touches of one "
          "surface give its plane geometrically, whatever the friction (`ContactMap`, the plane through the "
          "touch points).", "",
          f"Reproduce: `.venv/bin/companion report supervision --out docs --only sweep --workers {workers}` "
          f"({', '.join(str(x) for x in SURFACES)}; angles {', '.join(f'{a:g}' for a in ANGLES_DEG)}°; "
          f"friction {', '.join(f'{m:g}' for m in FRICTIONS)}).", ""]
    return "\n".join(L)
