"""``companion report supervision``: docs/SUPERVISION.md and its figures, from scratch."""

from __future__ import annotations

import datetime as _dt
import math
import platform
import re
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from companion.evaluate.fig7 import CONFIGS, SPEEDS_M_S, Fig7Run, run_one, summarise
from companion.evaluate.run import evaluate
from companion.evaluate.scenarios import long_flight
from sim.scenario import load_scenario

MATERIALS = ("steel", "polycarbonate", "wood", "foam", "human")
TRUE_CLASS = {"steel": "rigid", "polycarbonate": "rigid", "wood": "rigid", "foam": "compliant", "human": "soft"}
CLASSES = ("rigid", "compliant", "soft", "unknown")
IMUS = (("ideal", 1000.0), ("icm42688", 250.0))

# A section builder writes its figures under ``out_dir/figures`` and returns its markdown (a "## ..."
# heading first). Each is run by ``companion report supervision`` after the Fig. 7 part, in this order,
# and alone by ``--only NAME``; its text sits between markers in docs/SUPERVISION.md so that a run of
# one section replaces only that section. Register one with a line ``("name", builder),`` here.
SectionBuilder = Callable[[Path, int], str]


def _sweep_section(out_dir: Path, workers: int) -> str:
    from companion.evaluate.sweep_report import build_sweep_section

    return build_sweep_section(out_dir, workers)


def _thrust_section(out_dir: Path, workers: int) -> str:
    from companion.evaluate.thrust_model_report import build_thrust_section

    return build_thrust_section(out_dir, workers)


def _wind_section(out_dir: Path, workers: int) -> str:
    from companion.evaluate.wind_touch import build_wind_section

    return build_wind_section(out_dir, workers)


SECTIONS: list[tuple[str, SectionBuilder]] = [
    ("sweep", _sweep_section),
    ("thrust", _thrust_section),
    ("wind", _wind_section),
]
CORE_SECTION = "fig7"  # the Fig. 7 / scenarios / classification part built by this module itself


def _fig7_job(args: tuple[str, float, int, str, float]) -> Fig7Run:
    return run_one(*args)


def _class_job(args: tuple[str, float, int, str, float]) -> tuple[str, str, float, str]:
    material, speed, seed, imu, rate = args
    r = run_one("straight", speed, seed, imu, rate, material, None)
    return imu, material, speed, r.surface_class


def _scenario_job(args: tuple[str, Any]) -> tuple[str, dict[str, Any]]:
    name, kw = args
    control = None
    if name == "long-flight":
        sc = long_flight(**kw)
    elif name.endswith("+stop"):
        from companion.core.control.controller import ControllerParams, ReactionKind

        sc = load_scenario(name.removesuffix("+stop"))
        control = ControllerParams(reaction=ReactionKind.STOP)
    else:
        sc = load_scenario(name)
    _, m = evaluate(sc, control=control)
    return name, m


def section_names() -> list[str]:
    return [CORE_SECTION, *(name for name, _ in SECTIONS)]


def _marked(name: str, text: str) -> str:
    return f"<!-- section:{name} -->\n{text.rstrip()}\n<!-- /section:{name} -->"


_SECTION_RE = re.compile(r"<!-- section:(?P<name>[\w.-]+) -->\n.*?\n<!-- /section:(?P=name) -->", re.S)


def merge_sections(old: str, new: dict[str, str]) -> str:
    """``old`` (a SUPERVISION.md) with the marked sections in ``new`` replaced, or appended in
    :func:`section_names` order when absent; every other section of ``old`` is kept as it is."""
    seen: set[str] = set()

    def sub(m: re.Match[str]) -> str:
        name = m.group("name")
        if name in new:
            seen.add(name)
            return _marked(name, new[name])
        return m.group(0)

    out = _SECTION_RE.sub(sub, old) if old else ""
    order = section_names()
    for name in sorted((n for n in new if n not in seen), key=lambda n: order.index(n) if n in order else len(order)):
        out = (out.rstrip() + "\n\n" if out.strip() else "") + _marked(name, new[name])
    return out.rstrip() + "\n"


