"""``companion sim --mavlink URL``: the simulator served as a MAVLink autopilot."""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import time
from pathlib import Path

from companion.link.modes import AutopilotKind
from companion.link.signing import load_signing_key
from companion.link.urls import parse_url
from sim.mavlink.faults import parse_fault
from sim.mavlink.personalities import FAST, Timing
from sim.mavlink.server import MavlinkSimServer, ServerConfig, StopReason
from sim.runner import write_truth
from sim.scenario import Scenario
from sim.simulator import Simulator

log = logging.getLogger(__name__)


def _print_ready(url: str, kind: AutopilotKind, speed: float, sysid: int = 1, timing: Timing = FAST) -> None:
    # one machine-readable line on stdout: tests and scripts read the bound port from it
    mode = "realistic" if timing.realistic else "fast"
    print(f"mavlink-sim ready {url} autopilot={kind.value} speed={speed:g} sysid={sysid} timing={mode}", flush=True)


def timing_from_args(args: argparse.Namespace) -> Timing:
    warmup = getattr(args, "arm_warmup", None)
    if warmup is not None and not (math.isfinite(warmup) and warmup >= 0):
        raise ValueError(f"--arm-warmup must be a non-negative number of seconds, got {warmup}")
    return Timing(realistic=bool(getattr(args, "realistic", False)), arm_warmup_s=warmup)


def warm_up(scenario: Scenario) -> None:
    """Compile (or load from numba's cache) the physics and position-control kernels before serving:
    a first-use compile in the middle of a flight would stall the link for seconds."""
    t0 = time.perf_counter()
    sim_log = logging.getLogger("sim")
    level = sim_log.level
    sim_log.setLevel(logging.WARNING)  # the throw-away run's mode changes are noise
    try:
        _warm_up_run(scenario)
    finally:
        sim_log.setLevel(level)
    log.debug("kernels ready in %.2f s", time.perf_counter() - t0)


def _warm_up_run(scenario: Scenario) -> None:
    w = Simulator(scenario, record_truth=False)
    w.step()
    ap = w.autopilot
    if not ap.armed:
        ap.arm(w.t_s, w.est)
    ap.takeoff(w.t_s, w.est, 1.0)
    for _ in range(10):
        w.step()


def run_mavlink_sim(scenario: Scenario, args: argparse.Namespace) -> int:
    """Serve ``scenario`` over ``args.mavlink`` until its duration / --duration / SIGINT / SIGTERM."""
    url = parse_url(args.mavlink)
    kind = AutopilotKind(getattr(args, "autopilot", "px4") or "px4")
    speed = float(getattr(args, "speed", 1.0))
    key = load_signing_key(Path(args.signing_key)) if getattr(args, "signing_key", None) else None
    duration = args.duration if getattr(args, "duration", None) is not None else scenario.duration_s
    if not duration > 0:
        raise ValueError(f"--duration must be positive, got {duration}")
    sysid = int(getattr(args, "sysid", 1) or 1)
    timing = timing_from_args(args)
    truth_dir = Path(args.truth) if getattr(args, "truth", None) else None
    tlog = Path(args.tlog) if getattr(args, "tlog", None) else None
    warm_up(scenario)
    sim = Simulator(scenario, seed=getattr(args, "seed", None), record_truth=truth_dir is not None)
    faults = tuple(parse_fault(f) for f in (getattr(args, "fault", None) or []))
    cfg = ServerConfig(url=url, autopilot=kind, speed=speed, end_t_s=sim.t_s + duration, signing_key=key,
                       tlog_path=tlog, faults=faults, sysid=sysid, timing=timing)
    server = MavlinkSimServer(sim, cfg, on_ready=lambda u: _print_ready(u, kind, speed, sysid, timing))
    try:
        stats = asyncio.run(server.run())
    except OSError as e:
        log.error("MAVLink link %s: %s", url, e)
        print(f"companion sim: cannot open {url}: {e}", flush=True)
        return 1
    sim.finish()
    if truth_dir is not None:
        write_truth(sim, truth_dir)
        log.info("truth written to %s", truth_dir)
    log.info("%s: %.2f s simulated in %.2f s wall (%.2fx); stopped by %s", scenario.name, stats.sim_time_s,
             stats.wall_time_s, stats.real_time_factor, stats.stop_reason.value)
    return 1 if stats.stop_reason is StopReason.LINK_LOST else 0
