"""The daemon's own process stalled or starved while it flies the simulator: a 200 ms blocking call in its
event loop, and CPU starvation (its loop's thread pinned to one core with busy processes beside it).

Asserted: the lag is reported (a ``loop_stall`` fault event and ``status.stats``), the watchdog acts (input
queued during the stall is stale: reflexes inhibited and control handed back on its first sample, before
COM_OF_LOSS_T, not by the autopilot's failsafe), no setpoint built from stale input is sent afterwards, and
the gaps between setpoints on the wire (timed by a relay process between the simulator and the daemon)
are bounded and match what the daemon reports.
"""

from __future__ import annotations

import asyncio
import bisect
import itertools
import json
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from companion.runtime.app import LOOP_LAG_PERIOD_S, Authority, Daemon
from sim.harness import REPO, Child
from tests.integration.daemon_support import Watcher, is_, start_daemon, stop_daemon
from tests.integration.sim_mavlink_support import SimProcess
from tests.reliability.harness import until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180), pytest.mark.xdist_group("live-daemon")]

STALL_S = 0.2
COM_OF_LOSS_T_S = 1.0  # the simulated PX4's offboard-loss timeout
STALE_TIMEOUT_S = 0.1  # streams.stale_timeout_s (configs/companion/sim.toml)
AGE_MARGIN_S = 0.03  # between the daemon's freshness check and the send, on a loaded machine
HOGS = 3
# under sustained starvation the daemon's input lag is relative to the stream's pace and forgets a backlog at
# INPUT_LAG_SLACK (10 %) of the vehicle's time: a queue that grows over more than a second is judged only in
# part (docs/RELIABILITY.md, D5). What is asserted there: the age stays within twice the stale timeout
STARVED_AGE_S = 2 * STALE_TIMEOUT_S + AGE_MARGIN_S


@dataclass
class Wire:
    setpoints_t: list[float]  # time.monotonic() each SET_ATTITUDE_TARGET passed the relay
    imu_t_us: list[int]  # each HIGHRES_IMU's time_usec ...
    imu_passed: list[float]  # ... and when it passed the relay

    def max_gap_s(self, t0: float, t1: float) -> float:
        ts = [t for t in self.setpoints_t if t0 <= t <= t1]
        return max((b - a for a, b in itertools.pairwise(ts)), default=0.0)

    def sample_passed(self, t_s: float) -> float:
        """When the IMU sample of vehicle time ``t_s`` left the simulator (passed the relay)."""
        i = bisect.bisect_left(self.imu_t_us, round(t_s * 1e6) - 500)
        assert i < len(self.imu_t_us) and abs(self.imu_t_us[i] - t_s * 1e6) <= 500, t_s
        return self.imu_passed[i]


class Relay(Child):
    def __init__(self, tmp_path: Path, daemon_port: int) -> None:
        self.out = tmp_path / "wire.json"
        super().__init__("relay", [sys.executable, "-m", "tests.reliability.udp_relay", str(daemon_port),
                                   str(self.out)], tmp_path / "relay.log", cwd=REPO)

    async def port(self) -> int:
        return int((await self.await_line(lambda s: s.startswith("relay-ready"), 30.0)).split()[1])

    async def finish(self) -> Wire:
        await self.astop(signal.SIGTERM)
        d = json.loads(self.out.read_text())
        imu = sorted((int(t), float(p)) for t, p in d["imu"])
        return Wire(d["setpoints_t"], [t for t, _ in imu], [p for _, p in imu])


def setpoint_ages_s(w: Watcher, wire: Wire, after: float) -> list[float]:
    """For each setpoint the daemon sent after ``after`` (monotonic): how long after its IMU sample left
    the simulator it was sent (resends included: the age of the sample they were built from)."""
    return [sent - wire.sample_passed(cmd.t_s) for cmd, sent in w.setpoints if sent >= after]


def hold_times(log_path: Path) -> list[float]:
    return [float(line.split("t=")[1].split()[0]) for line in log_path.read_text().splitlines()
            if "mode offboard -> hold" in line]


async def fly_wall(tmp_path: Path, duration_s: float) -> tuple[Daemon, Watcher, asyncio.Task[int], Relay, SimProcess]:
    d, w, task, port = await start_daemon(tmp_path, "control.settle_time_s=30.0")
    relay = Relay(tmp_path, port)
    relay.launch()
    sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{await relay.port()}", scenario="wall",
                     extra=["--duration", f"{duration_s:g}"])
    return d, w, task, relay, sim


