"""Simulator benchmark: real-time factor of ``sim/`` against RotorPy, and cost per physics step.

Everything is measured in one run on one machine, so compare the ratios, not the absolute figures (the
machines are shared and noisy). Three parts:

1. Our real-time factor (simulated s per wall s) on a 60 s hover-and-collision scenario at 1 kHz physics
   (hover, fly at 1 m/s into a polycarbonate plane, the default autopilot keeps pushing, ICM-42688 IMU at
   1 kHz and, separately, at 250 Hz), and on the shipped ``hover`` and ``wall`` scenarios, through
   ``sim.runner.run_headless`` (the numba kernel is compiled before the timing starts). With
   ``--old-tree DIR`` (e.g. ``git archive REV sim companion configs bench | tar -x -C DIR``) the same
   scenarios also run on that tree, each run of either tree in its own child process, interleaved, and
   the ratio of real-time factors is reported.
2. RotorPy (PyPI ``rotorpy``, the ``bench`` extra) hovering its Hummingbird at 1 m with its SE3 controller
   at 1 kHz: wall time of ``rotorpy.simulate.simulate`` only (objects built and one short warm-up run
   before the timing). RotorPy is slow, so by default it flies a shorter span; a real-time factor does not
   depend on the span, and the 60 s wall time is extrapolated linearly (reported as such).
3. Our cost per physics step (microseconds) in calls of free flight and calls with contact, with the
   sub-steps counted, split into the compiled kernel and the Python around it.

4. With ``--startup``: the start-up of ``companion sim --scenario hover`` (interpreter, imports, numba's
   initialisation and cache loads, scenario and simulator set-up), measured as the difference between two
   run lengths: start-up = T(d1) - d1 (T(d2) - T(d1)) / (d2 - d1), from the fastest of N runs of each
   (wall and CPU time of the child), and the largest imports by ``python -X importtime``.

Repetitions are interleaved (ours, RotorPy, ours, ...) so that a slow patch of the machine hits both.
A machine reference that needs only scipy (one ``solve_ivp`` RK45 1 ms step of a rigid-body ODE) is
measured in the same run too, so a run without RotorPy still has a baseline.

Usage (from the repository root)::

    .venv/bin/python bench/bench_sim.py [--repeats 3] [--rotorpy-span 5] [--json out.json] [--profile]
        [--old-tree DIR] [--startup [--startup-runs 5]]
"""

from __future__ import annotations

import argparse
import cProfile
import importlib.metadata
import io
import json
import math
import os
import platform
import pstats
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from sim.kernel import integrator
from sim.runner import run_headless
from sim.scenario import Scenario, load_scenario, parse_scenario
from sim.simulator import Simulator

PHYSICS_RATE_HZ = 1000.0
WALL_X_M = 1.0  # the plane x = 1 m (NED), outward normal -x; the paper quad's arm tip is 0.27 m from the CoM
START_X_M = -1.0
ALTITUDE_M = 1.0
ROTORPY_WARMUP_S = 0.05  # first calls pay scipy's and RotorPy's lazy set-up; not part of the loop's cost


# --------------------------------------------------------------------------------------------- scenarios
def collision_data(duration_s: float, hover_s: float, imu_rate_hz: float = 250.0) -> dict[str, Any]:
    """Hover ``hover_s``, then fly +x at 1 m/s into a polycarbonate plane; the last waypoint lies behind it."""
    z = -ALTITUDE_M
    t1 = hover_s
    data = {
        "name": "bench-hover-collision",
        "description": f"Hover {hover_s:g} s, fly +x at 1 m/s into a polycarbonate plane at x = {WALL_X_M:g} m; "
                       "the waypoint lies behind the plane, so the default autopilot keeps pushing.",
        "vehicle": "paper-quad",
        "duration_s": duration_s,
        "seed": 1,
        "initial": {"state": "hover", "pos_ned_m": [START_X_M, 0.0, z]},
        "reference": {"waypoints": [
            {"t_s": 0.0, "pos_ned_m": [START_X_M, 0.0, z]},
            {"t_s": t1, "pos_ned_m": [START_X_M, 0.0, z]},
            {"t_s": t1 + 1.0, "pos_ned_m": [START_X_M + 0.5, 0.0, z], "vel_ned_m_s": [1.0, 0.0, 0.0]},
            {"t_s": t1 + 3.5, "pos_ned_m": [WALL_X_M + 1.0, 0.0, z], "vel_ned_m_s": [1.0, 0.0, 0.0]},
            {"t_s": t1 + 4.0, "pos_ned_m": [WALL_X_M + 1.25, 0.0, z], "vel_ned_m_s": [0.0, 0.0, 0.0]},
        ]},
        "obstacles": [{"name": "wall", "type": "plane", "point_ned_m": [WALL_X_M, 0.0, 0.0],
                       "normal_ned": [-1.0, 0.0, 0.0], "material": "polycarbonate"}],
        "imu": {"profile": "icm42688", "rate_hz": imu_rate_hz},
        "physics": {"rate_hz": PHYSICS_RATE_HZ},
    }
    return data


