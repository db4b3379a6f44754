"""``companion``: one entry point, one subcommand per job.

Every subcommand has ``--help`` and exits non-zero with a one-line reason on bad input.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from companion.config.errors import ConfigError
from companion.replay.cli import add_replay_parser
from companion.runtime.events_cli import add_events_parser
from companion.runtime.fleet import add_fleet_parser

log = logging.getLogger("companion")


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim.runner import run_headless
    from sim.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.mavlink:
        from sim.mavlink.cli import run_mavlink_sim

        return run_mavlink_sim(scenario, args)
    _, summary = run_headless(scenario, seed=args.seed, truth_dir=Path(args.truth) if args.truth else None,
                              duration_s=args.duration)
    _print_summary(summary, args.truth)
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from companion.evaluate.run import run_cli

    return run_cli(args)


def _run_overrides(args: argparse.Namespace) -> list[str]:
    """The daemon's flags as config overrides (after the file's values, before ``--set``)."""
    out = []
    if args.link:
        out.append(f"link.url={json.dumps(args.link)}")
    if args.reaction:
        out.append(f"control.reaction={json.dumps(args.reaction)}")
    if args.mode:
        out.append(f"control.mode={json.dumps(args.mode)}")
    if args.journal:
        out.append(f"journal.path={json.dumps(args.journal)}")
    if args.vehicle:
        out.append(f"vehicle.name={json.dumps(args.vehicle)}")
    if args.zenoh_listen or args.zenoh_connect:  # an endpoint given: Zenoh on, the file's endpoints replaced
        out.append("zenoh.enabled=true")
        if args.zenoh_listen:
            out.append(f"zenoh.listen={json.dumps(args.zenoh_listen)}")
        if args.zenoh_connect:
            out.append(f"zenoh.connect={json.dumps(args.zenoh_connect)}")
    return out + list(args.set or [])


def _cmd_run(args: argparse.Namespace) -> int:
    from companion.config.service import load_service_config
    from companion.runtime.app import run_daemon

    cfg = load_service_config(Path(args.config) if args.config else None, _run_overrides(args))
    if not args.verbose:
        logging.getLogger().setLevel(cfg.log_level)
    return run_daemon(cfg, status_stream=sys.stdout if args.status_json else None)


def _cmd_demo(args: argparse.Namespace) -> int:
    from companion.demo.view import run_demo_cli

    return run_demo_cli(args)


def _cmd_report(args: argparse.Namespace) -> int:
    if args.only and args.which != "supervision":
        raise ValueError("--only applies to report supervision")
    if args.which == "supervision":
        from companion.evaluate.report_supervision import build as build_supervision

        path = build_supervision(Path(args.out), seeds=args.seeds, workers=args.workers, only=args.only)
        print(f"wrote {path}")
        return 0
    if args.which == "control":
        from companion.evaluate.report_control import build
    else:
        from companion.evaluate.report_estimation import build
    path = build(Path(args.out), seeds=args.seeds, workers=args.workers)
    print(f"wrote {path}")
    return 0


def _print_summary(summary, truth_dir: str | None) -> None:  # type: ignore[no-untyped-def]
    from rich.console import Console
    from rich.table import Table

    con = Console()
    con.print(f"[bold]{summary.scenario}[/bold] seed {summary.seed}: {summary.sim_time_s:.2f} s simulated in "
              f"{summary.wall_time_s:.2f} s ({summary.real_time_factor:.0f}x real time, "
              f"{summary.steps} steps, up to {summary.max_substeps} contact sub-steps)")
    p, v = summary.final_pos_ned, summary.final_vel_ned
    con.print(f"final position NED ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m, velocity ({v[0]:.3f}, {v[1]:.3f}, "
              f"{v[2]:.3f}) m/s, {'armed' if summary.armed else 'disarmed'}, mode {summary.mode}")
    if summary.episodes:
        t = Table(title="contact episodes")
        for c in ("obstacle", "start s", "end s", "impact m/s", "peak N", "impulse N s", "point_b", "normal"):
            t.add_column(c)
        for e in summary.episodes:
            t.add_row(e.obstacle, f"{e.t_start_s:.4f}", f"{e.t_end_s:.4f}", f"{e.impact_speed_m_s:.3f}",
                      f"{e.peak_force_n:.1f}", f"{e.impulse_n_s:.4f}",
                      "(" + ", ".join(f"{x:.2f}" for x in e.point_b) + ")",
                      "(" + ", ".join(f"{x:.2f}" for x in e.surface_normal_ned) + ")")
        con.print(t)
    else:
        con.print("no contacts")
    if truth_dir:
        con.print(f"truth written to {truth_dir}/truth.csv, contacts.jsonl, meta.json")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description=__doc__)
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="run the simulator: headless with truth files, or as a MAVLink autopilot")
    s.add_argument("--scenario", required=True, help="scenario name (configs/scenarios) or TOML file")
    s.add_argument("--truth", metavar="DIR", help="write truth.csv, contacts.jsonl and meta.json to DIR")
    s.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    s.add_argument("--duration", type=float, default=None, help="seconds to simulate (default: the scenario's)")
    s.add_argument("--mavlink", metavar="URL", help="serve MAVLink, e.g. udpout:127.0.0.1:14540")
    s.add_argument("--speed", type=float, default=1.0, help="MAVLink mode: simulated seconds per wall second")
    s.add_argument("--sysid", type=int, default=1, help="MAVLink mode: the vehicle's system id (1..255)")
    t = s.add_mutually_exclusive_group()
    t.add_argument("--realistic", dest="realistic", action="store_true", default=False,
                   help="MAVLink mode: the real autopilot's timing (ArduPilot: pre-arm warm-up, shaped take-off)")
    t.add_argument("--fast", dest="realistic", action="store_false",
                   help="MAVLink mode: arm at once, simple take-off (the default)")
    s.add_argument("--arm-warmup", type=float, default=None, metavar="S",
                   help="MAVLink mode: simulated seconds after boot before arming is accepted")
    s.add_argument("--tlog", metavar="FILE", help="MAVLink mode: record everything sent and received")
    s.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4", help="MAVLink personality")
    s.add_argument("--signing-key", metavar="FILE", help="MAVLink mode: require MAVLink 2 signing with this key")
    s.add_argument("--fault", action="append", metavar="KIND@T[:DUR]",
                   help="MAVLink mode: a fault on the autopilot's streams (sim/mavlink/faults.py), e.g. "
                        "imu_dropout@3:0.5, imu_stuck@3, quat_nonunit@2:1; repeatable")
    s.set_defaults(func=_cmd_sim)

    e = sub.add_parser("evaluate",
                       help="run a scenario with the companion's pipeline in the loop, scored against truth")
    e.add_argument("--scenario", required=True, help="scenario name (configs/scenarios) or TOML file")
    e.add_argument("--out", required=True, metavar="DIR", help="truth, estimate.csv, events.jsonl, metrics.json")
    e.add_argument("--estimator", default="hybrid", choices=["hybrid", "momentum", "acceleration", "kalman"])
    e.add_argument("--k-force", type=float, default=3.0, help="K_I^f, rad/s (default 3)")
    e.add_argument("--k-torque", type=float, default=12.0, help="K_I^m, rad/s (default 12)")
    e.add_argument("--seed", type=int, default=None)
    e.add_argument("--duration", type=float, default=None)
    e.add_argument("--reaction", choices=["none", "stop", "bounce", "admittance", "impedance"], default=None,
                   help="collision reflex: the companion takes over on a collision (monitor mode)")
    e.add_argument("--mode", choices=["admittance", "impedance", "impedance-full"], default=None,
                   help="interaction mode from the start (impedance-full: (17) with a rotational impedance)")
    e.add_argument("--offboard", action="store_true", help="the companion flies the reference from the start")
    e.add_argument("--control-rate", type=float, default=100.0,
                   help="companion control rate, Hz (50-250, as the config's [control] rate_hz)")
    e.set_defaults(func=_cmd_evaluate)

    d = sub.add_parser("run", help="the companion daemon: MAVLink in, estimation, supervision, reflexes, setpoints out")
    d.add_argument("--config", metavar="FILE", help="service config TOML (docs/CONFIG.md); default: built-in defaults")
    d.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key (repeatable)")
    d.add_argument("--link", metavar="URL", help="MAVLink link: udpin:|udpout:|tcp:|tcpin:HOST:PORT or /dev/ttyX:BAUD")
    d.add_argument("--reaction", choices=["none", "stop", "bounce", "admittance", "impedance"],
                   help="collision reflex")
    d.add_argument("--mode", choices=["monitor", "admittance", "impedance"],
                   help="monitor: the autopilot flies, the companion reacts; admittance/impedance: interaction control")
    d.add_argument("--journal", metavar="FILE", help="append events to this JSONL journal (docs/EVENTS.md)")
    d.add_argument("--vehicle", metavar="NAME", help="vehicle file name (configs/vehicles)")
    d.add_argument("--status-json", action="store_true",
                   help="write status (10 Hz) and events as JSON lines on stdout")
    d.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                   help="Zenoh: listen on ENDPOINT, e.g. tcp/127.0.0.1:7447 (repeatable; turns Zenoh on)")
    d.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help="Zenoh: connect to ENDPOINT, retried while absent (repeatable; turns Zenoh on)")
    d.set_defaults(func=_cmd_run)

    m = sub.add_parser("demo", help="the simulator and the daemon in two processes over UDP loopback, live")
    m.add_argument("--scenario", default="wall", help="scenario name (configs/scenarios) or TOML file")
    m.add_argument("--reaction", default="bounce", choices=["none", "stop", "bounce", "admittance", "impedance"])
    m.add_argument("--mode", choices=["monitor", "admittance", "impedance"], default=None)
    m.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    m.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second")
    m.add_argument("--seed", type=int, default=None)
    m.add_argument("--out", metavar="DIR", help="keep truth.csv, contacts.jsonl, sim.tlog, events.jsonl and the logs")
    m.add_argument("--no-ui", action="store_true", help="print events as lines instead of the live view")
    m.set_defaults(func=_cmd_demo)

    r = sub.add_parser("report", help="regenerate a results page (docs/ESTIMATION.md, docs/SUPERVISION.md)")
    r.add_argument("which", choices=["estimation", "supervision", "control"])
    r.add_argument("--out", default="docs", metavar="DIR")
    r.add_argument("--seeds", type=int, default=10, help="seeds per cell of the sweeps")
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--only", action="append", metavar="SECTION",
                   help="supervision: build only this section (repeatable; fig7, sweep, ...), keep the others")
    r.set_defaults(func=_cmd_report)
    add_replay_parser(sub)
    add_events_parser(sub)
    add_fleet_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except (ConfigError, FileNotFoundError, KeyError, ValueError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        print(f"companion {args.command}: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
