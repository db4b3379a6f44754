"""``companion evaluate``: run a scenario with the pipeline in the loop and score it."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.config.service import parse_service_config
from companion.core.control.controller import ControllerParams
from companion.core.pipeline import PipelineConfig
from companion.core.supervision.supervisor import SupervisorParams
from companion.evaluate.closed_loop import ClosedLoop, reaction_metrics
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
             supervisor: SupervisorParams | None = None, control: ControllerParams | None = None,
             offboard: bool = False) -> tuple[EvaluationResult, dict[str, Any]]:
    """Run ``scenario`` with the pipeline in the loop. With ``control`` (or ``offboard``) the companion
    flies: monitor mode takes over on a collision with ``control.reaction``; ``offboard`` flies the
    reference from the start; ``control.interaction`` switches on admittance/impedance."""
    cfg = pipeline_config(scenario, estimator=estimator, k_force=k_force, k_torque=k_torque, supervisor=supervisor)
    closed = None
    if control is not None or offboard:
        closed = ClosedLoop(scenario, cfg, control, offboard=offboard, seed=seed).run(duration_s)
        res = closed.evaluation
    else:
        res = Harness(scenario, cfg, seed=seed).run(duration_s)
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
    if closed is not None:
        ctrl = closed.controller
        obstacles = [n for n in sim.obstacle_names if n != "ground"]
        metrics["control"] = {
            "reaction": ctrl.p.reaction.value, "interaction": ctrl.p.interaction.value, "offboard": offboard,
            "rate_hz": ctrl.p.rate_hz, "reflexes": ctrl.reflexes, "second_collisions": ctrl.second_collisions,
            "transitions": [{"t_s": x.t_s, "from": x.old.value, "to": x.new.value, "reason": x.reason.value}
                            for x in closed.transitions],
            "envelope_clips": {c.value: n for c, n in ctrl.envelope.counts.items() if n},
            "reaction_metrics": {o: reaction_metrics(sim, o) for o in obstacles},
        }
        res.extra["setpoints"] = closed.setpoints
        res.extra["references"] = closed.references
    return res, _finite(metrics)


def pipeline_config(scenario: Scenario, *, estimator: str = "hybrid", k_force: float = 3.0, k_torque: float = 12.0,
                    supervisor: SupervisorParams | None = None) -> PipelineConfig:
    """The daemon's pipeline configuration (``companion run``'s conversion) with these estimator settings."""
    # the companion is configured for the vehicle it flies: with the scenario's motor model
    svc = parse_service_config({"estimator": {"kind": estimator, "k_force_rad_s": k_force, "k_torque_rad_s": k_torque,
                                              "motor_lag": scenario.physics.motor_lag}}, "options")
    cfg = svc.to_pipeline_config()
    return cfg if supervisor is None else replace(cfg, supervisor=supervisor)


def controller_params(reaction: str | None, mode: str | None, rate_hz: float) -> ControllerParams:
    """``--reaction`` / ``--mode`` / ``--control-rate`` as the daemon's ``[control]`` table would give them."""
    svc = parse_service_config({"control": {"reaction": reaction or "none", "mode": mode or "monitor",
                                            "rate_hz": rate_hz}}, "options")
    return svc.to_controller_params()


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
    control = None
    if args.reaction is not None or args.mode is not None or args.offboard:
        control = controller_params(args.reaction, args.mode, args.control_rate)
    res, m = evaluate(scenario, estimator=args.estimator, k_force=args.k_force, k_torque=args.k_torque,
                      seed=args.seed, duration_s=args.duration, control=control, offboard=args.offboard)
    out = Path(args.out)
    write_outputs(res, out, m)
    con = Console()
    e = m["estimation"]
    con.print(f"[bold]{scenario.name}[/bold] with the {m['estimator']} estimator (K_f {args.k_force}, "
              f"K_m {args.k_torque}), IMU {m['imu_rate_hz']:.0f} Hz: {m['sim_time_s']:.1f} s in "
              f"{m['wall_time_s']:.1f} s")
    if e.get("samples"):
        con.print(f"force RMSE vs truth {e['force_rmse_vs_truth_n']:.4f} N, vs ideal first-order response "
                  f"{e['force_rmse_vs_ideal_lowpass_n']:.4f} N; torque {e['torque_rmse_vs_truth_nm']:.5f} / "
                  f"{e['torque_rmse_vs_ideal_lowpass_nm']:.5f} N m")
    for s in m["steps"]:
        con.print(f"step {s['channel']}[{s['axis']}] {s['amplitude']:+g}: tau {s['tau_fit_s']:.4f} s "
                  f"(expected {s['tau_expected_s']:.4f}), steady-state error "
                  f"{100 * s['steady_state_error_frac']:.2f} %")
    c = m["collisions"]
    con.print(f"collisions: {c['detected']}/{c['truth_impacts']} truth impacts detected, {c['extra']} extra")
    g = m["ground"]
    con.print(f"take-offs {g['takeoff_events']}/{g['truth_takeoffs']}, landings {g['landing_events']}/"
              f"{g['truth_landings']}; events {m['events']}")
    if "control" in m:
        c = m["control"]
        con.print(f"control: reaction {c['reaction']}, interaction {c['interaction']}, offboard {c['offboard']}, "
                  f"{c['reflexes']} reflexes; transitions " +
                  ", ".join(f"{x['t_s']:.2f} {x['to']} ({x['reason']})" for x in c["transitions"]))
        for o, rm in c["reaction_metrics"].items():
            con.print(f"{o}: {rm['impacts']} impacts ({rm['second_impacts_ge_0p1_m_s']} second >= 0.1 m/s), "
                      f"contact {rm['contact_time_s']:.3f} s, impulse {rm['impulse_n_s']:.3f} N s, peak "
                      f"{rm['peak_force_n']:.0f} N, at rest after {rm['time_to_rest_s']} s, final "
                      f"{[round(x, 3) for x in rm['final_pos_ned']]}")
    con.print(f"written: {out}/truth.csv, contacts.jsonl, estimate.csv, events.jsonl, metrics.json")
    return 0