def collision_scenario(duration_s: float, hover_s: float, imu_rate_hz: float = 250.0) -> Scenario:
    return parse_scenario(collision_data(duration_s, hover_s, imu_rate_hz), source="bench_sim.collision_scenario")


# a run in a child process on a given tree: the scenario as data (or a shipped name), its headless run's summary
_CHILD = """
import json, sys
spec = json.loads(sys.argv[1])
from sim.runner import run_headless
from sim.scenario import load_scenario, parse_scenario
sc = parse_scenario(spec["data"], source="bench") if "data" in spec else load_scenario(spec["name"])
_, s = run_headless(sc)
print(json.dumps({"rtf": s.real_time_factor, "wall_s": s.wall_time_s, "sim_time_s": s.sim_time_s,
                  "steps": s.steps, "max_substeps": s.max_substeps, "contact_episodes": len(s.episodes)}))
"""


def run_in_child(tree: Path, spec: dict[str, Any]) -> dict[str, Any]:
    """One headless run of ``spec`` on the checkout at ``tree``, in a fresh interpreter."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(spec)], capture_output=True, text=True,
                         check=True, cwd=tree, env=env, timeout=3600)
    return json.loads(out.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------------------ stats
def spread(xs: Sequence[float]) -> dict[str, float]:
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs)}


def percentile(xs: np.ndarray, q: float) -> float:
    return float(np.percentile(xs, q)) if xs.size else math.nan


# ------------------------------------------------------------------------------------------ part 1: ours
def run_ours(scenario: Scenario) -> dict[str, Any]:
    _, s = run_headless(scenario)
    return {"rtf": s.real_time_factor, "wall_s": s.wall_time_s, "sim_time_s": s.sim_time_s, "steps": s.steps,
            "max_substeps": s.max_substeps, "contact_episodes": len(s.episodes)}


# --------------------------------------------------------------------------------------- part 2: RotorPy
class RotorPyHover:
    """RotorPy's Hummingbird hovering at 1 m (z up) with SE3Control, wired as ``Environment.run`` does."""

    def __init__(self) -> None:
        # imported here: rotorpy is only in the bench extra, and its import time is not part of the loop
        from rotorpy.controllers.quadrotor_control import SE3Control
        from rotorpy.environments import Environment
        from rotorpy.simulate import simulate
        from rotorpy.trajectories.hover_traj import HoverTraj
        from rotorpy.vehicles.hummingbird_params import quad_params
        from rotorpy.vehicles.multirotor import Multirotor

        self._simulate = simulate
        self._Environment = Environment
        self._SE3Control = SE3Control
        self._HoverTraj = HoverTraj
        self._Multirotor = Multirotor
        self.params = quad_params
        # start trimmed (rotor speeds at hover), as our hover scenario does
        w_hover_rad_s = math.sqrt(quad_params["mass"] * 9.81 / (quad_params["num_rotors"] * quad_params["k_eta"]))
        self.x0 = {"x": np.array([0.0, 0.0, ALTITUDE_M]), "v": np.zeros(3), "q": np.array([0.0, 0.0, 0.0, 1.0]),
                   "w": np.zeros(3), "wind": np.zeros(3),
                   "rotor_speeds": np.full(quad_params["num_rotors"], w_hover_rad_s)}

    def run(self, span_s: float, seed: int = 0) -> dict[str, Any]:
        # RotorPy's IMU and mocap noise draw from numpy's global RNG; seed it so runs are comparable
        np.random.seed(seed)  # noqa: NPY002
        env = self._Environment(vehicle=self._Multirotor(self.params, initial_state=self.x0),
                                controller=self._SE3Control(self.params),
                                trajectory=self._HoverTraj(x0=np.array([0.0, 0.0, ALTITUDE_M])),
                                sim_rate=PHYSICS_RATE_HZ)
        t_step = 1.0 / PHYSICS_RATE_HZ
        t0 = time.perf_counter()
        out = self._simulate(env.world, env.vehicle.initial_state, env.vehicle, env.controller, env.trajectory,
                             env.wind_profile, env.imu, env.mocap, env.estimator, span_s, t_step, env.safety_margin,
                             False, terminate=False)
        wall = time.perf_counter() - t0
        t_arr, state, exit_status = out[0], out[1], out[8]
        sim_time = float(t_arr[-1])
        return {"rtf": sim_time / wall, "wall_s": wall, "sim_time_s": sim_time, "steps": len(t_arr) - 1,
                "exit": exit_status.name, "final_pos_m": [float(x) for x in state["x"][-1]]}


