"""``companion evaluate``: run a scenario with the pipeline in the loop and score it."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from companion.core.estimation import EstimatorParams, parse_kind
from companion.core.pipeline import PipelineConfig
from companion.core.supervision.supervisor import SupervisorParams
from companion.evaluate.harness import EvaluationResult, Harness, write_outputs
from companion.evaluate.metrics import (
    collision_metrics,
    contact_metrics,
    estimation_metrics,
    ground_metrics,
    step_metrics,
)
from sim.scenario import Scenario


def evaluate(scenario: Scenario, *, estimator: str = "hybrid", k_force: float = 3.0, k_torque: float = 12.0,
             seed: int | None = None, duration_s: float | None = None,
             supervisor: SupervisorParams | None = None) -> tuple[EvaluationResult, dict[str, Any]]:
    # the companion is configured for the vehicle it flies: with the scenario's motor model
    cfg = PipelineConfig(
        estimator=parse_kind(estimator),
        estimator_params=EstimatorParams(k_i_force_rad_s=k_force, k_i_torque_rad_s=k_torque,
                                         motor_lag=scenario.physics.motor_lag),
        supervisor=supervisor or SupervisorParams(),
    )
    h = Harness(scenario, cfg, seed=seed)
    res = h.run(duration_s)
    sim = res.sim
    sup = cfg.supervisor
    metrics: dict[str, Any] = {
        "v": 1,
        "scenario": scenario.name,
        "seed": sim.seed,
        "estimator": cfg.estimator.value,
        "k_i_force_rad_s": k_force,
        "k_i_torque_rad_s": k_torque,
        "imu_rate_hz": sim.imu.rate_hz,
        "wall_time_s": res.wall_time_s,
        "sim_time_s": sim.t_s,
        "estimation": estimation_metrics(sim, res.estimates, k_force, k_torque),
        "steps": step_metrics(scenario, res.estimates, k_force, k_torque),
        "collisions": collision_metrics(sim, res.events, sim.imu.period_s, group_s=sup.rearm_s + 0.05),
        "ground": ground_metrics(sim, res.events),
        "contacts": contact_metrics(res.events),
        "estimator_rejected": res.rejected,
        "events": {t.value: n for t, n in res.pipeline.supervisor.counters.items() if n},
    }
    return res, _finite(metrics)


def _finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def run_cli(args: Any) -> int:
    from rich.console import Console

    from sim.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    res, m = evaluate(scenario, estimator=args.estimator, k_force=args.k_force, k_torque=args.k_torque,
                      seed=args.seed, duration_s=args.duration)
    out = Path(args.out)
    write_outputs(res, out, m)
    con = Console()
    e = m["estimation"]
    con.print(f"[bold]{scenario.name}[/bold] with the {m['estimator']} estimator (K_f {args.k_force}, "
              f"K_m {args.k_torque}), IMU {m['imu_rate_hz']:.0f} Hz: {m['sim_time_s']:.1f} s in {m['wall_time_s']:.1f} s")
    if e.get("samples"):
        con.print(f"force RMSE vs truth {e['force_rmse_vs_truth_n']:.4f} N, vs ideal first-order response "
                  f"{e['force_rmse_vs_ideal_lowpass_n']:.4f} N; torque {e['torque_rmse_vs_truth_nm']:.5f} / "
                  f"{e['torque_rmse_vs_ideal_lowpass_nm']:.5f} N m")
    for s in m["steps"]:
        con.print(f"step {s['channel']}[{s['axis']}] {s['amplitude']:+g}: tau {s['tau_fit_s']:.4f} s "
                  f"(expected {s['tau_expected_s']:.4f}), steady-state error {100 * s['steady_state_error_frac']:.2f} %")
    c = m["collisions"]
    con.print(f"collisions: {c['detected']}/{c['truth_impacts']} truth impacts detected, {c['extra']} extra")
    g = m["ground"]
    con.print(f"take-offs {g['takeoff_events']}/{g['truth_takeoffs']}, landings {g['landing_events']}/"
              f"{g['truth_landings']}; events {m['events']}")
    con.print(f"written: {out}/truth.csv, contacts.jsonl, estimate.csv, events.jsonl, metrics.json")
    return 0
