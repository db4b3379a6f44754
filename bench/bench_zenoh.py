"""The bus's costs on loopback (docs/ZENOH.md, "Measured"): event created → received by a
subscriber in another process, p50/p99; the wrench stream at 250 Hz, CPU of the publishing
process and payload bytes per second, per encoding; with ``--latency``, the daemon's IMU →
setpoint latency (bench/bench_daemon.py's harness) without Zenoh, with Zenoh absent (nobody at
the connect endpoint) and with a subscriber taking the 250 Hz wrench stream.

    .venv/bin/python bench/bench_zenoh.py [--events 500] [--seconds 10] [--latency --window 10]

Everything on 127.0.0.1, multicast scouting off, a free port.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import resource
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.config.service import WrenchEncoding, ZenohMode, ZenohSettings
from companion.io.bus import Bus, encode_wrench

BENCH_DIR = str(Path(__file__).resolve().parent)

SUBSCRIBER = textwrap.dedent("""
    import json, sys, time, zenoh
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
    s = zenoh.open(c)
    key, seconds = sys.argv[2], float(sys.argv[3])
    n = 0
    nbytes = 0
    lat = []
    def on(sample):
        global n, nbytes
        raw = sample.payload.to_bytes()
        n += 1
        nbytes += len(raw)
        if raw[:1] == b"{":
            d = json.loads(raw)
            if "bench_t_wall" in d:
                lat.append(time.time() - d["bench_t_wall"])
    sub = s.declare_subscriber(key, on)
    print("ready", flush=True)
    time.sleep(seconds)
    print(json.dumps({"n": n, "bytes": nbytes, "lat": lat}), flush=True)
    s.close()
""")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def settings(port: int, hz: float, enc: WrenchEncoding) -> ZenohSettings:
    return ZenohSettings(enabled=True, mode=ZenohMode.PEER, listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                         wrench_hz=hz, wrench_encoding=enc, commands=False, config_file=None, event_queue=1024)


def start_subscriber(port: int, key: str, seconds: float) -> subprocess.Popen[str]:
    p = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, f"tcp/127.0.0.1:{port}", key, str(seconds)],
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    assert p.stdout.readline().strip() == "ready"
    return p


def finish(p: subprocess.Popen[str]) -> dict[str, Any]:
    assert p.stdout is not None
    out = json.loads(p.stdout.readline())
    p.wait(timeout=10)
    return out


def wait_until(pred: Any, timeout_s: float = 10.0) -> None:
    """The bus's state lives in its threads: polled from a worker thread, not the loop."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError("the bus did not come up")
        time.sleep(0.02)


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] if s else math.nan


async def bench_events(n: int) -> dict[str, float]:
    port = free_port()
    sub = start_subscriber(port, "companion/bench/event/**", 3.0 + n / 100.0)
    bus = Bus(settings(port, 0, WrenchEncoding.JSON), "bench", journal_path=None, start_seq=0,
              status_fn=dict, contacts_fn=dict)
    done = asyncio.Event()
    task = asyncio.create_task(bus.run(done))
    await asyncio.to_thread(wait_until, lambda: bus.health()["subscribed"])
    for i in range(n):  # 100 events/s, far above a flight's rate: the latency of one event, not of a burst
        bus.offer_event({"v": 1, "type": "fault", "t_s": i * 0.01, "fault": "bench", "detail": "x" * 80,
                         "bench_t_wall": time.time()})
        await asyncio.sleep(0.01)
    await asyncio.sleep(0.5)
    done.set()
    await task
    got = finish(sub)
    lat_ms = [x * 1e3 for x in got["lat"]]
    return {"events": n, "received": got["n"], "p50_ms": pct(lat_ms, 0.5), "p99_ms": pct(lat_ms, 0.99),
            "max_ms": max(lat_ms) if lat_ms else math.nan}


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