def rotorpy_or_reason() -> tuple[RotorPyHover | None, str]:
    try:
        rp = RotorPyHover()
    except ImportError as e:
        return None, f"rotorpy is not importable ({e}); install the bench extra: pip install -e '.[bench]'"
    try:
        version = importlib.metadata.version("rotorpy")
    except importlib.metadata.PackageNotFoundError:
        version = "?"
    return rp, version


# -------------------------------------------------------------------------------- baseline without RotorPy
def _rigid_body_rhs(params: tuple[float, np.ndarray, np.ndarray, np.ndarray]) -> Callable[..., np.ndarray]:
    """A 17-state quadrotor ODE (pos, vel, quat, rates, rotor speeds) in numpy: the per-call cost that a
    ``solve_ivp`` simulator pays (numpy on 3-vectors)."""
    mass, inertia, inertia_inv, w_cmd = params
    kf, km, arm, tau = 8.5e-6, 1.4e-7, 0.2, 0.03

    def f(_t: float, s: np.ndarray) -> np.ndarray:
        v, q, w, rot = s[3:6], s[6:10], s[10:13], s[13:17]
        qw, qx, qy, qz = q
        thrust = kf * rot**2
        R_z = np.array([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)])
        acc = np.array([0.0, 0.0, 9.81]) - R_z * thrust.sum() / mass - 0.1 * v
        m_b = np.array([arm * (thrust[1] - thrust[3]), arm * (thrust[2] - thrust[0]),
                        km * (rot[0] ** 2 - rot[1] ** 2 + rot[2] ** 2 - rot[3] ** 2)])
        wdot = inertia_inv @ (m_b - np.cross(w, inertia @ w))
        qdot = 0.5 * np.array([-qx * w[0] - qy * w[1] - qz * w[2], qw * w[0] + qy * w[2] - qz * w[1],
                               qw * w[1] + qz * w[0] - qx * w[2], qw * w[2] + qx * w[1] - qy * w[0]])
        return np.concatenate([v, acc, qdot, wdot, (w_cmd - rot) / tau])

    return f


def machine_reference_us(n: int = 300) -> float:
    """Median wall time of one ``scipy.integrate.solve_ivp`` RK45 step over 1 ms of a quadrotor ODE."""
    from scipy.integrate import solve_ivp

    inertia = np.diag([0.015, 0.015, 0.03])
    w_hover = math.sqrt(1.0 * 9.81 / (4 * 8.5e-6))
    f = _rigid_body_rhs((1.0, inertia, np.linalg.inv(inertia), np.full(4, w_hover)))
    s = np.zeros(17)
    s[6] = 1.0
    s[13:] = w_hover
    dt = 1.0 / PHYSICS_RATE_HZ
    times = []
    for i in range(n + 10):
        t0 = time.perf_counter_ns()
        sol = solve_ivp(f, (0.0, dt), s, method="RK45")
        t1 = time.perf_counter_ns()
        s = sol.y[:, -1]
        if i >= 10:  # the first calls warm scipy's caches
            times.append((t1 - t0) / 1e3)
    return statistics.median(times)


