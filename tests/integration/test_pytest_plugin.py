"""The pytest plugin as another project uses it: the sample project under tests/plugin_sample
(its own package and tests, knowing only the plugin's fixtures) run by pytest in a subprocess.

* the sample's MAVSDK and pymavlink tests pass (both autopilots, realistic timing, a swarm, the
  companion daemon, a signed link);
* a deliberately failing sample shows the simulator's log and the truth summary in the report;
* many fixture uses that pass, fail, time out or error, an interrupted session and a pytest
  process ended by pytest-timeout's thread method leave no child process and no open port
  (SIM_TEARDOWN_USES, default 16: four of each kind; 100 for the full count).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.harness import REPO, port_in_use

pytestmark = [pytest.mark.integration]

SAMPLE = REPO / "tests" / "plugin_sample"
USES = int(os.environ.get("SIM_TEARDOWN_USES", "16"))


def pytest_cmd(*args: str) -> list[str]:
    # -p: the plugin also without the installed entry point (both at once are one registration)
    return [sys.executable, "-m", "pytest", "-p", "sim.pytest_plugin", "-p", "no:cacheprovider", *args]


def interactive_pytest_cmd(*args: str) -> list[str]:
    """:func:`pytest_cmd` with SIGINT at Python's default, as in a terminal where Ctrl-C reaches it: a suite run
    as a background job of a non-interactive shell (``cmd &``, nohup) has SIGINT ignored, and an ignored
    signal stays ignored in every child."""
    return [sys.executable, "-c",
            "import signal, sys, runpy; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "sys.argv = ['pytest'] + sys.argv[1:]; runpy.run_module('pytest', run_name='__main__')",
            *pytest_cmd(*args)[3:]]


def run_sample(*args: str, timeout_s: float, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    e = dict(os.environ, **(env or {}))
    e.pop("PYTEST_ADDOPTS", None)
    return subprocess.run(pytest_cmd(*args), cwd=SAMPLE, env=e, capture_output=True, text=True, timeout=timeout_s)


def alive(pid: int) -> bool:
    """The process exists and is not a zombie (Linux /proc)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(") ", 1)[1][:1]
    except (OSError, IndexError):
        return False
    return state != "Z"


def recorded(record: Path) -> list[tuple[str, int, int]]:
    out = []
    for line in record.read_text().splitlines():
        kind, pid, port = line.split()
        out.append((kind, int(pid), int(port)))
    return out


def assert_nothing_left(record: Path, n_expected: int, grace_s: float = 0.0) -> None:
    uses = recorded(record)
    assert len(uses) == n_expected
    assert len({pid for _, pid, _ in uses}) == n_expected
    deadline = time.monotonic() + grace_s  # a killed parent's children are reaped by init, not at once
    for kind, pid, port in uses:
        while (alive(pid) or port_in_use(port)) and time.monotonic() < deadline:
            time.sleep(0.05)  # polling the kernel's process table
        assert not alive(pid), f"{kind} use: simulator pid {pid} still alive"
        assert not port_in_use(port), f"{kind} use: port {port} still open"


@pytest.mark.timeout(240)
def test_sample_project_passes() -> None:
    # GIVEN a project whose tests know only the plugin's fixtures WHEN pytest runs them THEN they pass
    r = run_sample("-q", "tests", "--durations=0", timeout_s=230)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
    assert "6 passed" in r.stdout, r.stdout[-3000:]


@pytest.mark.timeout(120)
def test_failing_sample_reports_the_log_and_the_truth() -> None:
    r = run_sample("-q", "--sim-speed", "4", "failing", timeout_s=110)
    out = r.stdout
    assert r.returncode == 1, out[-3000:]
    assert "deliberately wrong" in out
    assert "ardupilot personality on udpin:127.0.0.1:" in out and "speed 4x" in out  # --sim-speed applied
    # THEN the report carries the simulator's log tail and its truth summary
    assert "sim_vehicle ardupilot sysid 1: log tail" in out
    assert "sim_vehicle ardupilot sysid 1: truth summary" in out
    assert "max altitude" in out and "contacts:" in out and "external force" in out


@pytest.mark.timeout(300)
def test_teardown_leaves_no_process_and_no_port(tmp_path: Path) -> None:
    # GIVEN USES fixture uses cycling through pass, fail, timeout and error
    record = tmp_path / "record.txt"
    env = {"SIM_TEARDOWN_USES": str(USES), "SIM_TEARDOWN_RECORD": str(record)}
    r = run_sample("-q", "teardown/test_teardown_cycle.py", timeout_s=60 + 4.0 * USES, env=env)
    out = r.stdout
    # THEN each use ended as planned, and before every next use nothing was left (the autouse check)
    kinds = [k for k, _, _ in recorded(record)]
    assert r.returncode == 1, out[-3000:]
    n_fail = sum(k in ("fail", "timeout", "error") for k in kinds)
    assert f"{n_fail} failed" in out and f"{USES - n_fail + 1} passed" in out, out[-3000:]
    assert "Timeout" in out
    assert_nothing_left(record, USES)

    # WHEN a session is interrupted (SIGINT, as Ctrl-C) while two vehicles fly
    record2 = tmp_path / "record2.txt"
    ready = tmp_path / "interrupt-ready"
    e = dict(os.environ, SIM_TEARDOWN_RECORD=str(record2))
    e.pop("PYTEST_ADDOPTS", None)
    p = subprocess.Popen(interactive_pytest_cmd("-q", "teardown/test_interrupted.py"), cwd=SAMPLE, env=e,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            assert p.poll() is None and time.monotonic() < deadline, "the interrupted sample never got ready"
            time.sleep(0.1)  # polling a file another process writes
        p.send_signal(signal.SIGINT)
        out2, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    # THEN pytest reports the interruption and both simulators are gone, their ports free
    assert p.returncode == 2, out2[-3000:]
    assert "KeyboardInterrupt" in out2
    assert_nothing_left(record2, 2)

    # WHEN pytest-timeout's thread method ends the pytest process itself (os._exit: no teardown at all)
    record3 = tmp_path / "record3.txt"
    r = run_sample("-q", "teardown/test_killed_runner.py", timeout_s=60, env={"SIM_TEARDOWN_RECORD": str(record3)})
    # THEN the simulator died with it (PR_SET_PDEATHSIG)
    assert r.returncode == 1 and "Timeout" in r.stdout + r.stderr, (r.stdout + r.stderr)[-3000:]
    assert_nothing_left(record3, 1, grace_s=5.0)