async def wrench_loop(bus: Bus | None, seconds: float, hz: float) -> tuple[int, float]:
    """The daemon's side at ``hz``: one estimate per period offered (or nothing without a bus)."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    c0 = cpu_s()
    k = 0
    while loop.time() - t0 < seconds:
        k += 1
        t = k / hz
        if bus is not None:
            bus.offer_wrench(t, (0.1 * math.sin(t), 0.2, -0.3), (0.01, 0.02, 0.003))
        nxt = t0 + k / hz
        await asyncio.sleep(max(0.0, nxt - loop.time()))
    return k, cpu_s() - c0


async def bench_wrench(seconds: float, hz: float) -> list[dict[str, Any]]:
    rows = []
    _, base_cpu = await wrench_loop(None, seconds, hz)
    for enc in (WrenchEncoding.JSON, WrenchEncoding.COMPACT):
        port = free_port()
        sub = start_subscriber(port, "companion/bench/wrench", seconds + 3.0)
        bus = Bus(settings(port, hz, enc), "bench", journal_path=None, start_seq=0, status_fn=dict,
                  contacts_fn=dict)
        done = asyncio.Event()
        task = asyncio.create_task(bus.run(done))
        await asyncio.to_thread(wait_until, lambda b=bus: b.session is not None)
        await asyncio.sleep(0.5)  # the route to the subscriber is up
        n, cpu = await wrench_loop(bus, seconds, hz)
        done.set()
        await task
        got = finish(sub)
        size = len(encode_wrench(1.234, (0.1, 0.2, -0.3), (0.01, 0.02, 0.003), enc))
        rows.append({"encoding": enc.value, "payload_bytes": size, "sent": bus.stats.wrench_published,
                     "received": got["n"], "payload_bytes_per_s": got["bytes"] / seconds,
                     "cpu_percent": 100.0 * cpu / seconds,
                     "cpu_percent_over_no_bus": 100.0 * (cpu - base_cpu) / seconds,
                     "offered": n})
    return rows


async def bench_latency(window_s: float, tmp: Path) -> dict[str, Any]:
    """bench_daemon's IMU → setpoint run, with ``[zenoh]`` overrides added to its configuration."""
    import companion.config.service as service

    sys.path.insert(0, BENCH_DIR)
    import bench_daemon

    real = service.load_service_config
    out: dict[str, Any] = {}
    port = free_port()
    cases: list[tuple[str, list[str]]] = [
        ("no zenoh", []),
        ("zenoh absent", ["zenoh.enabled=true", f'zenoh.connect=["tcp/127.0.0.1:{free_port()}"]',
                          "zenoh.wrench_hz=250"]),
        ("zenoh subscribed, wrench 250 Hz", ["zenoh.enabled=true", f'zenoh.connect=["tcp/127.0.0.1:{port}"]',
                                            "zenoh.wrench_hz=250"]),
    ]
    for name, extra in cases:
        sub = start_subscriber(port, "companion/**", window_s + 8.0) if "subscribed" in name else None

        def patched(path: Any, overrides: Any = (), _extra: list[str] = extra) -> Any:
            return real(path, [*overrides, *_extra])

        service.load_service_config = patched
        try:
            r = await bench_daemon.run_daemon_latency(250.0, window_s, tmp, 1)
        finally:
            service.load_service_config = real
        if sub is not None:
            got = finish(sub)
            r["subscriber_samples"] = got["n"]
        out[name] = {k: r[k] for k in ("imu_to_setpoint_sent_ms", "imu_to_setpoint_received_ms",
                                       "daemon_cpu_fraction", "setpoints_from_window")}
        out[name]["subscriber_samples"] = r.get("subscriber_samples")
    return out


async def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--events", type=int, default=500)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--hz", type=float, default=250.0)
    ap.add_argument("--latency", action="store_true", help="also the daemon's IMU -> setpoint latency")
    ap.add_argument("--window", type=float, default=10.0)
    a = ap.parse_args()
    print("events:", json.dumps(await bench_events(a.events)))
    for row in await bench_wrench(a.seconds, a.hz):
        print("wrench:", json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}))
    if a.latency:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            for name, r in (await bench_latency(a.window, Path(tmp))).items():
                print(f"latency {name}:", json.dumps(r, default=lambda x: round(x, 3)))
    print(f"({os.cpu_count()} CPUs, Python {sys.version.split()[0]})")


if __name__ == "__main__":
    asyncio.run(main())