# ------------------------------------------------------------------------------ part 3: cost per step
def step_costs(scenario: Scenario) -> dict[str, Any]:
    """Time every ``Simulator.advance`` call and the compiled kernel inside it; report per physics step,
    classified by contact and sub-steps (headless, a call runs on through IMU samples and position-loop
    ticks until Python has something to do: a contact episode that ends, a wind update with gusts, at most
    ``simulator.MAX_CALL_STEPS`` steps), and fit the kernel's time to calls, steps and sub-steps."""
    sim = Simulator(scenario)
    sim.step()  # compile / load the kernel
    n_total = round((scenario.duration_s - sim.dt_s) / sim.dt_s)
    # steps, call ns, kernel ns, sub-steps, steps in contact
    rec: list[tuple[int, float, float, int, int]] = []
    last = [0, 0]
    real_run = integrator.run

    def timed(*args: Any) -> tuple[int, int, int, int]:
        t0 = time.perf_counter_ns()
        r = real_run(*args)
        last[0] = time.perf_counter_ns() - t0
        last[1] = r[3]
        return r

    # the Simulator looks the kernel's entry point up on the module at every call; swap it for a timer
    integrator.run = timed
    try:
        done = 0
        truth = sim.truth
        assert truth is not None
        while done < n_total:
            row0 = truth.n
            t0 = time.perf_counter_ns()
            k = sim.advance(n_total - done)
            dt_ns = time.perf_counter_ns() - t0
            f = truth.data[row0 : row0 + k, 14:17]
            rec.append((k, dt_ns, last[0], int(last[1]), int(np.count_nonzero(np.any(f != 0.0, axis=1)))))
            done += k
        sim.finish()
    finally:
        integrator.run = real_run

    steps = np.array([r[0] for r in rec], dtype=float)
    call_ns = np.array([r[1] for r in rec])
    kern_ns = np.array([r[2] for r in rec])
    nsub = np.array([r[3] for r in rec], dtype=float)
    contact = np.array([r[4] for r in rec])
    classes = {
        "free flight": (nsub == steps) & (contact == 0),
        "near a surface, no contact": (nsub > steps) & (contact == 0),
        "with contact": contact > 0,
    }
    out: dict[str, Any] = {"scenario": scenario.name, "steps": int(steps.sum()), "calls": len(rec),
                           "steps_per_call_mean": float(steps.mean()), "classes": {}}
    for name, m in classes.items():
        if not m.any():
            out["classes"][name] = {"steps": 0}
            continue
        w = steps[m].sum()
        out["classes"][name] = {
            "steps": int(w), "calls": int(m.sum()), "steps_per_call": float(w / m.sum()),
            "step_us": float(call_ns[m].sum() / 1e3 / w), "kernel_us": float(kern_ns[m].sum() / 1e3 / w),
            "python_us": float((call_ns[m] - kern_ns[m]).sum() / 1e3 / w),
            "substeps_per_step": float(nsub[m].sum() / w),
            "contact_share": float(contact[m].sum() / w),
        }
    # kernel ns per call = c + a * steps + b * sub-steps (least squares over the calls)
    A = np.column_stack([np.ones_like(steps), steps, nsub])
    (c, a, b), *_ = np.linalg.lstsq(A, kern_ns, rcond=None)
    out["kernel_fit_us"] = {"per_call": float(c) / 1e3, "per_step": float(a) / 1e3, "per_substep": float(b) / 1e3}
    return out


# -------------------------------------------------------------------------------------------- profiling
def profile_hover(top: int = 15) -> tuple[str, list[dict[str, Any]]]:
    """cProfile of one shipped ``hover`` run (kernel compiled beforehand); top functions by own time."""
    sc = load_scenario("hover")
    sim = Simulator(sc)
    sim.step()
    pr = cProfile.Profile()
    pr.enable()
    sim.run(sc.duration_s - sim.dt_s)
    pr.disable()
    buf = io.StringIO()
    st = pstats.Stats(pr, stream=buf)
    st.sort_stats("tottime").print_stats(top)
    rows = []
    total = st.total_tt  # type: ignore[attr-defined]
    stats = st.stats  # type: ignore[attr-defined]
    for (file, line, fn), (_cc, nc, tt, ct, _callers) in sorted(stats.items(), key=lambda kv: -kv[1][2])[:top]:
        rows.append({"function": f"{Path(file).name}:{line}({fn})", "calls": nc, "tottime_s": tt, "cumtime_s": ct,
                     "share": tt / total if total else math.nan})
    return buf.getvalue(), rows


# ------------------------------------------------------------------------------------------ part 4: start-up
def _timed_child(argv: list[str], cwd: Path) -> tuple[float, float]:
    """Wall and CPU (user + system) time of one child process."""
    r0 = os.times()
    t0 = time.perf_counter()
    subprocess.run(argv, check=True, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600,
                   env={**os.environ, "MAVLINK20": "1"})
    wall = time.perf_counter() - t0
    r1 = os.times()
    return wall, (r1.children_user - r0.children_user) + (r1.children_system - r0.children_system)


