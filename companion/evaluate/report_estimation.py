"""``companion report estimation``: docs/ESTIMATION.md and its figures, from scratch.

Every estimator kind runs on the same scenarios through ``companion evaluate``'s
in-process pipeline; costs per sample are measured by replaying the recorded
input stream of one run through a fresh estimator of each kind.
"""

from __future__ import annotations

import datetime as _dt
import math
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.estimation import EstimatorParams, make_estimator
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs
from companion.evaluate.harness import Harness
from companion.evaluate.run import evaluate
from sim.scenario import load_scenario

KINDS = ("hybrid", "momentum", "acceleration", "kalman")
SCENARIOS = ("force-step", "force-step-noisy", "push", "wind", "wall-noisy")


def _job(args: tuple[str, str, float, float]) -> tuple[str, str, dict[str, Any], dict[str, Any]]:
    scen, kind, kf, km = args
    res, m = evaluate(load_scenario(scen), estimator=kind, k_force=kf, k_torque=km)
    est = res.estimates
    curves = {"t": est[::5, 0].tolist(), "fx": est[::5, 1].tolist(), "fz": est[::5, 3].tolist(),
              "mz": est[::5, 6].tolist()}
    return scen, kind, m, curves


def _landed_job(_: int) -> dict[str, Any]:
    res, _m = evaluate(load_scenario("ground"), duration_s=10.0, k_force=3.0)
    e = res.estimates
    sel = (e[:, 10] > 0.5) & (e[:, 0] > 3.0)
    fz = float(np.mean(e[sel, 3]))
    w = res.sim.vehicle.weight_n
    return {"fz_mean_n": fz, "expected_n": -w, "error_frac": abs(fz / -w - 1.0),
            "fz_std_n": float(np.std(e[sel, 3]))}


def record_inputs(scenario: str, seconds: float = 10.0) -> list[Any]:
    """The sample stream the pipeline saw (in arrival order) in ``seconds`` of a scenario."""
    h = Harness(load_scenario(scenario))
    stream: list[Any] = []
    orig_push, orig_step = h.pipeline.push, h.pipeline.step

    def push(s: Any) -> None:
        stream.append(s)
        orig_push(s)

    def step(imu: ImuSample) -> Any:
        stream.append(imu)
        return orig_step(imu)

    h.pipeline.push = push  # type: ignore[method-assign]
    h.pipeline.step = step  # type: ignore[method-assign]
    h.run(seconds)
    return stream


def cost_per_sample(stream: list[Any], kind: str, vehicle: Any, repeats: int = 3) -> dict[str, float]:
    """Median and p99 (microseconds) of one streaming step, alone and with the pushes of its inputs."""
    best: tuple[list[float], list[float]] | None = None
    for _ in range(repeats):
        est = make_estimator(kind, vehicle, EstimatorParams(k_i_force_rad_s=3.0, k_i_torque_rad_s=12.0))
        total: list[float] = []
        steps: list[float] = []
        pc = time.perf_counter_ns
        t0 = pc()
        for s in stream:
            if isinstance(s, ImuSample):
                a = pc()
                est.step(s)
                t1 = pc()
                steps.append((t1 - a) / 1000.0)
                total.append((t1 - t0) / 1000.0)
                t0 = t1
            elif isinstance(s, AttitudeSample | MotorOutputs | LocalPosition):
                est.push(s)
        if best is None or np.median(steps) < np.median(best[0]):
            best = (steps, total)
    st, tot = np.array(best[0]), np.array(best[1])
    return {"step_median_us": float(np.median(st)), "step_p99_us": float(np.percentile(st, 99)),
            "median_us": float(np.median(tot)), "p99_us": float(np.percentile(tot, 99)), "samples": int(st.size)}


def build(out_dir: Path, seeds: int = 1, workers: int = 2) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    jobs = [(s, k, 3.0, 12.0) for s in SCENARIOS for k in KINDS]
    with ProcessPoolExecutor(max_workers=workers) as ex:
        fut_l = ex.submit(_landed_job, 0)
        results = list(ex.map(_job, jobs))
        landed = fut_l.result()
    table = {(s, k): m for s, k, m, _ in results}
    curves = {(s, k): c for s, k, _, c in results}

    stream = record_inputs("force-step-noisy", 10.0)
    from companion.config.vehicle import load_vehicle

    vehicle = load_vehicle("paper-quad")
    costs = {k: cost_per_sample(stream, k, vehicle) for k in KINDS}

    fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex="col")
    for col, scen in enumerate(("force-step", "force-step-noisy")):
        for k in KINDS:
            c = curves[(scen, k)]
            axes[0, col].plot(c["t"], c["fx"], label=k, lw=1)
            axes[1, col].plot(c["t"], c["fz"], label=k, lw=1)
            axes[2, col].plot(c["t"], c["mz"], label=k, lw=1)
        axes[0, col].set_title(scen)
        axes[0, col].set_ylabel("f_hat x NED (N)")
        axes[1, col].set_ylabel("f_hat z NED (N)")
        axes[2, col].set_ylabel("m_hat z NED (N m)")
        axes[2, col].set_xlabel("t (s)")
        for a in axes[:, col]:
            a.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Estimated external wrench, K_I^f = 3, K_I^m = 12 (truth: 1 N x, 1 N z, 0.02 N m yaw steps)")
    fig.tight_layout()
    fig.savefig(fig_dir / "estimation_force_step.png", dpi=110)
    plt.close(fig)

    path = out_dir / "ESTIMATION.md"
    path.write_text("\n".join(_markdown(table, landed, costs)) + "\n")
    return path


def _f(x: Any, nd: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{nd}f}"


