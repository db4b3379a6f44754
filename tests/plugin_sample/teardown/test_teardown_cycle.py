"""Many uses of the fixture that pass, fail and time out: none leaves a child process or a port.

SIM_TEARDOWN_USES (default 16: four of each kind) uses; each records its simulator's PID and port in
SIM_TEARDOWN_RECORD for the outer test to check after this run has exited."""

import os
import time
from pathlib import Path

import pytest

from sim.harness import child_pids, port_in_use

N = int(os.environ.get("SIM_TEARDOWN_USES", "16"))
RECORD = Path(os.environ.get("SIM_TEARDOWN_RECORD", "teardown-record.txt"))
KINDS = ("pass", "fail", "timeout", "error")


@pytest.fixture(autouse=True)
def nothing_left_over():
    # every earlier use has been ended and reaped: no child, and its port is free again
    assert child_pids() == []
    for line in RECORD.read_text().splitlines() if RECORD.exists() else []:
        _, _, port = line.split()
        assert not port_in_use(int(port)), f"port {port} still open"
    yield


def _cases():
    for i in range(N):
        kind = KINDS[i % len(KINDS)]
        marks = [pytest.mark.timeout(0.5, method="signal", func_only=True)] if kind == "timeout" else []
        yield pytest.param(i, kind, marks=marks, id=f"{i}-{kind}")


@pytest.mark.sim_vehicle(autopilot="ardupilot", realistic=False, tlog=False)  # streams nothing unasked: cheap
@pytest.mark.parametrize(("i", "kind"), list(_cases()))
def test_use(i, kind, sim_vehicle):
    with RECORD.open("a") as f:
        f.write(f"{kind} {sim_vehicle.pid} {sim_vehicle.port}\n")
    assert sim_vehicle.running
    if kind == "fail":
        pytest.fail("deliberate failure")
    elif kind == "timeout":
        time.sleep(30)  # pytest-timeout (signal) ends this after 0.5 s
    elif kind == "error":
        raise RuntimeError("deliberate error")


def test_zz_none_left():
    assert child_pids() == []
