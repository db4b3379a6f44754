"""Benchmark the MAVLink simulator: CPU use at 250 Hz real time, the real-time factor with
MAVLink on, and the highest sustained HIGHRES_IMU rate.

Each case runs ``python -m companion.cli sim --mavlink udpin:127.0.0.1:0`` in a child
process; a raw UDP client in this process requests HIGHRES_IMU and counts the frames it
receives (header walk only, no pymavlink decode, so the client is not the bottleneck).
CPU is the child's utime+stime from /proc over the measurement window.

    .venv/bin/python bench/bench_sim_mavlink.py            # all cases (~1.5 min)
    .venv/bin/python bench/bench_sim_mavlink.py --quick    # shorter windows
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import struct
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav

REPO = Path(__file__).resolve().parents[1]
HIGHRES_IMU = 105
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass
class Result:
    case: str
    scenario: str
    speed: float
    imu_request_hz: float
    wall_s: float
    sim_s: float
    real_time_factor: float
    imu_frames: int
    imu_rate_wall_hz: float  # HIGHRES_IMU received per wall second
    imu_rate_sim_hz: float  # per simulated second (from time_usec)
    frames_per_s: float  # all frames received per wall second
    cpu_fraction: float  # child CPU seconds per wall second (1.0 = one core)

    @property
    def sustained(self) -> bool:
        return (self.real_time_factor >= 0.97 * self.speed
                and self.imu_rate_sim_hz >= 0.97 * min(self.imu_request_hz, 1000.0))


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


class Counter(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.transport: asyncio.DatagramTransport | None = None
        self.frames = 0
        self.imu = 0
        self.imu_first: tuple[float, int] | None = None  # (wall, time_usec)
        self.imu_last: tuple[float, int] | None = None
        self.first_imu = asyncio.Event()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        now = time.monotonic()
        i, n = 0, len(data)
        while i + 12 <= n and data[i] == 0xFD:
            plen, flags = data[i + 1], data[i + 2]
            size = 12 + plen + (13 if flags & 1 else 0)
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            self.frames += 1
            if msgid == HIGHRES_IMU:
                self.imu += 1
                payload = data[i + 10 : i + 10 + plen] + bytes(8)
                t_us = struct.unpack_from("<Q", payload)[0]
                if self.imu_first is None:
                    self.imu_first = (now, t_us)
                    self.first_imu.set()
                self.imu_last = (now, t_us)
            i += size


async def run_case(case: str, scenario: str, speed: float, imu_hz: float, window_s: float) -> Result:
    duration = max(2.0, speed * (window_s + 2.0))
    args = [sys.executable, "-m", "companion.cli", "sim", "--scenario", scenario, "--mavlink", "udpin:127.0.0.1:0",
            "--speed", repr(speed), "--duration", repr(duration)]
    proc = await asyncio.create_subprocess_exec(*args, cwd=REPO, stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.DEVNULL)
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(180):
            line = (await proc.stdout.readline()).decode()
        m = re.search(r"ready \S+:(\d+) ", line)
        if not m:
            raise RuntimeError(f"simulator did not start: {line!r}")
        port = int(m.group(1))
        loop = asyncio.get_running_loop()
        transport, counter = await loop.create_datagram_endpoint(Counter, local_addr=("127.0.0.1", 0),
                                                                 remote_addr=("127.0.0.1", port))
        p = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        transport.sendto(p.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(p))
        transport.sendto(p.command_long_encode(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, HIGHRES_IMU,
                                               1e6 / imu_hz, 0, 0, 0, 0, 0).pack(p))
        async with asyncio.timeout(30):
            await counter.first_imu.wait()
        # measure over the window, starting after one wall second of warm-up
        await asyncio.sleep(1.0)
        f0, i0, c0, w0 = counter.frames, counter.imu, cpu_seconds(proc.pid), time.monotonic()
        t0_us = counter.imu_last[1] if counter.imu_last else 0
        await asyncio.sleep(window_s)
        f1, i1, c1, w1 = counter.frames, counter.imu, cpu_seconds(proc.pid), time.monotonic()
        t1_us = counter.imu_last[1] if counter.imu_last else 0
        transport.close()
    finally:
        if proc.returncode is None:
            proc.send_signal(signal.SIGINT)
            async with asyncio.timeout(30):
                await proc.wait()
    wall = w1 - w0
    sim_s = (t1_us - t0_us) * 1e-6
    return Result(case=case, scenario=scenario, speed=speed, imu_request_hz=imu_hz, wall_s=wall, sim_s=sim_s,
                  real_time_factor=sim_s / wall, imu_frames=i1 - i0, imu_rate_wall_hz=(i1 - i0) / wall,
                  imu_rate_sim_hz=(i1 - i0) / sim_s if sim_s > 0 else 0.0, frames_per_s=(f1 - f0) / wall,
                  cpu_fraction=(c1 - c0) / wall)


async def main_async(quick: bool) -> list[Result]:
    window = 4.0 if quick else 8.0
    results = [await run_case("cpu@250Hz-realtime", "ground", 1.0, 250.0, window)]
    # highest sustained HIGHRES_IMU rate: 1 kHz IMU (hover scenario), faster and faster
    for speed in (1.0, 2.0, 4.0, 8.0, 12.0, 16.0, 20.0, 24.0):
        r = await run_case(f"imu1k@{speed:g}x", "hover", speed, 1000.0, window / 2)
        results.append(r)
        if not r.sustained:
            break
    # flat out: the real-time factor with MAVLink on (PX4 default streams + HIGHRES_IMU at the IMU rate)
    results.append(await run_case("flat-out ground", "ground", 1e6, 250.0, window / 2))
    results.append(await run_case("flat-out hover", "hover", 1e6, 1000.0, window / 2))
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter measurement windows")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    results = asyncio.run(main_async(args.quick))
    print(f"{'case':<20} {'speed':>7} {'RTF':>7} {'IMU/s wall':>11} {'IMU/s sim':>10} {'frames/s':>9} "
          f"{'CPU':>6} sustained")
    for r in results:
        speed = "max" if r.speed >= 1e5 else f"{r.speed:g}x"
        print(f"{r.case:<20} {speed:>7} {r.real_time_factor:>7.2f} {r.imu_rate_wall_hz:>11.0f} "
              f"{r.imu_rate_sim_hz:>10.1f} {r.frames_per_s:>9.0f} {r.cpu_fraction * 100:>5.0f}% "
              f"{'yes' if r.sustained else 'no'}")
    best = max((r for r in results if r.sustained and r.case.startswith("imu1k")), key=lambda r: r.imu_rate_wall_hz,
               default=None)
    if best is not None:
        print(f"highest sustained HIGHRES_IMU rate: {best.imu_rate_wall_hz:.0f} msg/s (wall), "
              f"1 kHz IMU at {best.speed:g}x")
    if args.json:
        args.json.write_text(json.dumps([asdict(r) | {"sustained": r.sustained} for r in results], indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