def test_a_200ms_blocking_call_in_the_loop_is_reported_and_nothing_stale_is_sent(tmp_path: Path) -> None:
    out: dict[str, Any] = {}

    async def body() -> None:
        d, w, task, relay, sim = await fly_wall(tmp_path, 6.5)
        try:
            async with sim:
                # GIVEN the companion flying the stop reflex's hold (OFFBOARD)
                await w.wait(is_("reflex"), 60.0)
                # (and the stream's pace measured: input is judged against it)
                await until(lambda: d.authority is Authority.COMPANION and d._t() >= 4.0 and d._pace is not None,
                            30.0)
                # WHEN a call blocks the daemon's event loop for 200 ms (scheduled like any callback)
                out["t_v"] = d._t()
                out["t0"] = time.monotonic()
                before = {id(e) for e in w.events}  # a loaded machine may have stalled the loop already
                asyncio.get_running_loop().call_soon(time.sleep, STALL_S)
                out["stall"] = await w.wait(lambda e: is_("fault", fault="loop_stall")(e) and id(e) not in before,
                                            10.0)
                out["status"] = d.status()
                assert await sim.wait(60.0) == 0
        finally:
            rc = await stop_daemon(d, task)
            out["wire"] = await relay.finish()
        assert rc == 0
        out["d"], out["w"] = d, w

    asyncio.run(body())
    d, w, wire, t0, t_v = out["d"], out["w"], out["wire"], out["t0"], out["t_v"]
    stats = out["status"]["stats"]
    # THEN the lag is reported: an event naming it and the status' measured figures
    assert "ms late" in out["stall"]["detail"]
    # (the lag monitor wakes every LOOP_LAG_PERIOD_S: a stall that began within a period shows that much less)
    assert (STALL_S - LOOP_LAG_PERIOD_S - 0.005) * 1e3 <= stats["loop_lag_max_ms"] <= (STALL_S + 0.3) * 1e3, stats
    assert stats["loop_stalls"] >= 1 and stats["input_lag_max_ms"] >= 0.5 * STALL_S * 1e3, stats
    # AND the watchdog acts as the loop wakes: inhibited (on the first queued sample, "... ms late", or by the
    # wall-clock IMU watchdog if its timer runs first), control handed back before COM_OF_LOSS_T
    stale = [e for e in w.of("fault", fault="stale_input") if t_v <= e["t_s"] <= t_v + STALL_S + 0.05]
    assert stale, w.of("fault")
    holds = [t for t in hold_times(tmp_path / "sim.log") if t >= t_v]
    assert holds and holds[0] - t_v < STALL_S + 0.3, holds
    assert "offboard lost" not in (tmp_path / "sim.log").read_text().lower()
    # AND no setpoint built from stale input is sent after the stall
    ages = setpoint_ages_s(w, wire, t0)
    assert ages and max(ages) <= STALE_TIMEOUT_S + AGE_MARGIN_S, sorted(ages)[-5:]
    # AND the gap on the wire is the stall plus the recovery (25 fresh samples), bounded, and reported
    gap_s = wire.max_gap_s(t0 - 1.0, t0 + 2.0)
    assert STALL_S * 0.9 <= gap_s < COM_OF_LOSS_T_S, gap_s
    reported_s = d.stats.setpoint_gap_max_ms / 1e3
    assert STALL_S * 0.9 <= reported_s <= gap_s + 0.02, (reported_s, gap_s)
    assert [e for e in w.of("fault", fault="input_recovered") if e["t_s"] >= t_v], "no recovery after the stall"
    assert [e for e in w.of("collision") if e["t_s"] >= t_v] == [] and d.stats.unsafe_setpoints == 0
    record(tmp_path, "blocking_call", loop_lag_max_ms=stats["loop_lag_max_ms"],
           input_lag_max_ms=stats["input_lag_max_ms"], wire_gap_ms=gap_s * 1e3, reported_gap_ms=reported_s * 1e3,
           handback_after_ms=(holds[0] - t_v) * 1e3, max_age_after_ms=max(ages) * 1e3)


def hog(cpu: int, log_path: Path) -> Child:
    code = f"import os\nos.sched_setaffinity(0, {{{cpu}}})\nprint('hog-ready', flush=True)\nwhile True:\n    pass\n"
    return Child(f"hog-cpu{cpu}", [sys.executable, "-c", code], log_path)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs os.sched_setaffinity (Linux)")
