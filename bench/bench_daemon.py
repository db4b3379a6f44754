"""Benchmark the companion daemon: IMU frame -> setpoint latency, truth contact -> reflex setpoint,
CPU at 250 Hz and 1 kHz, and the pipeline's cost per IMU sample, each with a baseline measured in
the same run.

Parts (``--parts``, default all):

- ``latency``: the daemon runs in a child process of its own (``--role daemon-latency``:
  ``Daemon.run`` on its asyncio loop) on ``udpin:127.0.0.1:PORT``; with ``--old-tree DIR`` the daemon
  of that checkout runs the same way after it, in each of ``--latency-rounds`` rounds (interleaved).
  A pymavlink "autopilot" in a child process of that one (``--role autopilot``)
  sends HEARTBEAT (PX4, component 1, armed, POSCTL), answers every COMMAND_LONG with an accepted
  COMMAND_ACK, and streams ATTITUDE_QUATERNION, ACTUATOR_OUTPUT_STATUS, LOCAL_POSITION_NED and
  HIGHRES_IMU (in that order, one datagram each) at the IMU rate with paper-quad hover values.
  It stamps each HIGHRES_IMU just before ``sendto`` and each SET_ATTITUDE_TARGET on arrival; the
  setpoint's ``time_boot_ms`` is the vehicle time of the IMU sample it was computed from, so
  IMU sent -> setpoint received is known per setpoint (first arrival per ``time_boot_ms``; the
  daemon resends the last setpoint when no new one is due). The daemon's ``on_setpoint``
  callback gives IMU sent -> setpoint handed to the socket. Baseline, same traffic, same child:
  a bare asyncio + pymavlink echo that parses every datagram and answers each HIGHRES_IMU with
  a SET_ATTITUDE_TARGET. Both processes use ``time.perf_counter`` (CLOCK_MONOTONIC: one clock
  for every process on Linux). Daemon CPU: ``getrusage`` of the daemon's process over the window
  (also per IMU frame: four datagrams).
- ``reflex``: ``companion run --reaction stop`` and ``companion sim --scenario wall`` as child
  processes (daemon first; the simulator once the daemon prints ``link_up``); afterwards the
  simulator's tlog (frames stamped on the simulator clock) gives the arrival of the first
  SET_ATTITUDE_TARGET computed from the detecting IMU sample (``time_boot_ms`` >= the journal's
  reflex time), and the truth contacts the onset. Vehicle time throughout.
- ``cpu``: ``companion run`` + ``companion sim --scenario hover`` as child processes at a 250 Hz
  and a 1 kHz IMU (attitude and motor outputs at the same rate); CPU time / wall time of both
  from /proc over the window; the simulator's CPU is the baseline.
- ``pipeline``: ``Pipeline.push`` (attitude, motor outputs, position) + ``Pipeline.step`` per
  250 Hz hover sample (synthetic, seeded), the daemon's default configuration; baseline:
  pymavlink decoding one HIGHRES_IMU frame. ``--old-tree DIR`` also times the pipeline of another
  checkout of the package (e.g. ``git archive <commit> companion | tar -x -C DIR``) in the same run.

    .venv/bin/python bench/bench_daemon.py --json /tmp/bench_daemon.json       # everything (~4 min)
    .venv/bin/python bench/bench_daemon.py --parts latency --rates 250 --window 10
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import logging
import os
import platform
import resource
import select
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported (else MAVLink 1)

import numpy as np
from pymavlink.dialects.v20 import common as mav

REPO = Path(__file__).resolve().parents[1]
# the tree whose ``companion`` is imported: this checkout, or (``--role daemon-latency`` children of
# ``--old-tree``) another one
TREE = Path(os.environ.get("BENCH_DAEMON_TREE", str(REPO)))
sys.path.insert(0, str(TREE))
CLK_TCK = os.sysconf("SC_CLK_TCK")
G = 9.80665
HEARTBEAT_PERIOD_S = 1.0
SETTLE_S = 3.0  # after the child starts: configuration (5 acknowledged stream requests) and warm-up
PX4_POSCTL = 3 << 16  # px4_custom_mode(POSCTL)


# ------------------------------------------------------------------- helpers
def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


def self_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def pcts(xs: list[float] | np.ndarray) -> dict[str, float]:
    a = np.asarray(xs, dtype=float)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "p99.9": float(np.percentile(a, 99.9)), "max": float(a.max()),
            "min": float(a.min())}


def machine() -> dict[str, Any]:
    model = "?"
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        for line in subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    return {"cpu_model": model, "cpus": os.cpu_count(), "python": platform.python_version(),
            "kernel": platform.release(), "load_avg_1min": os.getloadavg()[0],
            "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def stop_child(p: subprocess.Popen[Any] | asyncio.subprocess.Process, sig: int = signal.SIGINT) -> None:
    if p.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p.pid, sig)


# ------------------------------------------------------ the child "autopilot"
def run_autopilot(port: int, hz: float, duration_s: float, out: Path, seed: int) -> int:
    """The fake PX4 (child process): stream at ``hz``, ack commands, stamp IMU sends and setpoint arrivals."""
    from companion.config.vehicle import load_vehicle

    veh = load_vehicle("paper-quad")
    hover = veh.hover_thrust_norm
    rng = np.random.default_rng(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", port))
    sock.setblocking(False)
    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    period = 1.0 / hz
    period_us = round(1e6 / hz)
    boot_us = 1_000_000  # vehicle time of the first sample
    rx = mav.MAVLink(None)
    rx.robust_parsing = True
    imu_us: list[int] = []
    imu_pc: list[float] = []
    sp_ms: list[int] = []
    sp_pc: list[float] = []
    acks = 0
    late = 0
    clock = time.perf_counter
    t0 = clock()
    next_hb = t0
    k = 0
    cpu0 = self_cpu_s()

    def send(msg: Any) -> None:
        with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
            sock.send(msg.pack(m))

    def drain() -> None:
        nonlocal acks
        while True:
            try:
                data = sock.recv(65535)
            except (BlockingIOError, ConnectionRefusedError):
                return
            t = clock()
            for msg in rx.parse_buffer(data) or []:
                mid = msg.get_msgId()
                if mid == mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
                    sp_ms.append(int(msg.time_boot_ms))
                    sp_pc.append(t)
                elif mid == mav.MAVLINK_MSG_ID_COMMAND_LONG:
                    send(mav.MAVLink_command_ack_message(msg.command, mav.MAV_RESULT_ACCEPTED, 0, 0,
                                                         msg.get_srcSystem(), msg.get_srcComponent()))
                    acks += 1

    while True:
        now = clock()
        if now - t0 >= duration_s:
            break
        if now >= next_hb:
            next_hb += HEARTBEAT_PERIOD_S
            send(mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED, PX4_POSCTL,
                mav.MAV_STATE_ACTIVE, 3))
        t_due = t0 + k * period
        if now >= t_due:
            if now - t_due > period:
                late += 1
            t_us = boot_us + k * period_us
            t_ms = t_us // 1000
            q = (1.0, float(rng.normal(0, 0.002)), float(rng.normal(0, 0.002)), 0.0)
            n = float(np.sqrt(sum(x * x for x in q)))
            send(mav.MAVLink_attitude_quaternion_message(t_ms, q[0] / n, q[1] / n, q[2] / n, q[3] / n,
                                                         0.0, 0.0, 0.0, [0.0] * 4))
            outs = [float(hover + rng.normal(0, 0.01)) for _ in range(4)] + [0.0] * 28
            send(mav.MAVLink_actuator_output_status_message(t_us, 4, outs))
            send(mav.MAVLink_local_position_ned_message(t_ms, 0.0, 0.0, -1.0, float(rng.normal(0, 0.02)),
                                                        float(rng.normal(0, 0.02)), float(rng.normal(0, 0.02))))
            a = rng.normal(0, 0.05, 3)
            w = rng.normal(0, 0.005, 3)
            imu = mav.MAVLink_highres_imu_message(t_us, float(a[0]), float(a[1]), float(-G + a[2]), float(w[0]),
                                                  float(w[1]), float(w[2]), 0.2, 0.0, 0.4, 1013.0, 0.0, 12.0,
                                                  25.0, 0x1FFF, 0)
            frame = imu.pack(m)
            imu_us.append(t_us)
            ts = clock()
            with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
                sock.send(frame)
            imu_pc.append(ts)
            k += 1
            continue
        wait = min(t_due, next_hb) - clock()
        if wait > 0:
            r, _, _ = select.select([sock], [], [], wait)
            if r:
                drain()
        else:
            drain()
    drain()
    cpu = self_cpu_s() - cpu0
    wall = clock() - t0
    out.write_text(json.dumps({"imu_us": imu_us, "imu_pc": imu_pc, "sp_ms": sp_ms, "sp_pc": sp_pc, "acks": acks,
                               "late_ticks": late, "cpu_fraction": cpu / wall, "t0_pc": t0}))
    sock.close()
    return 0


def first_arrivals(sp_ms: list[int], sp_pc: list[float]) -> dict[int, float]:
    first: dict[int, float] = {}
    for ms, t in zip(sp_ms, sp_pc):
        if ms not in first:
            first[ms] = t
    return first


def latencies_ms(rec: dict[str, Any], window: tuple[float, float]) -> tuple[np.ndarray, int]:
    """IMU sent -> first arrival of the setpoint computed from it (ms), IMU samples in the window only."""
    sent = {us // 1000: pc for us, pc in zip(rec["imu_us"], rec["imu_pc"]) if window[0] <= pc <= window[1]}
    first = first_arrivals(rec["sp_ms"], rec["sp_pc"])
    lat = [(first[ms] - sent[ms]) * 1e3 for ms in first if ms in sent]
    return np.asarray(lat), len(sent)


SCRIPT = str(Path(__file__).resolve())


async def _spawn_autopilot(port: int, hz: float, duration_s: float, out: Path, seed: int
                           ) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        sys.executable, SCRIPT, "--role", "autopilot", "--port", str(port), "--hz", str(hz),
        "--duration", str(duration_s), "--out", str(out), "--seed", str(seed))


# ----------------------------------------------------------- echo baseline
class _Echo(asyncio.DatagramProtocol):
    """Parse every datagram with pymavlink; answer each HIGHRES_IMU with a SET_ATTITUDE_TARGET."""

    def __init__(self) -> None:
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True
        self.tx = mav.MAVLink(None, srcSystem=1, srcComponent=191)
        self.transport: asyncio.DatagramTransport | None = None
        self.replies = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        for msg in self.rx.parse_buffer(data) or []:
            if msg.get_msgId() == mav.MAVLINK_MSG_ID_HIGHRES_IMU:
                sp = mav.MAVLink_set_attitude_target_message(msg.time_usec // 1000, 1, 1, 0b111,
                                                             [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.23)
                assert self.transport is not None
                self.transport.sendto(sp.pack(self.tx), addr)
                self.replies += 1


async def run_echo(hz: float, window_s: float, tmp: Path, seed: int) -> dict[str, Any]:
    port = free_udp_port()
    loop = asyncio.get_running_loop()
    transport, proto = await loop.create_datagram_endpoint(_Echo, local_addr=("127.0.0.1", port))
    out = tmp / f"echo_{hz:g}.json"
    try:
        child = await _spawn_autopilot(port, hz, SETTLE_S + window_s + 0.5, out, seed)
        await child.wait()
    finally:
        transport.close()
    rec = json.loads(await asyncio.to_thread(out.read_text))
    w = (rec["t0_pc"] + SETTLE_S, rec["t0_pc"] + SETTLE_S + window_s)
    lat, n_imu = latencies_ms(rec, w)
    return {"imu_frames": n_imu, "replies": len(lat), "round_trip_ms": pcts(lat),
            "child_cpu_fraction": rec["cpu_fraction"]}


# ---------------------------------------------------------- daemon, latency
async def run_daemon_latency(hz: float, window_s: float, tmp: Path, seed: int) -> dict[str, Any]:
    from companion.config.service import load_service_config
    from companion.runtime.app import Daemon, settle_gc

    port = free_udp_port()
    overrides = [f"link.url=udpin:127.0.0.1:{port}", f"streams.imu_hz={hz:g}", f"streams.attitude_hz={hz:g}",
                 f"streams.motor_outputs_hz={hz:g}", f"streams.position_hz={hz:g}"]
    cfg = load_service_config(None, overrides)
    sent_at: dict[int, float] = {}

    def on_setpoint(cmd: Any, t_pc: float) -> None:
        ms = max(0, round(cmd.t_s * 1000.0))
        if ms not in sent_at:
            sent_at[ms] = t_pc

    gc_ms: dict[int, list[float]] = {0: [], 1: [], 2: []}  # garbage-collector pauses in this process, per generation
    gc_t0 = [0.0]

    def on_gc(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            gc_t0[0] = time.perf_counter()
        else:
            gc_ms[info["generation"]].append((time.perf_counter() - gc_t0[0]) * 1e3)

    daemon = Daemon(cfg, on_setpoint=on_setpoint)
    settle_gc()  # as ``companion run`` does after start-up
    gc.callbacks.append(on_gc)
    task = asyncio.get_running_loop().create_task(daemon.run(), name="daemon")
    await asyncio.sleep(0.3)  # the link opens
    out = tmp / f"daemon_{hz:g}.json"
    child = await _spawn_autopilot(port, hz, SETTLE_S + window_s + 0.5, out, seed)
    await asyncio.sleep(SETTLE_S)
    cpu0, w0 = self_cpu_s(), time.perf_counter()
    await asyncio.sleep(window_s)
    cpu1, w1 = self_cpu_s(), time.perf_counter()
    await child.wait()
    daemon.request_stop()
    await task
    gc.callbacks.remove(on_gc)
    rec = json.loads(await asyncio.to_thread(out.read_text))
    window = (rec["t0_pc"] + SETTLE_S, rec["t0_pc"] + SETTLE_S + window_s)
    lat, n_imu = latencies_ms(rec, window)
    sent = {us // 1000: pc for us, pc in zip(rec["imu_us"], rec["imu_pc"]) if window[0] <= pc <= window[1]}
    in_daemon = [(sent_at[ms] - sent[ms]) * 1e3 for ms in sent_at if ms in sent]
    st = daemon.stats
    return {
        "imu_frames": n_imu, "setpoints_from_window": len(lat),
        "imu_to_setpoint_received_ms": pcts(lat),
        "imu_to_setpoint_sent_ms": pcts(in_daemon),  # IMU sendto -> the daemon's sendto (on_setpoint)
        "daemon_cpu_fraction": (cpu1 - cpu0) / (w1 - w0),
        "daemon_cpu_us_per_imu_frame": (cpu1 - cpu0) / (w1 - w0) * 1e6 / hz,
        "gc_pauses_ms": {f"gen{g}": pcts(v) for g, v in gc_ms.items()},
        "setpoints_over_2ms": int(np.sum(lat > 2.0)),
        "child_cpu_fraction": rec["cpu_fraction"], "child_late_ticks": rec["late_ticks"], "acks": rec["acks"],
        "daemon_stats": {"imu_samples": st.imu_samples, "setpoints_sent": st.setpoints_sent,
                         "setpoints_resent": st.setpoints_resent, "loop_lag_max_ms": st.loop_lag_max_ms},
    }


async def _daemon_latency_child(tree: Path, hz: float, window_s: float, out: Path, seed: int) -> dict[str, Any]:
    """run_daemon_latency in a child process importing ``companion`` from ``tree``."""
    env = os.environ | {"BENCH_DAEMON_TREE": str(tree), "PYTHONPATH": str(tree)}
    p = await asyncio.create_subprocess_exec(
        sys.executable, SCRIPT, "--role", "daemon-latency", "--hz", str(hz), "--duration", str(window_s),
        "--out", str(out), "--seed", str(seed), env=env)
    if await p.wait() != 0:
        raise RuntimeError(f"the daemon-latency child for {tree} failed (rc {p.returncode})")
    return dict(json.loads(await asyncio.to_thread(out.read_text)))


async def part_latency(rates: list[float], window_s: float, tmp: Path, seed: int, old_tree: Path | None = None,
                       rounds: int = 1) -> dict[str, Any]:
    """Per rate and round: the echo baseline, then the daemon of this tree (and of ``old_tree``), each in a
    child process of its own; with ``old_tree`` the trees are interleaved round by round."""
    res: dict[str, Any] = {}
    trees = [("current", REPO)] + ([("old", old_tree)] if old_tree is not None else [])
    for hz in rates:
        runs = []
        for k in range(rounds):
            echo = await run_echo(hz, window_s, tmp, seed)
            e = echo["round_trip_ms"]
            one: dict[str, Any] = {"echo": echo}
            for name, tree in trees:
                d = await _daemon_latency_child(tree, hz, window_s, tmp / f"latency_{name}_{hz:g}_{k}.json", seed)
                r = d["imu_to_setpoint_received_ms"]
                d["ratio_to_echo"] = {q: r[q] / e[q] for q in ("p50", "p99", "p99.9", "max")
                                      if q in r and q in e and e[q] > 0}
                one[name] = d
            runs.append(one)
        res[f"{hz:g}"] = runs
    return res


# ----------------------------------------------------- child processes: run
def _companion(*args: str) -> list[str]:
    return [sys.executable, "-m", "companion.cli", *args]


_LAST_STATUS: dict[int, dict[str, Any]] = {}  # pid -> the daemon's latest status line


def _start_daemon(port: int, extra: list[str], journal: Path | None, log: Path) -> subprocess.Popen[str]:
    cmd = _companion("run", "--link", f"udpin:127.0.0.1:{port}", "--status-json", *extra)
    if journal is not None:
        cmd += ["--journal", str(journal)]
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=log.open("w"), text=True)
    assert p.stdout is not None
    t_end = time.monotonic() + 30.0
    while time.monotonic() < t_end:  # wait for its first status line (link_up)
        line = p.stdout.readline()
        if not line:
            break
        if '"link_up"' in line or '"kind":"status"' in line:
            break
    else:  # pragma: no cover - a daemon that never opens its link
        stop_child(p, signal.SIGKILL)
        raise RuntimeError("the daemon did not report link_up")
    # keep draining its status stream so it never blocks on a full pipe; keep the latest status
    import threading

    def drain(f: Any) -> None:
        for line in f:
            if line.startswith('{"kind":"status"'):
                with contextlib.suppress(ValueError):
                    _LAST_STATUS[p.pid] = json.loads(line)

    threading.Thread(target=drain, args=(p.stdout,), daemon=True, name="daemon-stdout").start()
    return p


def _end(p: subprocess.Popen[Any]) -> int:
    stop_child(p)
    try:
        return p.wait(timeout=15)
    except subprocess.TimeoutExpired:
        stop_child(p, signal.SIGKILL)
        return p.wait(timeout=5)


def read_tlog(path: Path) -> list[tuple[int, Any]]:
    """(timestamp us, message) of every frame of a .tlog (8-byte big-endian timestamp + one frame)."""
    data = path.read_bytes()
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    out: list[tuple[int, Any]] = []
    i = 0
    while i + 10 <= len(data):
        (ts,) = struct.unpack_from(">Q", data, i)
        i += 8
        if data[i] == 0xFD:
            n = data[i + 1] + 12 + (13 if data[i + 2] & 0x01 else 0)
        else:
            n = data[i + 1] + 8
        for msg in parser.parse_buffer(data[i:i + n]) or []:
            out.append((ts, msg))
        i += n
    return out


def part_reflex(tmp: Path, repeats: int) -> dict[str, Any]:
    runs = []
    for r in range(repeats):
        d = tmp / f"reflex_{r}"
        d.mkdir(parents=True, exist_ok=True)
        port = free_udp_port()
        journal, tlog, truth = d / "journal.jsonl", d / "sim.tlog", d / "truth"
        dp = _start_daemon(port, ["--reaction", "stop"], journal, d / "daemon.log")
        try:
            sim = subprocess.run(_companion("sim", "--scenario", "wall", "--mavlink", f"udpout:127.0.0.1:{port}",
                                            "--tlog", str(tlog), "--truth", str(truth)),
                                 cwd=REPO, capture_output=True, text=True, timeout=120)
            if sim.returncode != 0:
                raise RuntimeError(f"sim failed: {sim.stderr[-500:]}")
        finally:
            _end(dp)
        frames = read_tlog(tlog)
        boot_us = min(ts - m.time_usec for ts, m in frames if m.get_msgId() == mav.MAVLINK_MSG_ID_HIGHRES_IMU)
        onset = min(json.loads(line)["t_start_s"] for line in (truth / "contacts.jsonl").read_text().splitlines()
                    if line.strip())
        events = [json.loads(line) for line in journal.read_text().splitlines() if line.strip()]
        reflex = next((e for e in events if e.get("type") == "reflex"), None)
        coll = next((e for e in events if e.get("type") == "collision"), None)
        if reflex is None:
            runs.append({"onset_s": onset, "reflex": None})
            continue
        t_reflex_ms = round(reflex["t_s"] * 1000.0)
        sp = [((ts - boot_us) * 1e-6, m.time_boot_ms) for ts, m in frames
              if m.get_msgId() == mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET and m.time_boot_ms >= t_reflex_ms]
        t_rx, t_boot_ms = sp[0]
        # the hold-here stream before: arrival delay of ordinary setpoints (same tlog), vehicle time
        ordinary = [(ts - boot_us) * 1e-3 - m.time_boot_ms for ts, m in frames
                    if m.get_msgId() == mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET and m.time_boot_ms < t_reflex_ms]
        mode_ack = next(((ts - boot_us) * 1e-6 for ts, m in frames if m.get_msgId() == mav.MAVLINK_MSG_ID_COMMAND_ACK
                         and m.command == mav.MAV_CMD_DO_SET_MODE and (ts - boot_us) * 1e-6 >= reflex["t_s"]), None)
        runs.append({
            "onset_s": onset, "collision_t_s": coll["t_s"] if coll else None, "reflex_t_s": reflex["t_s"],
            "first_reflex_setpoint_time_boot_ms": t_boot_ms, "first_reflex_setpoint_rx_s": t_rx,
            "onset_to_detection_ms": (reflex["t_s"] - onset) * 1e3,
            "onset_to_reflex_setpoint_rx_ms": (t_rx - onset) * 1e3,
            "detection_to_rx_ms": (t_rx - reflex["t_s"]) * 1e3,
            "onset_to_offboard_ack_ms": (mode_ack - onset) * 1e3 if mode_ack is not None else None,
            "hold_stream_delay_ms": pcts(ordinary),
        })
    ok = [r["onset_to_reflex_setpoint_rx_ms"] for r in runs if r.get("reflex_t_s") is not None]
    return {"runs": runs, "onset_to_reflex_setpoint_rx_ms": pcts(ok)}


def part_cpu(rates: list[float], window_s: float, tmp: Path) -> dict[str, Any]:
    res: dict[str, Any] = {}
    for hz in rates:
        port = free_udp_port()
        sets = []
        for key in ("streams.imu_hz", "streams.attitude_hz", "streams.motor_outputs_hz"):
            sets += ["--set", f"{key}={hz:g}"]
        dp = _start_daemon(port, sets, None, tmp / f"cpu_daemon_{hz:g}.log")
        duration = SETTLE_S + window_s + 2.0
        sp = subprocess.Popen(_companion("sim", "--scenario", "hover", "--duration", f"{duration:g}", "--mavlink",
                                         f"udpout:127.0.0.1:{port}"), cwd=REPO, stdout=subprocess.DEVNULL,
                              stderr=(tmp / f"cpu_sim_{hz:g}.log").open("w"))
        try:
            time.sleep(SETTLE_S)
            c0d, c0s, w0 = cpu_seconds(dp.pid), cpu_seconds(sp.pid), time.perf_counter()
            time.sleep(window_s)
            c1d, c1s, w1 = cpu_seconds(dp.pid), cpu_seconds(sp.pid), time.perf_counter()
            sp.wait(timeout=60)
        finally:
            _end(sp)
            _end(dp)
        wall = w1 - w0
        d, s = (c1d - c0d) / wall, (c1s - c0s) / wall
        st = _LAST_STATUS.get(dp.pid, {})
        res[f"{hz:g}"] = {"window_s": wall, "daemon_cpu_fraction": d, "sim_cpu_fraction": s,
                          "daemon_over_sim": d / s if s > 0 else float("nan"),
                          "daemon_status": {"streams_hz": st.get("streams_hz"),
                                            "imu_samples": st.get("stats", {}).get("imu_samples"),
                                            "setpoints_sent": st.get("stats", {}).get("setpoints_sent")}}
    return res


# ------------------------------------------------------------------ pipeline
def _pipeline_cost(package_root: Path, n: int, rounds: int, seed: int) -> dict[str, float]:
    """Per-sample push + step of the package under ``package_root`` (in a child: one import per tree)."""
    code = f"""