def _markdown(table: dict, landed: dict, costs: dict) -> list[str]:
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    L = ["# Wrench estimation: results", "",
         f"Produced by `companion report estimation --out docs` on {now} ({platform.machine()}, Python "
         f"{platform.python_version()}). The simulator's truth is the reference: `force_ext_*` / `torque_ext_*` "
         "of truth.csv, and its ideal first-order response (the exact solution of d/dt x̂ = K (x − x̂)), "
         "which is what a perfect estimator with gain K would output. Inputs, as an autopilot streams them: "
         "IMU (HIGHRES_IMU), the autopilot's attitude estimate with every IMU sample, motor outputs at 1 kHz "
         "(ACTUATOR_OUTPUT_STATUS) through the vehicle file's allocation, local position at 50 Hz. API: "
         "docs/ESTIMATION_API.md.", "",
         "![force-step](figures/estimation_force_step.png)", ""]
    L += ["## Step responses (K_I^f = 3, K_I^m = 12)", "",
          "| scenario | estimator | step | time constant s (expected) | error | steady-state error |",
          "|---|---|---|---|---|---|"]
    names = {("force_ned", 0): "1 N along x", ("force_ned", 2): "1 N along z", ("torque_ned", 2): "0.02 N m yaw"}
    for scen in ("force-step", "force-step-noisy"):
        for k in KINDS:
            for s in table[(scen, k)]["steps"]:
                L.append(f"| {scen} | {k} | {names.get((s['channel'], s['axis']), s['channel'])} | "
                         f"{_f(s['tau_fit_s'])} ({_f(s['tau_expected_s'])}) | "
                         f"{100 * (s['tau_error_frac'] or 0):.2f} % | "
                         f"{100 * (s['steady_state_error_frac'] or 0):.2f} % |")
    hy = table[("force-step", "hybrid")]["steps"]
    hn = table[("force-step-noisy", "hybrid")]
    L += ["", "Against the acceptance bars (hybrid estimator):", "",
          f"- `force-step` (ideal IMU): time constants within {100 * max(s['tau_error_frac'] for s in hy):.2f} % of "
          f"1/K (bar 5 %); steady-state errors ≤ {100 * max(s['steady_state_error_frac'] for s in hy):.3f} % "
          "(bar 0.5 %).",
          f"- `force-step-noisy` (ICM-42688 at 250 Hz, motor lag): hover |f̂| RMS "
          f"{hn['estimation'].get('hover_force_rms_n', math.nan):.4f} N (bar 0.05 N); steady-state errors ≤ "
          f"{100 * max(s['steady_state_error_frac'] for s in hn['steps']):.2f} % (bar 3 %).",
          f"- Landed (`ground`, motors stopped): f̂_z = {landed['fz_mean_n']:.4f} N against −m g = "
          f"{landed['expected_n']:.4f} N: {100 * landed['error_frac']:.3f} % (bar 2 %), σ {landed['fz_std_n']:.4f} N.",
          ""]
    L += ["## The four estimators side by side", "",
          "RMSE against the ideal first-order response of the truth (the estimators' own error beyond their "
          "designed lag) and against the raw truth; hover RMS where the truth has no external force; cost per "
          f"sample from replaying {costs['hybrid']['samples']} samples of `force-step-noisy` (median / p99, "
          "inputs included).", "",
          "| scenario | estimator | force RMSE vs ideal N | vs truth N | torque RMSE vs ideal N m | "
          "hover \\|f̂\\| RMS N |",
          "|---|---|---|---|---|---|"]
    for scen in SCENARIOS:
        for k in KINDS:
            e = table[(scen, k)]["estimation"]
            L.append(f"| {scen} | {k} | {_f(e.get('force_rmse_vs_ideal_lowpass_n'))} | "
                     f"{_f(e.get('force_rmse_vs_truth_n'))} | {_f(e.get('torque_rmse_vs_ideal_lowpass_nm'), 5)} | "
                     f"{_f(e.get('hover_force_rms_n'))} |")
    L += ["", "| estimator | step median µs | step p99 µs | with its input pushes (attitude, 4 motor-output "
          "samples at 1 kHz, position) median µs | p99 µs |", "|---|---|---|---|---|"]
    for k in KINDS:
        c = costs[k]
        L.append(f"| {k} | {c['step_median_us']:.1f} | {c['step_p99_us']:.1f} | {c['median_us']:.1f} | "
                 f"{c['p99_us']:.1f} |")
    L += ["", "Notes:", "",
          "- The momentum observer (7)–(9) needs the velocity, here the autopilot's 50 Hz estimate; its force "
          "channel inherits that stream's noise and rate. The acceleration-based estimator (10) differentiates "
          "the gyro for ω̇, which is what makes its torque noisier than the momentum observer's. It filters "
          "only the accelerations, as (10) does, so the control wrench's reaction to a push enters unfiltered: "
          "its response is not a first-order lag of the external wrench (the 'time constant' column shows "
          "it), which is the paper's argument for the hybrid form.",
          "- The Kalman filter's torque states are observed through one integration of the gyro; its nominal "
          "bandwidth is set from K_I^m, but the realised time constant is longer (see the table).",
          "- `wall-noisy` includes a 1 ms, ~2 kN impact: the RMSE against the raw truth is dominated by it "
          "for every estimator (a low-passed estimate cannot follow a 1 ms pulse); against the ideal response "
          "the estimators are compared fairly.",
          "- Benchmarks of the streaming and batch forms against pymavlink's decoding of the same input are in "
          "docs/PERFORMANCE.md (`bench/bench_estimator.py`).", "",
          "Reproduce: `.venv/bin/companion report estimation --out docs`.", ""]
    from companion.evaluate.thrust_model_report import ESTIMATION_SECTION

    return L + ESTIMATION_SECTION.splitlines()
