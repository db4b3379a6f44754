"""Offboard / guided semantics over pymavlink: PX4's prior-stream rule and offboard-loss
failsafe (timed on the simulator's clock from the tlog), rejected non-finite setpoints,
ArduPilot's GUID_TIMEOUT and climb-rate thrust."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
from collections.abc import Awaitable, Callable
from pathlib import Path

import pytest

from tests.integration.sim_mavlink_support import MavClient, SimProcess, mav, px4_mode, roll_pitch_deg, url_port

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

NAN = math.nan
OFFBOARD = (6, 0)
HOLD = (4, 3)
SETPOINT_HZ = 20.0  # wall
ATT_ONLY = 0b0000_0111  # ignore body rates: quaternion + thrust


def level_q(roll_deg: float = 0.0) -> list[float]:
    h = math.radians(roll_deg) / 2
    return [math.cos(h), math.sin(h), 0.0, 0.0]


async def stream_setpoints(client: MavClient, thrust: float, roll_deg: Callable[[], float]) -> None:
    """SET_ATTITUDE_TARGET at SETPOINT_HZ (wall) until cancelled, like MAVSDK's offboard plugin."""
    while True:
        client.mav.set_attitude_target_send(0, 1, 1, ATT_ONLY, level_q(roll_deg()), 0.0, 0.0, 0.0, thrust)
        await asyncio.sleep(1.0 / SETPOINT_HZ)


async def with_px4_in_air(tmp_path: Path, body: Callable[[MavClient, SimProcess, float], Awaitable[None]]) -> Path:
    tlog = tmp_path / "px4.tlog"
    sim = SimProcess(tmp_path / "sim.log", mavlink="udpin:127.0.0.1:0", speed=2.0,
                     extra=["--duration", "60", "--tlog", str(tlog)])
    async with sim:
        assert sim.url is not None
        client = await MavClient().connect(url_port(sim.url))
        try:
            await client.hello()
            assert await client.param_set("MIS_TAKEOFF_ALT", 1.0) == pytest.approx(1.0)
            hover = await client.param_set("MPC_THR_HOVER", 0.9)  # read-only: answers the value in force
            assert 0.1 < hover < 0.5
            assert await client.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
            assert await client.command(mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7) == mav.MAV_RESULT_ACCEPTED
            await client.wait_type("LOCAL_POSITION_NED", 10.0, lambda m: m.z < -0.9)
            await body(client, sim, hover)
        finally:
            client.close()
        assert await sim.stop() == 0, sim.log_tail()
    return tlog


async def sim_time_ms(client: MavClient, at_least_ms: float = 0.0) -> int:
    """Wait until the simulator's clock (ATTITUDE time_boot_ms) reaches ``at_least_ms``."""
    return (await client.wait_type("ATTITUDE", 10.0, lambda m: m.time_boot_ms >= at_least_ms)).time_boot_ms