import sys, time, gc, json, statistics
sys.path.insert(0, {str(package_root)!r})
import numpy as np
from companion.core.pipeline import Pipeline, PipelineConfig
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs
from companion.config.service import load_service_config
cfg = load_service_config(None, [])
veh = cfg.vehicle_params()
pc = cfg.to_pipeline_config()
rng = np.random.default_rng({seed})
n, dt, hov = {n}, 0.004, veh.hover_thrust_norm
imu = [ImuSample(k * dt, tuple(float(x) for x in rng.normal(0, 0.3, 3) + (0.0, 0.0, -9.80665)),
                 tuple(float(x) for x in rng.normal(0, 0.02, 3))) for k in range(n)]
att = []
for k in range(n):
    q = np.array([1.0, 0.02 * np.sin(2.0 * k * dt), 0.0, 0.0]); q /= np.linalg.norm(q)
    att.append(AttitudeSample(k * dt, tuple(float(x) for x in q)))
mot = [MotorOutputs(k * dt, tuple(float(hov + x) for x in rng.normal(0, 0.02, 4))) for k in range(n)]
pos = [LocalPosition(k * dt, (0.0, 0.0, -1.0), tuple(float(x) for x in rng.normal(0, 0.05, 3))) for k in range(n)]
best = None
for _ in range({rounds}):
    p = Pipeline(veh, pc)
    c = time.perf_counter_ns
    ts = []
    gc.disable()
    for k in range(n):
        a = c()
        p.push(att[k]); p.push(mot[k]); p.push(pos[k]); p.step(imu[k])
        ts.append(c() - a)
    gc.enable()
    ts = sorted(ts[500:])
    r = {{"median_us": ts[len(ts) // 2] / 1e3, "p99_us": ts[int(0.99 * len(ts))] / 1e3}}
    if best is None or r["median_us"] < best["median_us"]:
        best = r
print(json.dumps(best))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=package_root)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-800:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def _highres_decode_us(n: int) -> float:
    tx = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = bytes(mav.MAVLink_highres_imu_message(123456789, 0.1, -0.2, -9.8, 0.01, -0.02, 0.03, 0.2, 0.0, 0.4,
                                                  1013.0, 0.0, 12.0, 25.0, 0x1FFF, 0).pack(tx))
    rx = mav.MAVLink(None)
    clock = time.perf_counter_ns
    ts = []
    for _ in range(n):
        a = clock()
        rx.parse_buffer(frame)
        ts.append(clock() - a)
    return statistics.median(ts) / 1e3


def part_pipeline(old_tree: Path | None, n: int, rounds: int, seed: int) -> dict[str, Any]:
    res: dict[str, Any] = {"samples": n, "rounds": rounds}
    trees = [("current", REPO)] + ([("old", old_tree)] if old_tree is not None else [])
    for i in range(rounds):  # interleaved; each tree's quietest round is kept
        dec = _highres_decode_us(20000)
        if i == 0 or dec < res["highres_imu_decode_us"]:
            res["highres_imu_decode_us"] = dec
        for name, root in trees:
            r = _pipeline_cost(root, n, 1, seed)
            if name not in res or r["median_us"] < res[name]["median_us"]:
                res[name] = r
    dec = res["highres_imu_decode_us"]
    for name, _ in trees:
        res[name]["over_decode"] = res[name]["median_us"] / dec
    return res


# ---------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--parts", default="pipeline,latency,reflex,cpu",
                    help="comma-separated: pipeline,latency,reflex,cpu")
    ap.add_argument("--rates", default="250,1000", help="IMU rates (Hz) of the latency and CPU parts")
    ap.add_argument("--window", type=float, default=20.0, help="measurement window per run, s")
    ap.add_argument("--reflex-repeats", type=int, default=3)
    ap.add_argument("--pipeline-samples", type=int, default=20000)
    ap.add_argument("--pipeline-rounds", type=int, default=3)
    ap.add_argument("--old-tree", type=Path,
                    help="also time the pipeline and the daemon's latency of this checkout (a directory holding "
                         "companion/ and configs/)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--latency-rounds", type=int, default=1,
                    help="latency part: rounds per rate (with --old-tree the trees alternate within each round)")
    ap.add_argument("--role", choices=["autopilot", "daemon-latency"], help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--hz", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "autopilot":
        return run_autopilot(args.port, args.hz, args.duration, args.out, args.seed)
    if args.role == "daemon-latency":
        logging.basicConfig(level=logging.WARNING)
        r = asyncio.run(run_daemon_latency(args.hz, args.duration, args.out.parent, args.seed))
        args.out.write_text(json.dumps(r))
        return 0

    logging.basicConfig(level=logging.WARNING)
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    rates = [float(x) for x in args.rates.split(",")]
    results: dict[str, Any] = {"v": 1, "machine": machine(), "args": vars(args) | {"json": str(args.json),
                                                                                   "old_tree": str(args.old_tree)}}
    print(f"machine: {results['machine']}")
    with tempfile.TemporaryDirectory(prefix="bench_daemon_") as td:
        tmp = Path(td)
        if "pipeline" in parts:
            r = part_pipeline(args.old_tree, args.pipeline_samples, args.pipeline_rounds, args.seed)
            results["pipeline"] = r
            print(f"\npipeline per 250 Hz sample (3 pushes + step), best of {r['rounds']} rounds; "
                  f"pymavlink HIGHRES_IMU decode {r['highres_imu_decode_us']:.2f} us")
            for name in ("current", "old"):
                if name in r:
                    x = r[name]
                    print(f"  {name:8s} median {x['median_us']:6.2f} us  p99 {x['p99_us']:6.2f} us  "
                          f"= {x['over_decode']:.2f} x decode")
        if "latency" in parts:
            r = asyncio.run(part_latency(rates, args.window, tmp, args.seed, args.old_tree, args.latency_rounds))
            results["latency"] = r
            print("\nIMU frame sent -> setpoint received (ms), first arrival per setpoint, window only")
            for hz, runs in r.items():
                for k, one in enumerate(runs):
                    e = one["echo"]["round_trip_ms"]
                    print(f"  {hz:>5s} Hz round {k + 1}: echo baseline ({one['echo']['replies']} replies): "
                          f"p50 {e['p50']:.3f} p99 {e['p99']:.3f} p99.9 {e['p99.9']:.3f} max {e['max']:.3f}")
                    for name in ("current", "old"):
                        if name not in one:
                            continue
                        d = one[name]
                        a, s = d["imu_to_setpoint_received_ms"], d["imu_to_setpoint_sent_ms"]
                        if not a.get("n"):
                            print(f"    {name:7s}: no setpoint matched an IMU frame of the window "
                                  f"(stats {d['daemon_stats']})")
                            continue
                        ratio = {q: round(v, 2) for q, v in d["ratio_to_echo"].items()}
                        print(f"    {name:7s}: {d['setpoints_from_window']} setpoints from {d['imu_frames']} IMU "
                              f"frames; received p50 {a['p50']:.3f} p99 {a['p99']:.3f} p99.9 {a['p99.9']:.3f} "
                              f"max {a['max']:.3f}; sent p50 {s['p50']:.3f} p99 {s['p99']:.3f}; ratio {ratio}")
                        gcs = {g: (x["n"], round(x.get("max", 0.0), 2)) for g, x in d["gc_pauses_ms"].items()}
                        print(f"             {d['setpoints_over_2ms']} over 2 ms; CPU {d['daemon_cpu_fraction']:.1%} "
                              f"({d['daemon_cpu_us_per_imu_frame']:.0f} us per IMU frame); gc {gcs}; "
                              f"stats {d['daemon_stats']}")
        if "reflex" in parts:
            r = part_reflex(tmp, args.reflex_repeats)
            results["reflex"] = r
            print("\nwall: truth contact onset -> first reflex setpoint received by the simulator (vehicle time)")
            for x in r["runs"]:
                print(f"  {x}")
        if "cpu" in parts:
            r = part_cpu(rates, args.window, tmp)
            results["cpu"] = r
            print("\nCPU (CPU s / wall s) over the window, daemon and simulator as child processes (hover)")
            for hz, d in r.items():
                print(f"  {hz:>5s} Hz IMU: daemon {d['daemon_cpu_fraction']:.1%}, "
                      f"simulator {d['sim_cpu_fraction']:.1%}, ratio {d['daemon_over_sim']:.2f}; "
                      f"daemon status {d['daemon_status']}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
