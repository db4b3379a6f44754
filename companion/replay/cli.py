"""``companion replay LOG|DIR... [--config FILE] [--vehicle NAME|FILE] [--out DIR] [--plot] [--workers N]``.

Register with ``add_replay_parser(subparsers)`` in ``companion/cli.py``. Each log gets
``OUT/<log file name>/`` with events.jsonl, wrench.csv, summary.json (and replay.png with
--plot). A directory is searched (recursively) for .ulg, .bin and .tlog files and replayed
by ``--workers`` processes; one summary table at the end. Exit status: 0 when at least one log
gave estimates, 1 (with a one-line reason) when nothing usable was left.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

# Nothing heavy at import: ``companion`` imports this module for every subcommand (numpy through
# companion.replay.logdata alone was ~0.1 s of each start-up), so the rest is imported where it is used.
if TYPE_CHECKING:
    from concurrent.futures import ProcessPoolExecutor

    from companion.replay.driver import ReplayOptions

log = logging.getLogger(__name__)


def find_logs(inputs: list[str]) -> list[Path]:
    from companion.replay.logdata import LOG_SUFFIXES

    logs: list[Path] = []
    for s in inputs:
        p = Path(s)
        if p.is_dir():
            logs.extend(sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in LOG_SUFFIXES))
        else:
            logs.append(p)  # any file given by name is tried (and reported if it is no log)
    seen: set[Path] = set()
    out = []
    for q in logs:
        if q.resolve() not in seen:
            seen.add(q.resolve())
            out.append(q)
    return out


def _out_dir(root: Path, log_path: Path, names: dict[str, int]) -> Path:
    name = log_path.name
    k = names.get(name, 0)
    names[name] = k + 1
    return root / (name if k == 0 else f"{name}.{k}")


def run_one(log_path: str, out: str, options: ReplayOptions, plot: bool,
            progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """Replay one log and write its outputs; returns the row of the summary table (picklable). A failure on one
    log (a bug met by a strange file) is that log's row, not the end of a fleet's run."""
    from companion.replay.driver import replay_log
    from companion.replay.outputs import write_outputs

    try:
        res = replay_log(log_path, options, progress)
        write_outputs(res, Path(out), plot=plot)
    except Exception as e:  # reported per log, with its type
        log.exception("replay of %s failed", log_path)
        return {"log": log_path, "out": out, "ok": False, "reason": f"internal error: {type(e).__name__}: {e}",
                "format": "?", "imu": 0, "duration_s": 0.0, "scale": None, "scale_method": "", "takeoffs": 0,
                "landings": 0, "collisions": 0, "contacts": 0}
    s = res.summary
    return {"log": log_path, "out": out, "ok": res.ok, "reason": res.reason, "format": s.get("format", "?"),
            "imu": (s.get("samples") or {}).get("imu", 0),
            "duration_s": _dur(s), "scale": (s.get("calibration") or {}).get("thrust_scale"),
            "scale_method": (s.get("calibration") or {}).get("method", ""),
            "takeoffs": len(s.get("takeoffs", [])), "landings": len(s.get("landings", [])),
            "collisions": len(s.get("collisions", [])), "contacts": (s.get("event_counts") or {}).get("contact", 0)}


def _dur(s: dict[str, Any]) -> float:
    sm = s.get("samples") or {}
    a, b = sm.get("t_first_s"), sm.get("t_last_s")
    return float(b - a) if a is not None and b is not None else 0.0


def _cmd_replay(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from companion.config.vehicle import load_vehicle
    from companion.replay.config import load_replay_config
    from companion.replay.driver import ReplayOptions

    logs = find_logs(args.logs)
    if not logs:
        print("companion replay: no logs found (.ulg, .bin, .tlog)", file=sys.stderr)
        return 1
    cfg = load_replay_config(args.config) if args.config else None
    if args.vehicle:
        load_vehicle(args.vehicle)  # a bad vehicle file is one error up front, not one per log
    options = ReplayOptions(vehicle=args.vehicle, config=cfg)
    root = Path(args.out)
    names: dict[str, int] = {}
    jobs = [(str(q), str(_out_dir(root, q, names))) for q in logs]
    rows: list[dict[str, Any]] = []
    con = Console(stderr=True)
    cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    pool = _start_pool(min(args.workers, len(jobs))) if args.workers > 1 and len(jobs) > 1 else None
    with Progress(*cols, console=con, transient=False) as prog:
        task = prog.add_task("replay", total=len(jobs))
        if pool is not None:
            from concurrent.futures import as_completed

            with pool as ex:
                futs = {ex.submit(run_one, lp, out, options, args.plot): i for i, (lp, out) in enumerate(jobs)}
                done: dict[int, dict[str, Any]] = {}
                for f in as_completed(futs):
                    done[futs[f]] = f.result()
                    prog.advance(task)
                rows = [done[i] for i in range(len(jobs))]  # input order, whatever finished first
        else:
            for lp, out in jobs:
                sub = prog.add_task(f"  {Path(lp).name}", total=1.0)
                rows.append(run_one(lp, out, options, args.plot,
                                    lambda f, sub=sub: prog.update(sub, completed=f)))
                prog.update(sub, completed=1.0)
                prog.advance(task)
    table = Table(title=f"companion replay: {len(rows)} logs -> {root}")
    for c in ("log", "format", "s", "IMU", "thrust scale", "take-offs", "landings", "collisions", "contacts",
              "status"):
        table.add_column(c)
    for r in rows:
        scale = f"{r['scale']:.3f}" if isinstance(r["scale"], float) else "-"
        table.add_row(Path(r["log"]).name, r["format"], f"{r['duration_s']:.1f}", str(r["imu"]), scale,
                      str(r["takeoffs"]), str(r["landings"]), str(r["collisions"]), str(r["contacts"]),
                      "ok" if r["ok"] else f"[red]{r['reason'].split(':')[0]}[/red]")
    out_con = Console()
    if not out_con.is_terminal:
        out_con = Console(width=150)
    out_con.print(table)
    if not any(r["ok"] for r in rows):
        reason = rows[0]["reason"] if len(rows) == 1 else "no log gave estimates"
        print(f"companion replay: nothing usable: {reason}", file=sys.stderr)
        return 1
    return 0


def _ready(_: int) -> int:
    return os.getpid()


def _start_pool(workers: int) -> ProcessPoolExecutor:
    """A started pool of ``workers`` processes. Where processes fork, the readers and the pipeline are imported
    here first (numpy, scipy, pyulog, pymavlink: ~1 s per process otherwise) and the workers are started
    before the progress bar's thread exists, so each inherits them instead of importing them again."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    ctx = None
    if "fork" in multiprocessing.get_all_start_methods():
        import companion.replay.dataflash
        import companion.replay.driver
        import companion.replay.outputs
        import companion.replay.tlog
        import companion.replay.ulog  # noqa: F401

        ctx = multiprocessing.get_context("fork")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    list(pool.map(_ready, range(workers)))  # every worker up now
    return pool


def add_replay_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``companion replay`` on the CLI's subparsers (sets ``func``)."""
    r = subparsers.add_parser("replay", help="replay .ulg / .bin / .tlog logs through the pipeline: events, "
                                             "wrench, summary (and a figure)")
    r.add_argument("logs", nargs="+", metavar="LOG|DIR", help="log files, or directories searched for logs")
    r.add_argument("--config", metavar="FILE",
                   help="the daemon's configuration file (docs/CONFIG.md): its [vehicle], [estimator], [supervisor]")
    r.add_argument("--vehicle", metavar="NAME|FILE",
                   help="vehicle file (default: a generic vehicle, thrust scale calibrated from the log)")
    r.add_argument("--out", default="replay-out", metavar="DIR", help="output root (default: replay-out)")
    r.add_argument("--plot", action="store_true", help="also write replay.png per log")
    r.add_argument("--workers", type=int, default=1, help="parallel processes for several logs (default 1)")
    r.set_defaults(func=_cmd_replay)
    return r