def test_cpu_starvation_keeps_setpoints_fresh_and_gaps_bounded(tmp_path: Path) -> None:
    out: dict[str, Any] = {}
    cpu = min(os.sched_getaffinity(0))

    async def body() -> None:
        d, w, task, relay, sim = await fly_wall(tmp_path, 7.0)
        hogs = [hog(cpu, tmp_path / f"hog{i}.log") for i in range(HOGS)]
        mask = os.sched_getaffinity(0)
        try:
            async with sim:
                await w.wait(is_("reflex"), 60.0)
                await until(lambda: d.authority is Authority.COMPANION and d._t() >= 3.6, 30.0)
                # WHEN the daemon's loop shares one core with three busy processes for 2 s of flight
                lag0 = len(d.stats.loop_lag_recent_ms)
                out["t_v"], out["t0"] = d._t(), time.monotonic()
                os.sched_setaffinity(0, {cpu})  # this thread: the daemon's event loop
                for h in hogs:
                    h.launch()
                for h in hogs:
                    await h.await_line(lambda s: s == "hog-ready", 30.0)
                await until(lambda: d._t() >= out["t_v"] + 2.0, 30.0)
                for h in hogs:
                    await h.astop(signal.SIGKILL)
                os.sched_setaffinity(0, mask)
                out["t1"] = time.monotonic()
                lags = list(d.stats.loop_lag_recent_ms)[lag0:]
                out["lag_p99_ms"] = sorted(lags)[int(0.99 * (len(lags) - 1))] if lags else 0.0
                out["lag_max_ms"] = max(lags, default=0.0)
                out["status"] = d.status()
                assert await sim.wait(60.0) == 0
        finally:
            for h in hogs:
                await h.astop(signal.SIGKILL)
            os.sched_setaffinity(0, mask)
            rc = await stop_daemon(d, task)
            out["wire"] = await relay.finish()
        assert rc == 0
        out["d"], out["w"] = d, w

    asyncio.run(body())
    d, w, wire, t0, t1 = out["d"], out["w"], out["wire"], out["t0"], out["t1"]
    stats = out["status"]["stats"]
    # THEN the lag is measured and reported in the status (and as loop_stall events when it reaches 50 ms)
    assert out["lag_max_ms"] > 0.0 and stats["loop_lag_max_ms"] >= out["lag_max_ms"] - 1e-3
    assert (stats["loop_stalls"] > 0) == (stats["loop_lag_max_ms"] >= 50.0)
    assert len(w.of("fault", fault="loop_stall")) == min(stats["loop_stalls"], 10) or stats["loop_stalls"] > 10
    # AND nothing built from input older than STARVED_AGE_S is sent, during or after the starvation
    ages = setpoint_ages_s(w, wire, t0)
    assert ages and max(ages) <= STARVED_AGE_S, sorted(ages)[-5:]
    # AND the autopilot never went COM_OF_LOSS_T without a setpoint while the companion flew: the gaps on
    # the wire are bounded, and the daemon's own figure is the longest gap while it flew
    gap_s = wire.max_gap_s(t0 - 0.5, t1 + 0.5)
    assert gap_s < COM_OF_LOSS_T_S, gap_s
    assert d.stats.setpoint_gap_max_ms / 1e3 <= gap_s + 0.02
    assert "offboard lost" not in (tmp_path / "sim.log").read_text().lower()
    # AND whatever the watchdog did (inhibit and hand back, or keep flying), no false collision, nothing unsafe
    assert [e for e in w.of("collision") if e["t_s"] >= out["t_v"]] == []
    assert d.stats.unsafe_setpoints == 0 and d.stats.handler_errors == 0 and d.stats.autopilot_losses == 0
    inhibits = [e for e in w.of("fault", fault="stale_input") if out["t_v"] <= e["t_s"] < out["t_v"] + 2.5]
    record(tmp_path, "cpu_starvation", loop_lag_p99_ms=out["lag_p99_ms"], loop_lag_max_ms=out["lag_max_ms"],
           input_lag_max_ms=stats["input_lag_max_ms"], wire_gap_ms=gap_s * 1e3,
           reported_gap_ms=d.stats.setpoint_gap_max_ms, max_age_ms=max(ages) * 1e3, inhibits=len(inhibits),
           setpoints_during=sum(1 for _, t in w.setpoints if t0 <= t <= t1))


def record(tmp_path: Path, name: str, **figures: Any) -> None:
    """The measured figures, printed (``-s``) and, with COMPANION_RELIABILITY_OUT, written as JSON."""
    line = json.dumps({"test": name, **{k: round(v, 2) if isinstance(v, float) else v for k, v in figures.items()}})
    print(line)
    out_dir = os.environ.get("COMPANION_RELIABILITY_OUT")
    if out_dir:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / f"{name}.json").write_text(line + "\n")