def build(out_dir: Path, seeds: int = 10, workers: int = 2, only: list[str] | None = None) -> Path:
    """docs/SUPERVISION.md: every section, or only the sections named in ``only`` (the others kept)."""
    names = section_names()
    wanted = names if not only else list(only)
    unknown = [n for n in wanted if n not in names]
    if unknown:
        raise ValueError(f"report supervision: unknown section(s) {unknown}; known: {names}")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "figures").mkdir(exist_ok=True)
    new: dict[str, str] = {}
    if CORE_SECTION in wanted:
        new[CORE_SECTION] = _build_core(out_dir, seeds, workers)
    for name, builder in SECTIONS:
        if name in wanted:
            new[name] = builder(out_dir, workers)
    path = out_dir / "SUPERVISION.md"
    old = path.read_text() if path.exists() else ""
    if old.strip() and not _SECTION_RE.search(old):
        old = _marked(CORE_SECTION, old)  # a page from before the sections: all of it was the core's
    path.write_text(merge_sections(old, new))
    return path


def _build_core(out_dir: Path, seeds: int, workers: int) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    jobs = [(c, v, s, imu, rate) for imu, rate in IMUS for c in CONFIGS for v in SPEEDS_M_S for s in range(seeds)]
    cjobs = [(m, v, s, imu, rate) for imu, rate in IMUS for m in MATERIALS for v in (0.5, 1.0, 1.5, 2.0)
             for s in range(3)]
    sjobs: list[tuple[str, Any]] = [("wall", None), ("wall-noisy", None), ("wall-foam", None), ("wall+stop", None),
                                    ("wall-noisy+stop", None), ("wall-foam+stop", None), ("push", None),
                                    ("takeoff-land", None), ("wind", None),
                                    ("long-flight", {"seed": 7, "cycles": 20})]
    with ProcessPoolExecutor(max_workers=workers) as ex:
        fut_s = [ex.submit(_scenario_job, j) for j in sjobs]
        runs = list(ex.map(_fig7_job, jobs, chunksize=8))
        classes = list(ex.map(_class_job, cjobs, chunksize=4))
        scen = dict(f.result() for f in fut_s)
    rows = summarise(runs)

    # ---- Fig. 7 plot
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for col, (imu, _) in enumerate(IMUS):
        for cfg in CONFIGS:
            rs = [r for r in rows if r["imu"] == imu and r["config"] == cfg]
            v = [r["speed_m_s"] for r in rs]
            axes[0, col].errorbar(v, [100 * r["distance_mean_m"] for r in rs],
                                  yerr=[100 * r["distance_std_m"] for r in rs], marker="o", capsize=3, label=cfg)
            axes[1, col].errorbar(v, [r["angle_mean_deg"] for r in rs], yerr=[r["angle_std_deg"] for r in rs],
                                  marker="o", capsize=3, label=cfg)
        axes[0, col].set_title(f"{imu} IMU")
        axes[0, col].set_ylabel("|plane distance error| (cm)")
        axes[1, col].set_ylabel("normal angle error (deg)")
        axes[1, col].set_xlabel("collision speed (m/s)")
        axes[0, col].legend(fontsize=8)
        for a in axes[:, col]:
            a.grid(alpha=0.3)
    fig.suptitle(f"Collision isolation against a plane (paper Fig. 7), mean ± std over {seeds} seeds")
    fig.tight_layout()
    fig.savefig(fig_dir / "fig7_isolation.png", dpi=110)
    plt.close(fig)

    # ---- confusion matrices
    conf: dict[str, dict[str, dict[str, int]]] = {}
    for imu, mat, _v, got in classes:
        conf.setdefault(imu, {}).setdefault(mat, {c: 0 for c in CLASSES})[got] += 1

    return "\n".join(_markdown(rows, runs, conf, scen, seeds)) + "\n"


def _fmt(x: float, scale: float = 1.0, nd: int = 3) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x * scale:.{nd}f}"


