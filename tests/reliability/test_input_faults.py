"""Sensor and autopilot faults, each put on the simulated autopilot's own streams (``companion sim
--fault``), against a real Daemon: reflexes inhibited within 3 IMU periods with a fault event,
control handed back before COM_OF_LOSS_T, recovery when the data returns, no false collision."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest

from tests.integration.daemon_support import Watcher, is_, start_daemon, stop_daemon
from tests.integration.sim_mavlink_support import SimProcess
from tests.reliability.harness import until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180),
              # one live flight at a time: sim + daemon in real time are timing-sensitive on a 2-core machine
              pytest.mark.xdist_group("live-daemon")]

IMU_PERIOD_S = 0.004  # force-step-noisy: ICM-42688 at 250 Hz
# (fault, start, duration, fault kind the daemon must report, latest report time after the start)
FAULTS: list[tuple[str, float, float, str, float]] = [
    ("imu_dropout", 1.0, 0.05, "stale_input", 0.05 + 2 * IMU_PERIOD_S),  # seen when the stream resumes
    ("imu_dropout", 1.5, 0.5, "stale_input", 0.13),  # the wall-clock watchdog (stale_timeout_s 0.1 s) in the gap
    ("imu_stuck", 2.5, 1.0, "stuck_input", 100 * IMU_PERIOD_S + 0.02),  # 100 equal samples, PX4's rule
    ("imu_nan", 4.0, 0.3, "bad_input", 3 * IMU_PERIOD_S + 1e-3),
    ("imu_implausible", 4.8, 0.3, "bad_input", 3 * IMU_PERIOD_S + 1e-3),
    ("quat_nonunit", 5.6, 0.3, "bad_input", 3 * IMU_PERIOD_S + 1e-3),  # ATTITUDE_QUATERNION at the IMU rate
]
BENIGN = [("imu_duplicate", 6.5, 0.5), ("imu_out_of_order", 7.5, 0.5)]


def faults_between(w: Watcher, t0: float, t1: float) -> list[dict[str, Any]]:
    return [e for e in w.events if e.get("type") == "fault" and t0 <= (e.get("t_s") or 0.0) < t1]


def test_stream_faults_inhibit_report_and_recover(tmp_path: Path) -> None:
    async def body() -> None:
        d, w, task, port = await start_daemon(tmp_path)
        spec = [f"{k}@{t:g}:{dur:g}" for k, t, dur, _, _ in FAULTS] + [f"{k}@{t:g}:{dur:g}" for k, t, dur in BENIGN]
        sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{port}", scenario="force-step-noisy",
                         extra=["--duration", "8.5", *[a for f in spec for a in ("--fault", f)]])
        try:
            async with sim:
                assert await sim.wait(60.0) == 0
        finally:
            rc = await stop_daemon(d, task)
        assert rc == 0
        for kind, t0, dur, reported, within in FAULTS:
            # THEN each fault is reported, promptly, as what it is
            got = [e for e in faults_between(w, t0 - 0.01, t0 + dur + 0.2) if e["fault"] == reported]
            assert got, (kind, faults_between(w, t0 - 0.01, t0 + dur + 0.2))
            assert got[0]["t_s"] - t0 <= within, (kind, got[0])
            # AND the input recovers once the data is good again
            # (the recovery that follows this report: a loaded machine can stall the daemon's loop, which is
            # stale input of its own, inhibited and recovered from)
            rec = [e for e in faults_between(w, got[0]["t_s"], t0 + dur + 0.5) if e["fault"] == "input_recovered"]
            assert rec and rec[0]["t_s"] >= t0 + dur - 1e-6, (kind, rec)
        for kind, t0, dur in BENIGN:
            # duplicates and reordering are refused sample by sample (counted) without inhibiting
            assert [e for e in faults_between(w, t0, t0 + dur) if e["fault"] != "input_recovered"] == [], kind
        rejected = {k: v for k, v in d.decoder.counters.as_dict().items() if k.startswith("rejected.HIGHRES_IMU")}
        assert sum(rejected.values()) > 100, rejected
        # no false collision, no reflex, and every setpoint built on fresh data
        assert w.of("collision") == [] and w.of("reflex") == []
        assert w.stale_sends == 0
        assert d.stats.handler_errors == 0 and d.stats.unsafe_setpoints == 0

    asyncio.run(body())


def test_imu_dropout_during_a_reflex_hands_control_back_at_once(tmp_path: Path) -> None:
    async def body() -> None:
        d, w, task, port = await start_daemon(tmp_path, "control.settle_time_s=30.0")
        # GIVEN the wall with a stop reflex that holds the vehicle, WHEN the IMU stops for 0.5 s during it
        sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{port}", scenario="wall",
                         extra=["--duration", "6", "--fault", "imu_dropout@4.5:0.5"])
        try:
            async with sim:
                await w.wait(is_("reflex"), 60.0)
                assert await sim.wait(60.0) == 0
        finally:
            rc = await stop_daemon(d, task)
        assert rc == 0
        # THEN the daemon reports it and hands control back well before COM_OF_LOSS_T (1 s)
        stale = [e for e in w.of("fault", fault="stale_input") if e["t_s"] >= 4.49]
        assert stale and stale[0]["t_s"] < 4.5 + 0.13, w.of("fault")  # streams.stale_timeout_s = 0.1 s
        log = (tmp_path / "sim.log").read_text()
        t_hold = [float(line.split("t=")[1].split()[0]) for line in log.splitlines() if "mode offboard -> hold" in line]
        assert t_hold and 4.5 <= t_hold[0] < 4.5 + 0.3, t_hold
        assert "offboard lost" not in log.lower()  # handed back, not the autopilot's failsafe
        assert w.stale_sends == 0

    asyncio.run(body())


DROPOUT_T0_S = 4.5  # wall: the stop reflex (from ~3.3 s) holds the vehicle in OFFBOARD; settle_time_s keeps it there
HANDBACK_WITHIN_S = 0.3  # COM_OF_LOSS_T is 1 s in the simulated PX4


@pytest.mark.parametrize("dropout_s", [5.0, None], ids=["5s", "for-good"])
def test_long_and_permanent_imu_dropout_during_a_reflex(tmp_path: Path, dropout_s: float | None) -> None:
    """The IMU stream stops for 5 s / for good while the companion flies a reflex's hold; every other
    stream (HEARTBEAT, attitude, position, outputs) goes on."""
    fault = f"imu_dropout@{DROPOUT_T0_S:g}" + (f":{dropout_s:g}" if dropout_s is not None else "")
    duration_s = DROPOUT_T0_S + (dropout_s + 1.5 if dropout_s is not None else 3.0)
    t_check_s = duration_s - 0.5  # the daemon's state looked at while the simulator still flies
    sent_at_fault = -1
    status: dict[str, Any] = {}

    async def body() -> None:
        nonlocal sent_at_fault, status
        d, w, task, port = await start_daemon(tmp_path, "control.settle_time_s=30.0")
        sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{port}", scenario="wall",
                         extra=["--duration", f"{duration_s:g}", "--fault", fault])
        try:
            async with sim:
                await w.wait(is_("reflex"), 60.0)
                await w.wait(lambda e: is_("fault", fault="stale_input")(e) and e["t_s"] >= DROPOUT_T0_S - 0.01,
                             60.0)
                sent_at_fault = len(w.setpoints)
                # the vehicle's clock still advances (ATTITUDE_QUATERNION, LOCAL_POSITION_NED, HEARTBEAT)
                await until(lambda: d._t() >= t_check_s, 60.0)
                status = d.status()
                assert not task.done()  # the daemon keeps running whatever the input did
                assert await sim.wait(60.0) == 0
        finally:
            rc = await stop_daemon(d, task)
        assert rc == 0
        faults = [e for e in w.of("fault") if DROPOUT_T0_S - 0.01 <= e["t_s"] < t_check_s]
        # THEN inhibited with a fault event (the wall-clock watchdog: streams.stale_timeout_s 0.1 s) ...
        assert faults and faults[0]["fault"] == "stale_input" and faults[0]["t_s"] < DROPOUT_T0_S + 0.13, faults
        # ... control handed back to the autopilot's hold well before COM_OF_LOSS_T (not its failsafe)
        log = (tmp_path / "sim.log").read_text()
        t_hold = [float(line.split("t=")[1].split()[0]) for line in log.splitlines() if "mode offboard -> hold" in line]
        assert t_hold and DROPOUT_T0_S <= t_hold[0] < DROPOUT_T0_S + HANDBACK_WITHIN_S, t_hold
        assert "offboard lost" not in log.lower()
        recovered = [e for e in faults if e["fault"] == "input_recovered"]
        if dropout_s is not None:
            # AND recovery once the data returns (25 good samples), once
            end = DROPOUT_T0_S + dropout_s
            assert len(recovered) == 1 and end <= recovered[0]["t_s"] < end + 0.5, recovered
            assert len(w.setpoints) > sent_at_fault  # sending again (a later machine stall may inhibit anew)
        else:
            # AND for good: stays inhibited, nothing sent after the fault, still following the autopilot
            assert recovered == [] and status["inhibited"] is True
            assert len(w.setpoints) == sent_at_fault
            assert status["stats"]["autopilot_losses"] == 0 and d.target == (1, 1)  # while the simulator flew
        assert status["authority"] == "autopilot" and status["stats"]["stale_inhibits"] >= 1
        # one inhibit for the whole dropout (the IMU's rate reported low meanwhile); no false collision, no reflex
        end_s = DROPOUT_T0_S + (dropout_s if dropout_s is not None else duration_s)
        kinds = [e["fault"] for e in faults if e["t_s"] < end_s and e["fault"] not in ("input_recovered", "loop_stall")]
        assert kinds[0] == "stale_input" and set(kinds[1:]) <= {"stream_rate_low"}, faults
        assert [e for e in w.of("collision") if e["t_s"] >= DROPOUT_T0_S] == []
        assert [e for e in w.of("reflex") if e["t_s"] >= DROPOUT_T0_S] == []
        assert w.stale_sends == 0 and d.stats.unsafe_setpoints == 0 and d.stats.handler_errors == 0

    asyncio.run(body())