def startup(tree: Path, runs: int, d1: float, d2: float) -> dict[str, Any]:
    """Start-up of ``companion sim --scenario hover`` from two run lengths (the fastest of ``runs`` each, the
    lengths interleaved), wall and CPU; and the largest cumulative imports of one run."""
    cmd = [sys.executable, "-m", "companion.cli", "sim", "--scenario", "hover", "--duration"]
    _timed_child([*cmd, f"{d1:g}"], tree)  # warm the OS file cache and numba's cache
    t: dict[float, list[tuple[float, float]]] = {d1: [], d2: []}
    for _ in range(runs):
        for d in (d1, d2):
            t[d].append(_timed_child([*cmd, f"{d:g}"], tree))
    out: dict[str, Any] = {"d1_s": d1, "d2_s": d2, "runs": runs}
    for k, name in ((0, "wall"), (1, "cpu")):
        a = min(x[k] for x in t[d1])
        b = min(x[k] for x in t[d2])
        out[name] = {"t_d1_s": a, "t_d2_s": b, "per_sim_s": (b - a) / (d2 - d1),
                     "startup_s": a - d1 * (b - a) / (d2 - d1)}
    env = {**os.environ, "MAVLINK20": "1"}
    r = subprocess.run([sys.executable, "-X", "importtime", *cmd[1:], "0.01"], cwd=tree, env=env,
                       capture_output=True, text=True, check=True, timeout=600)
    imports = []  # (module, depth, self us, cumulative us); depth 0: imported by the entry point itself
    for line in r.stderr.splitlines():
        parts = line.split("|")
        if len(parts) == 3 and parts[1].strip().isdigit():
            name = parts[2].rstrip()
            depth = (len(name) - len(name.lstrip()) - 1) // 2
            imports.append((name.strip(), depth, int(parts[0].split(":")[1]), int(parts[1])))
    top = sorted((x for x in imports if x[1] <= 1), key=lambda x: -x[3])[:12]
    out["imports_top"] = [{"module": m, "depth": d, "self_ms": s / 1e3, "cumulative_ms": c / 1e3}
                          for m, d, s, c in top]
    return out


# ---------------------------------------------------------------------------------------------- machine
def machine_info() -> dict[str, Any]:
    model, cores = None, None
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True, timeout=10).stdout
        kv = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
        kv = {k.strip(): v.strip() for k, v in kv.items()}
        model = kv.get("Model name")
        if "Core(s) per socket" in kv and "Socket(s)" in kv:
            cores = int(kv["Core(s) per socket"]) * int(kv["Socket(s)"])
    except (OSError, subprocess.SubprocessError, ValueError):
        pass
    versions = {}
    for pkg in ("numpy", "numba", "scipy", "rotorpy"):
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = None
    return {"cpu_model": model or platform.processor() or "?", "cores": cores, "logical_cpus": os.cpu_count(),
            "python": platform.python_version(), "platform": platform.platform(), **versions}