def _markdown(rows: list[dict[str, Any]], runs: list[Fig7Run], conf: dict, scen: dict[str, dict], seeds: int
              ) -> list[str]:
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    L = ["# Collision supervision: results", "",
         f"Produced by `companion report supervision --out docs` on {now} ({platform.machine()}, "
         f"Python {platform.python_version()}). Every number below comes from that run; the simulator's "
         "truth is the reference. Design: docs/EVENTS.md and `companion/core/supervision/`.", "",
         "Defaults: detection (18) on the per-sample external force band-passed between "
         "K_det = 100 rad/s and K_base = 20 rad/s, f_c = 0.6 N per axis; isolation (19) on the collision "
         "impulse (force and torque summed identically over the impact's samples, baseline removed).", "",
         "## Paper Fig. 7: isolation against a plane", "",
         "A vehicle already at speed flies along +x into a frictionless polycarbonate plane (the paper's "
         "simulation: a single frictionless contact). Configurations: `straight` (normal −x), "
         "`45deg-horizontal` (plane turned 45° about z), `45deg-vertical` (plane tilted 45°, facing up and back). "
         f"{seeds} seeds per cell (random lateral and height offsets, IMU noise). "
         "Distance error d = nᵀ(r_p − o), angle error arccos(nᵀn_p) against the true plane.", "",
         "![Fig. 7](figures/fig7_isolation.png)", "",
         "| IMU | configuration | speed m/s | detected | angle mean ° | angle std ° | "
         "\\|d\\| mean cm | \\|d\\| std cm |",
         "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['imu']} | {r['config']} | {r['speed_m_s']} | {r['detected']}/{r['runs']} | "
                 f"{_fmt(r['angle_mean_deg'], 1, 4)} | {_fmt(r['angle_std_deg'], 1, 4)} | "
                 f"{_fmt(r['distance_mean_m'], 100, 2)} | {_fmt(r['distance_std_m'], 100, 2)} |")
    L += ["", "Summary against the acceptance bars:", ""]
    for imu, amax, dmax in (("ideal", 0.05, 0.01), ("icm42688", 3.0, 0.03)):
        rs = [r for r in runs if r.imu == imu and r.detected]
        ang = np.array([r.normal_error_deg for r in rs])
        st = np.array([abs(r.distance_error_m) for r in rs if r.config == "straight"])
        det = sum(1 for r in runs if r.imu == imu and r.detected)
        tot = sum(1 for r in runs if r.imu == imu)
        L.append(f"- {imu}: detected {det}/{tot}; normal angle error mean {ang.mean():.4f}° (max {ang.max():.4f}°, "
                 f"bar {amax}°); straight-impact |d| mean {100 * st.mean():.2f} cm (max {100 * st.max():.2f} cm, "
                 f"bar {100 * dmax:.0f} cm).")
    L += ["", "The paper's approximate hull put the 45° cases' contact 5 cm off; here the contacts hit the "
          "arm tips, which are vertices of the 8-faced hull, so all three configurations are exact up to "
          "noise. Contacts on the landing feet (inside the hull) are located with the systematic error the "
          "paper describes.", ""]

    L += ["## Detection on the shipped scenarios (`companion evaluate`)", "",
          "Truth impacts are the contact episodes with an obstacle at ≥ 0.3 m/s; chatter closer than the "
          "detector's re-arm time (0.1 s) is one impact.", "",
          "| scenario | companion | truth impacts | detected | extra | during a contact | first delay (IMU periods) "
          "| first normal error ° | first \\|d\\| cm | class |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name in ("wall", "wall-noisy", "wall-foam", "wall+stop", "wall-noisy+stop", "wall-foam+stop"):
        c = scen[name]["collisions"]
        f = c["matches"][0] if c["matches"] else {}
        who = "stop reflex" if name.endswith("+stop") else "monitoring only"
        L.append(f"| {name.removesuffix('+stop')} | {who} | {c['truth_impacts']} | {c['detected']} | {c['extra']} | "
                 f"{c['during_contact']} | "
                 f"{_fmt(f.get('delay_imu_periods', math.nan), 1, 2)} | "
                 f"{_fmt(f.get('normal_error_deg', math.nan), 1, 2)} | "
                 f"{_fmt(abs(f.get('plane_distance_error_m', math.nan)), 100, 2)} | {f.get('surface_class', '–')} |")
    L += ["", "\"During a contact\": collision events not matched to a truth impact (the truth merges knocks "
          "closer than the re-arm time into one impact) but inside a truth contact episode with the wall — real "
          "knocks, not false alarms. Monitoring only, the autopilot keeps pushing and the vehicle tumbles along "
          "the wall, bouncing on its arm tips every 20–30 ms: every knock is its own collision event (every "
          "impact its own event; the impact sweep below scores them one by one against the truth's contact "
          "episodes). With a reflex (the product's normal operation) there is no tumble: one event per impact.",
          "",
          "With friction (μ 0.35 on polycarbonate) the collision force is not normal to the wall; the "
          "normal error then reflects the friction cone, not the estimator. The autopilot alone keeps "
          "pushing into the wall and eventually tips over (the paper: \"without a reaction the vehicle "
          "becomes unstable\"); reflexes are the next issue.", ""]
    p = scen["push"]
    L += ["## Contacts, take-off, landing, false alarms", "",
          f"- `push` (1 N for 2 s on the rear arm tip, 0.2 s ramps): {p['events'].get('collision', 0)} collisions; "
          f"contact from {p['contacts']['contact_starts']} to {p['contacts']['contact_ends']} s.",
          ]
    for name in ("takeoff-land", "long-flight"):
        g = scen[name]["ground"]
        L.append(f"- `{name}`: take-offs {g['takeoff_events']}/{g['truth_takeoffs']} (max error "
                 f"{1000 * g['takeoff_max_error_s']:.0f} ms), landings {g['landing_events']}/{g['truth_landings']} "
                 f"(max error {1000 * g['landing_max_error_s']:.0f} ms), consistent {sum(g['landings_consistent'])}"
                 f"/{len(g['landings_consistent'])}; collisions {scen[name]['events'].get('collision', 0)}.")
    lf = scen["long-flight"]
    L += [f"- False alarms: `long-flight` is {lf['sim_time_s']:.0f} s of flight (20 take-off/manoeuvre/landing "
          "cycles, 3 m/s wind with σ 1 m/s Dryden gusts, ICM-42688 at 250 Hz): "
          f"{lf['events'].get('collision', 0)} collision events, {lf['collisions']['truth_impacts']} in the truth; "
          f"`wind` (30 s hover in gusts): {scen['wind']['events'].get('collision', 0)} collision events.",
          "- The autopilot's own land detector (PX4-like) needs ~1 s; the supervisor confirms a landing "
          "100 ms after touchdown and a take-off 50 ms after lift-off.", ""]

    L += ["## Surface classification", "",
          "Straight impacts at 0.5, 1.0, 1.5 and 2.0 m/s, 3 seeds each, with the material's friction.", ""]
    for imu, _ in IMUS:
        L += [f"**{imu} IMU** (rows: truth, columns: classified)", "",
              "| material (class) | " + " | ".join(CLASSES) + " |", "|---|" + "---|" * len(CLASSES)]
        for mat in MATERIALS:
            cnt = conf[imu][mat]
            L.append(f"| {mat} ({TRUE_CLASS[mat]}) | " + " | ".join(str(cnt[c]) for c in CLASSES) + " |")
        ok = sum(conf[imu][m][TRUE_CLASS[m]] for m in MATERIALS)
        tot = sum(sum(conf[imu][m].values()) for m in MATERIALS)
        L += ["", f"Accuracy {ok}/{tot}.", ""]
    L += ["Method: docs in `companion/core/supervision/classify.py` — the pulse's duration gives a "
          "Hunt–Crossley stiffness (≥ 3e7 N/m^1.5 rigid) when the IMU resolves 1 ms pulses; at lower rates the "
          "restitution (impulse over effective mass × approach speed) gives the Hunt–Crossley damping "
          "(α < 0.5 s/m rigid); pulses longer than 15 ms are soft. Oblique impacts with friction bias the "
          "restitution (the impulse is not normal), so classification is reported for straight impacts.", "",
          "Reproduce: `.venv/bin/companion report supervision --out docs` (about 3 minutes on 2 cores)."]
    return L