async def enter_offboard(client: MavClient, hover: float) -> asyncio.Task[None]:
    """OFFBOARD refused without a stream and early in one; accepted once it has run >= 1 s (sim clock)."""
    set_offboard = (mav.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    assert await client.command(*set_offboard) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    t0_ms = await sim_time_ms(client)  # the simulator's time, just before the stream starts
    task = asyncio.create_task(stream_setpoints(client, hover, lambda: 0.0), name="setpoint-stream")
    await sim_time_ms(client, t0_ms + 300)
    assert await client.command(*set_offboard) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    t_ms = await sim_time_ms(client, t0_ms + 1050)
    for _ in range(20):  # accepted within a few simulated tenths of a second (the tlog checks the 1 s rule)
        if await client.command(*set_offboard) == mav.MAV_RESULT_ACCEPTED:
            break
        t_ms = await sim_time_ms(client, t_ms + 50)
    else:
        raise AssertionError("OFFBOARD never accepted")
    await client.wait_type("HEARTBEAT", 3.0, lambda m: px4_mode(m.custom_mode) == OFFBOARD)
    return task


def tlog_times(path: Path) -> list[tuple[float, object]]:
    m = mavutil.mavlink_connection(str(path))
    out = []
    while (msg := m.recv_match()) is not None:
        out.append((msg._timestamp, msg))
    return out


def test_px4_offboard_needs_stream_and_fails_safe_after_com_of_loss_t(tmp_path: Path) -> None:
    loss_t = 0.5

    async def body(client: MavClient, sim: SimProcess, hover: float) -> None:
        # GIVEN COM_OF_LOSS_T set over the parameter protocol
        assert await client.param_set("COM_OF_LOSS_T", loss_t) == pytest.approx(loss_t)
        # WHEN offboard is requested without, then with a setpoint stream
        task = await enter_offboard(client, hover)
        # ... and the stream stops
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        # THEN the vehicle fails safe to HOLD (AUTO.LOITER), still flying
        await client.wait_type("STATUSTEXT", 5.0, lambda m: m.text.startswith("Failsafe: offboard lost"))
        await client.wait_type("HEARTBEAT", 3.0, lambda m: px4_mode(m.custom_mode) == HOLD
                               and m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        pos = await client.wait_type("LOCAL_POSITION_NED", 2.0)
        assert pos.z < -0.7

    tlog = asyncio.run(with_px4_in_air(tmp_path, body))
    msgs = tlog_times(tlog)
    sp_t = [t for t, m in msgs if m.get_type() == "SET_ATTITUDE_TARGET"]
    acks = [t for t, m in msgs if m.get_type() == "COMMAND_ACK" and m.command == mav.MAV_CMD_DO_SET_MODE
            and m.result == mav.MAV_RESULT_ACCEPTED]
    failsafe = [t for t, m in msgs if m.get_type() == "STATUSTEXT" and m.text.startswith("Failsafe")]
    # the prior-stream rule on the simulator's clock: accepted only after >= 1 s of setpoints
    assert 1.0 - 0.01 <= acks[0] - sp_t[0] < 1.5
    # the failsafe fired COM_OF_LOSS_T after the last setpoint (simulator clock, 1 ms steps)
    assert failsafe[0] - sp_t[-1] == pytest.approx(loss_t, abs=0.02)


def test_px4_rejects_non_finite_and_out_of_range_setpoints(tmp_path: Path) -> None:
    async def body(client: MavClient, sim: SimProcess, hover: float) -> None:
        task = await enter_offboard(client, hover)
        try:
            mark = client.mark()
            bad = [
                (ATT_ONLY, [NAN, 0.0, 0.0, 0.0], (0.0, 0.0, 0.0), hover),  # q not finite
                (ATT_ONLY, level_q(), (0.0, 0.0, 0.0), math.inf),  # thrust not finite
                (ATT_ONLY, level_q(), (0.0, 0.0, 0.0), 1.7),  # thrust out of range
                (ATT_ONLY, [3.0, 0.0, 0.0, 0.0], (0.0, 0.0, 0.0), hover),  # not a unit quaternion
                (0b1000_0000, [0.0] * 4, (NAN, 0.0, 0.0), hover),  # body rate not finite
                (0b1000_0000, [0.0] * 4, (0.0, 100.0, 0.0), hover),  # body rate out of range
            ]
            for mask, q, w, th in bad:
                client.mav.set_attitude_target_send(0, 1, 1, mask, q, *w, th)
            client.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                          NAN, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0)
            # THEN each kind is reported with a STATUSTEXT and counted ...
            await client.wait_type("STATUSTEXT", 3.0, lambda m: "q not finite" in m.text, since=mark)
            await client.wait_type("STATUSTEXT", 3.0, lambda m: "thrust not finite" in m.text, since=mark)
            await client.wait_type("STATUSTEXT", 3.0, lambda m: m.text.startswith("SET_POSITION_TARGET rejected"),
                                   since=mark)
            counters = await client.status_counters()
            assert counters["sp"] == len(bad) + 1
            # ... and the vehicle keeps flying offboard, level, on the good setpoints
            hb = await client.wait_type("HEARTBEAT", 3.0)
            assert px4_mode(hb.custom_mode) == OFFBOARD and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
            att = await client.wait_type("ATTITUDE_QUATERNION", 2.0)
            roll, pitch = roll_pitch_deg((att.q1, att.q2, att.q3, att.q4))
            assert abs(roll) < 2.0 and abs(pitch) < 2.0
            ext = await client.wait_type("EXTENDED_SYS_STATE", 2.0)
            assert ext.landed_state == mav.MAV_LANDED_STATE_IN_AIR
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    asyncio.run(with_px4_in_air(tmp_path, body))


def test_ardupilot_guided_timeout_levels_and_climb_rate_holds(tmp_path: Path) -> None:
    async def run() -> None:
        sim = SimProcess(tmp_path / "sim.log", mavlink="udpin:127.0.0.1:0", speed=2.0, autopilot="ardupilot",
                         extra=["--duration", "60"])
        async with sim:
            assert sim.url is not None
            client = await MavClient().connect(url_port(sim.url))
            try:
                hb = await client.hello()
                assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == 0  # STABILIZE
                # ArduPilot: nothing but HEARTBEAT streams until asked
                await client.wait_type("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1)
                assert {m.get_type() for m in client.history} == {"HEARTBEAT"}
                for mid, hz in ((mav.MAVLINK_MSG_ID_ATTITUDE, 50), (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20)):
                    assert await client.set_rate(mid, hz) == mav.MAV_RESULT_ACCEPTED
                assert await client.set_rate(mav.MAVLINK_MSG_ID_HIGHRES_IMU, 500) == mav.MAV_RESULT_FAILED
                assert await client.param_set("GUID_TIMEOUT", 1.0) == pytest.approx(1.0)
                assert await client.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
                # take-off is refused outside GUIDED, accepted in it
                assert await client.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.2) == mav.MAV_RESULT_FAILED
                assert await client.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
                assert await client.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.2) == mav.MAV_RESULT_ACCEPTED
                await client.wait_type("LOCAL_POSITION_NED", 10.0, lambda m: m.z < -1.1)
                # GIVEN a tilted attitude target with thrust 0.5 (= hold altitude), streamed
                task = asyncio.create_task(stream_setpoints(client, 0.5, lambda: 8.0), name="setpoint-stream")
                await client.wait_type("ATTITUDE", 3.0, lambda m: abs(math.degrees(m.roll) - 8.0) < 1.0)
                z0 = (await client.wait_type("LOCAL_POSITION_NED", 1.0)).z
                await asyncio.sleep(0.5)  # fly tilted for a moment
                z1 = (await client.wait_type("LOCAL_POSITION_NED", 1.0)).z
                assert abs(z1 - z0) < 0.15  # climb rate 0: altitude held although tilted
                # WHEN the stream stops THEN after GUID_TIMEOUT it levels, still in GUIDED and flying
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
                await client.wait_type("ATTITUDE", 4.0, lambda m: abs(math.degrees(m.roll)) < 1.0)
                hb = await client.wait_type("HEARTBEAT", 3.0)
                assert hb.custom_mode == 4 and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
                assert (await client.wait_type("LOCAL_POSITION_NED", 1.0)).z < -0.8
            finally:
                client.close()
            assert await sim.stop() == 0, sim.log_tail()

    asyncio.run(run())
