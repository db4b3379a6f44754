"""pytest-timeout's thread method ends the whole pytest process with os._exit: no teardown runs.
The simulator still goes (it dies with its parent, PR_SET_PDEATHSIG)."""

import os
import time
from pathlib import Path

import pytest

RECORD = Path(os.environ.get("SIM_TEARDOWN_RECORD", "teardown-record.txt"))


@pytest.mark.timeout(1.0, method="thread", func_only=True)
def test_runner_killed_mid_flight(sim_vehicle):
    with RECORD.open("a") as f:
        f.write(f"killed {sim_vehicle.pid} {sim_vehicle.port}\n")
    time.sleep(30)
