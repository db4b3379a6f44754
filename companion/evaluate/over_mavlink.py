"""A reflex flown over MAVLink against the same scenario flown in process.

``companion sim`` in one process and ``companion run`` in another over UDP loopback (the main
job's orchestration, :mod:`companion.demo.orchestrate`), scored against the simulator's truth
and against ``companion evaluate``'s in-process run (:class:`~companion.evaluate.closed_loop.ClosedLoop`:
the same driver, a 1 kHz IMU). Over the wire the autopilot takes the switch to OFFBOARD some
time after the reflex's tick: the round trip and, on a loaded machine, the simulator's own
lateness (it steps in catch-up batches after being descheduled and reads no input meanwhile).
The impedance reflex's glide (~2.8 m on ``wall``) integrates that delay, ~0.6 cm per ms, so the
in-process run it is compared with takes the switch as late (its tlog: the COMMAND_ACK that
accepted the daemon's DO_SET_MODE); the daemon's own share of the delay is reported separately
(``status.stats.takeover_reaction_max_ms``).

    python -m companion.evaluate.over_mavlink --scenario wall --reaction impedance --runs 8

prints, per run, the rest point, the takeover delay and the distance to both in-process runs
(ideal link, and with that delay). Each run takes ~20 s of wall time; the machine's load is
printed before and after.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from companion.demo.orchestrate import DemoResult, DemoRun, DemoSpec
from companion.evaluate.closed_loop import ClosedLoop, LinkModel
from companion.evaluate.run import controller_params, pipeline_config
from sim.scenario import load_scenario


def final_position(res: DemoResult) -> np.ndarray:
    """The vehicle's last position in the simulator's truth (m, NED)."""
    with (res.out_dir / "truth.csv").open() as f:
        rows = list(csv.DictReader(f))
    last = rows[-1]
    return np.array([float(last[k]) for k in ("pos_ned_x", "pos_ned_y", "pos_ned_z")])


def takeover_lag_s(res: DemoResult, reflex_t_s: float) -> float:
    """When the simulator accepted the daemon's first DO_SET_MODE after ``reflex_t_s`` (its tlog stamps what it
    receives and sends on its own clock: the COMMAND_ACK it sent), minus ``reflex_t_s``; inf if it never did."""
    m = mavutil.mavlink_connection(str(res.out_dir / "sim.tlog"))
    offset = None  # tlog stamp - vehicle time, from the first HIGHRES_IMU it sent
    while (msg := m.recv_match(blocking=False)) is not None:
        kind = msg.get_type()
        if kind == "HIGHRES_IMU" and offset is None:
            offset = msg._timestamp - msg.time_usec * 1e-6
        elif (kind == "COMMAND_ACK" and msg.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE and offset is not None
              and msg.result == mavutil.mavlink.MAV_RESULT_ACCEPTED and msg._timestamp - offset >= reflex_t_s - 1e-6):
            return max(0.0, float(msg._timestamp - offset - reflex_t_s))  # (the stamps' rounding)
    return math.inf


def in_process_rest(scenario: str, reaction: str, takeover_delay_s: float = 0.0) -> np.ndarray:
    """Where ``companion evaluate``'s run of ``scenario`` (the driver flying the simulator in process, 1 kHz IMU)
    comes to rest, with the autopilot applying the OFFBOARD switch ``takeover_delay_s`` after the tick asking
    for it."""
    sc = load_scenario(scenario)
    cl = ClosedLoop(sc, pipeline_config(sc), controller_params(reaction, None, 100.0),
                    link=LinkModel(takeover_delay_s=takeover_delay_s)).run()
    return np.asarray(cl.evaluation.sim.truth.data[-1, 1:4], dtype=float).copy()


@dataclass(frozen=True, slots=True)
class RestComparison:
    ok: bool
    rest_ned: tuple[float, float, float]
    takeover_lag_s: float
    vs_delayed_m: float  # to the in-process run taking the switch as late
    vs_ideal_m: float  # to the in-process run with an ideal link
    daemon_reaction_ms: float  # the daemon's own share (status.stats.takeover_reaction_max_ms)


def compare(res: DemoResult, scenario: str, reaction: str, ideal: np.ndarray) -> RestComparison:
    """One run over MAVLink against the in-process runs (``ideal``: the ideal link's rest point)."""
    rest = final_position(res)
    reflex = res.of_type("reflex")
    lag = takeover_lag_s(res, reflex[0]["t_s"]) if reflex else math.inf
    delayed = in_process_rest(scenario, reaction, lag) if lag < 1.0 else np.full(3, math.nan)
    stats = (res.last_status or {}).get("stats", {})
    return RestComparison(res.ok, (float(rest[0]), float(rest[1]), float(rest[2])), lag,
                          float(np.linalg.norm(rest - delayed)), float(np.linalg.norm(rest - ideal)),
                          float(stats.get("takeover_reaction_max_ms", math.nan)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="wall")
    ap.add_argument("--reaction", default="impedance")
    ap.add_argument("--autopilot", default="px4", choices=["px4", "ardupilot"])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--out", type=Path, help="keep each run's files here (default: a temporary directory)")
    args = ap.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.2f}")
    ideal = in_process_rest(args.scenario, args.reaction)
    print(f"in process (ideal link): rest {np.round(ideal, 4).tolist()}")
    with tempfile.TemporaryDirectory(prefix="over_mavlink_") as td:
        root = args.out or Path(td)
        worst = 0.0
        for i in range(args.runs):
            spec = DemoSpec(scenario=args.scenario, reaction=args.reaction, autopilot=args.autopilot)
            res = asyncio.run(DemoRun(spec, root / f"run{i}").run())
            c = compare(res, args.scenario, args.reaction, ideal)
            worst = max(worst, c.vs_delayed_m) if math.isfinite(c.vs_delayed_m) else math.inf
            print(f"run {i + 1}: ok {c.ok} rest {[round(x, 4) for x in c.rest_ned]} takeover "
                  f"{c.takeover_lag_s * 1e3:.1f} ms after the reflex; to the in-process run with that delay "
                  f"{c.vs_delayed_m * 100:.2f} cm, ideal link {c.vs_ideal_m * 100:.2f} cm; daemon's reaction "
                  f"{c.daemon_reaction_ms:.2f} ms", flush=True)
    print(f"worst {worst * 100:.2f} cm; load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
