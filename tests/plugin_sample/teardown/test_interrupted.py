"""Interrupted (Ctrl-C, SIGINT to pytest) while two vehicles fly: both ended and reaped."""

import os
import time
from pathlib import Path

RECORD = Path(os.environ.get("SIM_TEARDOWN_RECORD", "teardown-record.txt"))


def test_interrupted_mid_flight(sim_vehicle_factory):
    vs = [sim_vehicle_factory(autopilot="ardupilot", speed=20, realistic=False, tlog=False) for _ in range(2)]
    with RECORD.open("a") as f:
        for v in vs:
            f.write(f"interrupt {v.pid} {v.port}\n")
    (RECORD.parent / "interrupt-ready").write_text("ready")  # the outer test now sends SIGINT
    time.sleep(60)
