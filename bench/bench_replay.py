"""Log replay end to end against the bare parse of the same file, measured in the same run.

For each log, rounds interleave (so load on the shared machine hits every measurement alike):

- ULog: pyulog's parse of every topic (``ULog(path)``) and of the replay's topics only
  (``ULog(path, companion.replay.ulog.TOPICS)``): the two baselines;
- .tlog: pymavlink's ``mavutil.mavlink_connection(path)`` + ``recv_match()`` loop: the baseline;
- the replay end to end: ``replay_log`` (read, align, calibrate, estimate, supervise, summarise) and
  ``write_outputs`` (events.jsonl, wrench.csv, summary.json) into a temporary directory, with the batch
  engine (the default) and with the streaming engine (the Pipeline sample by sample, as before).

The ratio is replay time / baseline time per round; the median over rounds is reported, with the
messages per second of each (messages: the file's data messages, the same count for both).
Then a directory of logs through ``companion replay DIR --workers 1`` and ``--workers 2`` (subprocesses,
wall time, interpreter start included).

    .venv/bin/python bench/bench_replay.py [--ulog FILE ...] [--tlog FILE ...] [--rounds 5] [--json OUT]

Without ``--tlog``, a 4.5 s .tlog of the simulator's wall scenario (1 kHz IMU: HIGHRES_IMU,
ATTITUDE_QUATERNION and ACTUATOR_OUTPUT_STATUS per sample) is written to a temporary directory.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import companion.link._mav  # noqa: E402, F401  (MAVLink 2 before pymavlink's mavutil)
from companion.replay.driver import ReplayOptions, replay_log  # noqa: E402
from companion.replay.outputs import write_outputs  # noqa: E402

DEFAULT_ULOGS = [ROOT / "tests" / "data" / "logs" / "sample_px4_events.ulg",
                 ROOT / "tests" / "data" / "logs" / "sample_log_small.ulg"]


def _timed(fn: Callable[[], object]) -> float:
    gc.collect()
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _pyulog(path: Path, topics: list[str] | None) -> Callable[[], int]:
    from pyulog import ULog

    def run() -> int:
        u = ULog(str(path), topics) if topics is not None else ULog(str(path))
        return sum(len(d.data["timestamp"]) for d in u.data_list)

    return run


def _pymavlink(path: Path) -> Callable[[], int]:
    from pymavlink import mavutil

    def run() -> int:
        conn = mavutil.mavlink_connection(str(path))
        n = 0
        while conn.recv_match() is not None:
            n += 1
        conn.close()
        return n

    return run


def _replay(path: Path, out: Path, engine: str, vehicle: str | None) -> Callable[[], int]:
    def run() -> int:
        res = replay_log(path, ReplayOptions(vehicle=vehicle, engine=engine))
        write_outputs(res, out)
        if not res.ok:
            raise SystemExit(f"replay of {path} failed: {res.reason}")
        return int(res.summary["messages_read"])

    return run


def bench_log(path: Path, rounds: int, work: Path, vehicle: str | None) -> dict[str, object]:
    is_ulog = path.suffix.lower() == ".ulg"
    items: dict[str, Callable[[], int]] = {}
    if is_ulog:
        from companion.replay.ulog import TOPICS

        items["pyulog: all topics"] = _pyulog(path, None)
        items["pyulog: the replay's topics"] = _pyulog(path, list(TOPICS))
        n_msgs = items["pyulog: all topics"]()
    else:
        items["pymavlink recv_match loop"] = _pymavlink(path)
        n_msgs = items["pymavlink recv_match loop"]()
    items["replay, batch engine"] = _replay(path, work / "batch", "batch", vehicle)
    items["replay, streaming engine"] = _replay(path, work / "streaming", "streaming", vehicle)
    for fn in items.values():  # warm: imports, numba/pyulog caches, first-touch pages
        fn()
    times: dict[str, list[float]] = {k: [] for k in items}
    for _ in range(rounds):
        for k, fn in items.items():
            times[k].append(_timed(fn))
    base_names = [k for k in items if not k.startswith("replay")]
    res: dict[str, object] = {"log": path.name, "messages": n_msgs, "rounds": rounds,
                              "median_s": {k: statistics.median(v) for k, v in times.items()},
                              "msgs_per_s": {k: n_msgs / statistics.median(v) for k, v in times.items()}}
    ratios: dict[str, float] = {}
    for eng in ("replay, batch engine", "replay, streaming engine"):
        for b in base_names:
            per_round = [r / t for r, t in zip(times[eng], times[b])]
            ratios[f"{eng} / {b}"] = statistics.median(per_round)
    res["ratios"] = ratios
    return res


def bench_workers(logs: list[Path], copies: int, work: Path) -> dict[str, object]:
    d = work / "dir"
    d.mkdir(parents=True, exist_ok=True)
    n = 0
    for k in range(copies):
        for p in logs:
            shutil.copy(p, d / f"{k}_{p.name}")
            n += 1
    out: dict[str, object] = {"logs": n, "wall_s": {}}
    walls: dict[int, list[float]] = {1: [], 2: []}
    for _ in range(2):
        for w in (1, 2):
            cmd = [sys.executable, "-m", "companion.cli", "replay", str(d), "--out", str(work / f"out{w}"),
                   "--workers", str(w)]
            t0 = time.perf_counter()
            r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
            walls[w].append(time.perf_counter() - t0)
            if r.returncode != 0:
                raise SystemExit(f"companion replay failed: {r.stderr[-500:]}")
    out["wall_s"] = {f"--workers {w}": min(v) for w, v in walls.items()}
    out["speedup_workers_2"] = min(walls[1]) / min(walls[2])
    return out


def machine() -> dict[str, str]:
    model = ""
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name"):
                model = line.split(":", 1)[1].strip()
    except OSError:
        pass
    return {"cpu": model, "cpus": str(os.cpu_count()), "uname": " ".join(platform.uname()),
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "load": " ".join(f"{x:.2f}" for x in os.getloadavg())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--ulog", type=Path, action="append", help="ULog files (default: two of tests/data/logs)")
    ap.add_argument("--tlog", type=Path, action="append", help=".tlog files (default: the simulator's wall, 1 kHz)")
    ap.add_argument("--vehicle", default=None, help="--vehicle for the replays (default: the replay's own)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--copies", type=int, default=3, help="copies of each log in the --workers directory")
    ap.add_argument("--no-workers", action="store_true", help="skip the --workers 1 vs 2 directory run")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_replay_"))
    try:
        ulogs = args.ulog or DEFAULT_ULOGS
        tlogs = args.tlog
        if not tlogs:
            from tests.replay_support import write_sim_tlog

            tl = work / "wall.tlog"
            write_sim_tlog(tl, 4.5)
            tlogs = [tl]
        info = machine()
        print(f"machine: {info['cpu']} ({info['cpus']} CPUs), {info['uname']}, Python {info['python']}")
        print(f"date: {info['date']}, load average at start: {info['load']}")
        results: dict[str, object] = {"machine": info, "logs": []}
        for p in [*ulogs, *tlogs]:
            r = bench_log(p, args.rounds, work / "out" / p.name, args.vehicle)
            results["logs"].append(r)  # type: ignore[union-attr]
            print(f"\n{r['log']}: {r['messages']} messages, median of {r['rounds']} interleaved rounds")
            for k, t in r["median_s"].items():  # type: ignore[union-attr]
                print(f"  {k:32s} {t * 1e3:8.1f} ms  {r['msgs_per_s'][k] / 1e3:8.1f} k msg/s")  # type: ignore[index]
            for k, v in r["ratios"].items():  # type: ignore[union-attr]
                print(f"  {k:70s} {v:5.2f}x")
        if not args.no_workers:
            w = bench_workers([*ulogs, *tlogs], args.copies, work)
            results["workers"] = w
            print(f"\ndirectory of {w['logs']} logs (companion replay DIR, wall time, best of 2):")
            for k, v in w["wall_s"].items():  # type: ignore[union-attr]
                print(f"  {k}: {v:.2f} s")
            print(f"  --workers 2 speed-up: {w['speedup_workers_2']:.2f}x")
        if args.json:
            args.json.write_text(json.dumps(results, indent=2) + "\n")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
