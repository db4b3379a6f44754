"""What the pytest plugin costs (docs/PERFORMANCE.md, "pytest plugin").

1. Fixture set-up to the first HEARTBEAT: ``SimVehicleFactory.start()`` (the simulator as a child
   process, up to its ready line) and then a pymavlink peer's first HEARTBEAT from the vehicle;
   ``--repeat`` times, both autopilots.
2. A full take-off / land MAVSDK test at ``--speed 4``: the sample project's
   ``tests/plugin_sample/tests/test_mavsdk_flight.py`` run by pytest in a subprocess (what a user
   sees: pytest's start-up, the fixture, MAVSDK connect, arm (ArduPilot: retried through its
   33 s warm-up), take-off to 1.5 m, land, disarm, teardown), for PX4 and ArduPilot with realistic
   timing and ArduPilot with ``--sim-fast``; the test's own time from junit XML.

    .venv/bin/python bench/bench_pytest_plugin.py [--repeat 5]

About 90 s on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mav

from sim.harness import REPO, url_port
from sim.pytest_plugin import SimVehicleFactory

SAMPLE = REPO / "tests" / "plugin_sample"


def first_heartbeat_s(port: int, timeout_s: float = 10.0) -> float:
    """Seconds from our first datagram to the vehicle's HEARTBEAT (component 1)."""
    m = mav.MAVLink(None, srcSystem=250, srcComponent=190)
    m.robust_parsing = True
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.settimeout(0.2)
        t0 = time.monotonic()
        s.sendto(m.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(m),
                 ("127.0.0.1", port))
        while time.monotonic() - t0 < timeout_s:
            try:
                data = s.recv(65536)
            except TimeoutError:
                continue
            for msg in m.parse_buffer(data) or []:
                if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                    return time.monotonic() - t0
    raise TimeoutError("no HEARTBEAT")


def bench_setup(repeat: int, workdir: Path) -> list[str]:
    rows = []
    for autopilot in ("px4", "ardupilot"):
        ready, hb = [], []
        for i in range(repeat):
            f = SimVehicleFactory(workdir / f"setup-{autopilot}-{i}", {})
            try:
                t0 = time.monotonic()
                v = f.start(autopilot=autopilot, speed=4.0)
                t_ready = time.monotonic() - t0
                t_hb = first_heartbeat_s(url_port(v.url))
                ready.append(t_ready)
                hb.append(t_ready + t_hb)
            finally:
                f.close()
        rows.append(f"| set-up to first HEARTBEAT, {autopilot} | {statistics.median(hb):.2f} s median "
                    f"({min(hb):.2f}-{max(hb):.2f}); of which to the ready line {statistics.median(ready):.2f} s |")
    return rows


def bench_flight(workdir: Path) -> list[str]:
    rows = []
    for test_id, extra in (("ardupilot", []), ("px4", []), ("ardupilot", ["--sim-fast"])):
        xml = workdir / f"flight-{test_id}-{len(extra)}.xml"
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={xml}",
               f"tests/test_mavsdk_flight.py::test_takeoff_and_land[{test_id}]", *extra]
        t0 = time.monotonic()
        r = subprocess.run(cmd, cwd=SAMPLE, capture_output=True, text=True, timeout=300)
        wall = time.monotonic() - t0
        if r.returncode != 0:
            raise RuntimeError(r.stdout[-3000:])
        case = ET.parse(xml).getroot().find(".//testcase")
        assert case is not None
        timing = "fast (--sim-fast)" if extra else "realistic"
        rows.append(f"| MAVSDK take-off 1.5 m / land test, {test_id}, {timing}, --speed 4 | "
                    f"{float(case.get('time', 'nan')):.1f} s the test (set-up, flight, teardown); "
                    f"{wall:.1f} s the whole pytest run |")
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, "
          f"Python {platform.python_version()}; load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as d:
        rows = bench_setup(args.repeat, Path(d)) + bench_flight(Path(d))
    print("| case | result |\n|---|---|")
    for r in rows:
        print(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