# ------------------------------------------------------------------------------------------------ output
class Printer:
    """A rich table, or aligned plain text with ``--plain`` (or when rich is missing)."""

    def __init__(self, plain: bool) -> None:
        self.console = None
        if not plain:
            try:
                from rich.console import Console

                # wide enough for the tables when piped to a file (rich would fall back to 80 columns)
                self.console = Console(width=None if sys.stdout.isatty() else 140)
            except ImportError:
                pass

    def table(self, title: str, header: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
        if self.console is not None:
            from rich.table import Table

            t = Table(title=title)
            for i, h in enumerate(header):
                t.add_column(h, justify="left" if i == 0 else "right")
            for r in rows:
                t.add_row(*r)
            self.console.print(t)
            return
        widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
        print(f"\n{title}")
        print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
        print("  ".join("-" * w for w in widths))
        for r in rows:
            print("  ".join(str(x).ljust(w) if i == 0 else str(x).rjust(w) for i, (x, w) in enumerate(zip(r, widths))))

    def text(self, s: str) -> None:
        if self.console is not None:
            self.console.print(s, highlight=False, markup=False)
        else:
            print(s)


def fmt(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}"


# -------------------------------------------------------------------------------------------------- main
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3, help="runs of each scenario (median, min, max reported)")
    ap.add_argument("--duration", type=float, default=60.0, help="simulated time of the collision scenario, s")
    ap.add_argument("--hover-time", type=float, default=10.0, help="hover before flying at the plane, s")
    ap.add_argument("--rotorpy-span", type=float, default=5.0,
                    help="simulated time RotorPy flies per repeat, s (its 60 s wall time is scaled from it)")
    ap.add_argument("--no-rotorpy", action="store_true", help="skip RotorPy")
    ap.add_argument("--no-step-costs", action="store_true", help="skip the per-step timing (part 3)")
    ap.add_argument("--profile", action="store_true", help="print a cProfile summary of one shipped hover run")
    ap.add_argument("--old-tree", type=Path, metavar="DIR",
                    help="also run our scenarios on this checkout (both trees in child processes, interleaved)")
    ap.add_argument("--imu-rates", default="1000,250",
                    help="IMU rates (Hz) of the collision scenario, comma-separated")
    ap.add_argument("--startup", action="store_true", help="measure the start-up of companion sim (part 4)")
    ap.add_argument("--startup-runs", type=int, default=5, help="runs of each length for --startup")
    ap.add_argument("--startup-lengths", default="1,21", help="the two run lengths (s) for --startup")
    ap.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON")
    ap.add_argument("--plain", action="store_true", help="plain-text tables instead of rich")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error("--repeats must be >= 1")
    if not 0 < a.hover_time < a.duration - 5.0:
        ap.error("--hover-time must be positive and leave >= 5 s for the flight into the plane")
    if not 0 < a.rotorpy_span <= a.duration:
        ap.error("--rotorpy-span must be in (0, --duration]")
    try:
        a.imu_rates = [float(x) for x in a.imu_rates.split(",")]
        a.startup_lengths = [float(x) for x in a.startup_lengths.split(",")]
    except ValueError:
        ap.error("--imu-rates and --startup-lengths are comma-separated numbers")
    if not a.imu_rates or any(not 50.0 <= r <= PHYSICS_RATE_HZ for r in a.imu_rates):
        ap.error(f"--imu-rates must lie in [50, {PHYSICS_RATE_HZ:g}] Hz")
    if len(a.startup_lengths) != 2 or not 0 < a.startup_lengths[0] < a.startup_lengths[1]:
        ap.error("--startup-lengths: two lengths d1 < d2, both positive")
    if a.startup_runs < 1:
        ap.error("--startup-runs must be >= 1")
    if a.old_tree is not None and not (a.old_tree / "sim").is_dir():
        ap.error(f"--old-tree {a.old_tree}: no sim/ package there")
    return a


def main(argv: Sequence[str] | None = None) -> int:
    a = parse_args(argv)
    out = Printer(a.plain)
    started = datetime.now(UTC)
    load0 = os.getloadavg()
    specs: dict[str, dict[str, Any]] = {
        f"collision-{a.duration:g}s, IMU {r:g} Hz": {"data": collision_data(a.duration, a.hover_time, r)}
        for r in a.imu_rates}
    specs.update({"hover": {"name": "hover"}, "wall": {"name": "wall"}})
    scenarios = {k: parse_scenario(s["data"], source="bench_sim") if "data" in s else load_scenario(s["name"])
                 for k, s in specs.items()}
    collision = next(iter(scenarios.values()))
    repo = Path(__file__).resolve().parents[1]

    rp: RotorPyHover | None = None
    rp_note = "skipped (--no-rotorpy)"
    if not a.no_rotorpy:
        rp, rp_note = rotorpy_or_reason()
        if rp is None:
            out.text(f"RotorPy part skipped: {rp_note}")
        else:
            rp.run(ROTORPY_WARMUP_S)

    out.text(f"measuring: {a.repeats} interleaved repeats of {', '.join(scenarios)}"
             + (f" and RotorPy hover ({a.rotorpy_span:g} s each)" if rp else ""))
    ours: dict[str, list[dict[str, Any]]] = {k: [] for k in scenarios}
    old: dict[str, list[dict[str, Any]]] = {k: [] for k in scenarios}
    theirs: list[dict[str, Any]] = []
    if a.old_tree is not None:  # compile / load both trees' kernels before the timing
        run_in_child(repo, {**specs["hover"]})
        run_in_child(a.old_tree, {**specs["hover"]})
    for _ in range(a.repeats):
        for name, sc in scenarios.items():
            if a.old_tree is None:
                ours[name].append(run_ours(sc))
            else:
                ours[name].append(run_in_child(repo, specs[name]))
                old[name].append(run_in_child(a.old_tree, specs[name]))
        if rp is not None:
            theirs.append(rp.run(a.rotorpy_span))
    ref_us = machine_reference_us()

    results: dict[str, Any] = {
        "v": 1, "bench": "sim", "date_utc": started.strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": shlex.join([".venv/bin/python", "bench/bench_sim.py",
                               *(argv if argv is not None else sys.argv[1:])]),
        "machine": machine_info(), "load_avg_1_5_15_start": load0,
        "params": {"repeats": a.repeats, "physics_rate_hz": PHYSICS_RATE_HZ, "collision_duration_s": a.duration,
                   "hover_time_s": a.hover_time, "rotorpy_span_s": a.rotorpy_span if rp else None,
                   "imu_rates_hz": a.imu_rates, "old_tree": str(a.old_tree) if a.old_tree else None},
        "ours": {}, "rotorpy": None, "ratios": {},
        "machine_reference": {"what": "scipy solve_ivp RK45, one 1 ms step of a 17-state quadrotor ODE in numpy",
                              "us_median": ref_us},
    }
    rows = []
    for name, runs in ours.items():
        rtf = spread([r["rtf"] for r in runs])
        first = runs[0]
        results["ours"][name] = {"rtf": rtf, "runs": runs}
        rows.append([f"ours: {name}", fmt(first["sim_time_s"], 1), fmt(rtf["median"], 1), fmt(rtf["min"], 1),
                     fmt(rtf["max"], 1), f"{1e6 / (rtf['median'] * PHYSICS_RATE_HZ):.1f}",
                     str(max(r["max_substeps"] for r in runs)), str(first["contact_episodes"])])
    if rp is not None:
        rtf = spread([r["rtf"] for r in theirs])
        scale = a.duration / a.rotorpy_span
        wall_scaled_s = statistics.median(r["wall_s"] for r in theirs) * scale
        results["rotorpy"] = {"version": rp_note, "vehicle": "hummingbird_params", "controller": "SE3Control",
                              "rtf": rtf, "runs": theirs, "span_s": a.rotorpy_span,
                              "wall_s_for_duration_extrapolated": wall_scaled_s,
                              "extrapolated": scale != 1.0}
        rows.append([f"RotorPy {rp_note}: Hummingbird hover", fmt(theirs[0]["sim_time_s"], 1),
                     fmt(rtf["median"], 3), fmt(rtf["min"], 3), fmt(rtf["max"], 3),
                     f"{1e6 / (rtf['median'] * PHYSICS_RATE_HZ):.0f}", "-", "-"])
        for name, runs in ours.items():
            # pair the i-th repeats (they ran back to back) so the range reflects the machine's drift
            pair = [o["rtf"] / t["rtf"] for o, t in zip(runs, theirs)]
            results["ratios"][f"{name} / rotorpy hover"] = {
                "of_medians": results["ours"][name]["rtf"]["median"] / rtf["median"], **{
                    f"paired_{k}": v for k, v in spread(pair).items()}}
    else:
        results["rotorpy"] = {"skipped": rp_note}
    for name in ours:
        us_step = 1e6 / (results["ours"][name]["rtf"]["median"] * PHYSICS_RATE_HZ)
        results["ratios"][f"{name}: reference solve_ivp step / our physics step"] = ref_us / us_step
    if a.old_tree is not None:
        results["old_tree"] = {}
        for name, runs in old.items():
            rtf = spread([r["rtf"] for r in runs])
            results["old_tree"][name] = {"rtf": rtf, "runs": runs}
            rows.append([f"old tree: {name}", fmt(runs[0]["sim_time_s"], 1), fmt(rtf["median"], 1),
                         fmt(rtf["min"], 1), fmt(rtf["max"], 1), f"{1e6 / (rtf['median'] * PHYSICS_RATE_HZ):.1f}",
                         str(max(r["max_substeps"] for r in runs)), str(runs[0]["contact_episodes"])])
            pair = [o["rtf"] / t["rtf"] for o, t in zip(ours[name], runs)]
            results["ratios"][f"{name}: ours / old tree"] = {
                "of_medians": results["ours"][name]["rtf"]["median"] / rtf["median"],
                **{f"paired_{k}": v for k, v in spread(pair).items()}}

    out.table(f"Real-time factor at {PHYSICS_RATE_HZ:g} Hz physics ({a.repeats} repeats)",
              ["run", "sim s", "RTF median", "min", "max", "µs/step", "max sub", "contacts"], rows)
    ratio_rows = [[k, fmt(v["of_medians"], 1), fmt(v["paired_min"], 1), fmt(v["paired_max"], 1)]
                  for k, v in results["ratios"].items() if isinstance(v, dict)]
    if ratio_rows:
        out.table("Ratio of real-time factors (same run)",
                  ["ours / baseline", "of medians", "paired min", "paired max"], ratio_rows)
    else:
        out.text(f"no RotorPy ratio: {rp_note}")
    if rp is not None and results["rotorpy"]["extrapolated"]:
        out.text(f"RotorPy flew {a.rotorpy_span:g} s per repeat; its {a.duration:g} s wall time is extrapolated: "
                 f"{results['rotorpy']['wall_s_for_duration_extrapolated']:.0f} s")
    out.text(f"machine reference (same run): {results['machine_reference']['what']}: {ref_us:.0f} µs")

    if not a.no_step_costs:
        sc = step_costs(collision)
        results["step_costs"] = sc
        srows = []
        for name, c in sc["classes"].items():
            if c["steps"] == 0:
                srows.append([name, "0", "-", "-", "-", "-", "-", "-", "-"])
                continue
            srows.append([name, str(c["steps"]), str(c["calls"]), fmt(c["steps_per_call"], 0), fmt(c["step_us"], 1),
                          fmt(c["kernel_us"], 1), fmt(c["python_us"], 2), fmt(c["substeps_per_step"], 1),
                          fmt(100.0 * c["contact_share"], 0)])
        out.table(f"Cost per physics step, {sc['scenario']} ({sc['steps']} steps in {sc['calls']} calls, one "
                  "instrumented run)",
                  ["class", "steps", "calls", "steps/call", "step µs", "kernel µs", "python µs", "sub-steps/step",
                   "% in contact"], srows)
        f = sc["kernel_fit_us"]
        out.text(f"kernel fit over the calls: {f['per_call']:.1f} µs per call + {f['per_step']:.2f} µs per step "
                 f"+ {f['per_substep']:.2f} µs per sub-step")

    if a.startup:
        su = startup(repo, a.startup_runs, *a.startup_lengths)
        results["startup"] = {"ours": su}
        srows = [["ours", fmt(su["wall"]["startup_s"], 3), fmt(su["cpu"]["startup_s"], 3),
                  fmt(su["wall"]["t_d1_s"], 3), fmt(su["wall"]["t_d2_s"], 3)]]
        if a.old_tree is not None:
            so = startup(a.old_tree, a.startup_runs, *a.startup_lengths)
            results["startup"]["old_tree"] = so
            srows.append(["old tree", fmt(so["wall"]["startup_s"], 3), fmt(so["cpu"]["startup_s"], 3),
                          fmt(so["wall"]["t_d1_s"], 3), fmt(so["wall"]["t_d2_s"], 3)])
        d1, d2 = a.startup_lengths
        out.table(f"Start-up of companion sim --scenario hover (T({d1:g} s), T({d2:g} s): fastest of "
                  f"{a.startup_runs})", ["tree", "start-up wall s", "start-up CPU s", f"T({d1:g} s)",
                                         f"T({d2:g} s)"], srows)
        out.table("Largest imports (python -X importtime, one run of ours)", ["module", "cumulative ms", "self ms"],
                  [[("  " * r["depth"]) + r["module"], fmt(r["cumulative_ms"], 1), fmt(r["self_ms"], 1)]
                   for r in su["imports_top"]])

    if a.profile:
        _, prof_rows = profile_hover()
        results["profile_hover"] = prof_rows
        out.table("cProfile, one shipped hover run (10 s, kernel precompiled), by own time",
                  ["function", "calls", "own s", "cum s", "own share"],
                  [[r["function"], str(r["calls"]), fmt(r["tottime_s"], 3), fmt(r["cumtime_s"], 3),
                    f"{100 * r['share']:.0f} %"] for r in prof_rows])

    results["load_avg_1_5_15_end"] = os.getloadavg()
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(results, indent=2) + "\n")
        out.text(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
