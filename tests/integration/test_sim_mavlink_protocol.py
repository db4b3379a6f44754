"""Protocol details over pymavlink: COMMAND_INT and COMMAND_LONG alike, results for
unsupported / misaddressed commands, message intervals, one-shot requests, the SET_MODE
message, parameters by index, and a position-setpoint offboard flight (PX4)."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import pytest

from tests.integration.sim_mavlink_support import MavClient, SimProcess, mav, px4_mode, url_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

POS_MASK = 0b1101_1111_1000  # position used; velocity, acceleration, yaw and yaw rate ignored


async def command_int(c: MavClient, command: int, p: tuple[float, ...], x: int = 0, y: int = 0, z: float = 0.0,
                      frame: int = mav.MAV_FRAME_GLOBAL, target: tuple[int, int] = (1, 1),
                      timeout_s: float = 3.0) -> int:
    p4 = list(p) + [0.0] * (4 - len(p))
    mark = c.mark()
    c.mav.command_int_send(target[0], target[1], frame, command, 0, 0, *p4, x, y, z)
    ack = await c.wait_type("COMMAND_ACK", timeout_s, lambda m: m.command == command, since=mark)
    return int(ack.result)


def test_commands_intervals_params_and_position_offboard(tmp_path: Path) -> None:
    async def run() -> None:
        sim = SimProcess(tmp_path / "sim.log", mavlink="udpin:127.0.0.1:0", speed=3.0, extra=["--duration", "60"])
        async with sim:
            assert sim.url is not None
            c = await MavClient().connect(url_port(sim.url))
            try:
                await c.hello()
                # message intervals via COMMAND_INT, read back via COMMAND_LONG 510 -> MESSAGE_INTERVAL
                att = mav.MAVLINK_MSG_ID_ATTITUDE
                assert await command_int(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL, (att, 20_000)) == 0
                mark = c.mark()
                assert await c.command(mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE) == 0
                mi = await c.wait_type("MESSAGE_INTERVAL", 2.0, since=mark)
                assert (mi.message_id, mi.interval_us) == (mav.MAVLINK_MSG_ID_ATTITUDE, 20_000)
                assert await c.set_rate(mav.MAVLINK_MSG_ID_ODOMETRY, 0.001) == mav.MAV_RESULT_ACCEPTED
                assert await c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ODOMETRY, -1) == 0
                assert await c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == mav.MAV_RESULT_DENIED
                # one-shot requests
                mark = c.mark()
                assert await command_int(c, mav.MAV_CMD_REQUEST_MESSAGE, (mav.MAVLINK_MSG_ID_HOME_POSITION,)) == 0
                home = await c.wait_type("HOME_POSITION", 2.0, since=mark)
                assert home.latitude == pytest.approx(473977420, abs=100) and abs(home.z) < 0.1
                mark = c.mark()
                assert await c.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
                av = await c.wait_type("AUTOPILOT_VERSION", 2.0, since=mark)
                assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                assert await c.command(mav.MAV_CMD_REQUEST_MESSAGE, 9999) == mav.MAV_RESULT_DENIED
                # everything else: UNSUPPORTED, in both encodings
                assert await c.command(mav.MAV_CMD_DO_REPOSITION) == mav.MAV_RESULT_UNSUPPORTED
                assert await command_int(c, mav.MAV_CMD_DO_ORBIT, (1.0,)) == mav.MAV_RESULT_UNSUPPORTED
                # addressed to another system: no answer at all
                with pytest.raises(TimeoutError):
                    await command_int(c, mav.MAV_CMD_REQUEST_MESSAGE, (0,), target=(7, 1), timeout_s=0.7)
                # parameters by index and by name; a refused set answers the value in force
                mark = c.mark()
                c.mav.param_request_read_send(1, 1, b"", 0)
                first = await c.wait_type("PARAM_VALUE", 2.0, since=mark)
                assert first.param_index == 0 and first.param_count > 5
                assert await c.param_set("COM_OF_LOSS_T", 99.0) == pytest.approx(1.0)  # out of range
                assert await c.param_set("COM_OF_LOSS_T", math.nan) == pytest.approx(1.0)

                # arm and take off with COMMAND_INT (relative frame: z is metres above home)
                assert await command_int(c, mav.MAV_CMD_COMPONENT_ARM_DISARM, (1,)) == 0
                assert await command_int(c, mav.MAV_CMD_NAV_TAKEOFF, (), z=1.0,
                                         frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) == 0
                await c.wait_type("LOCAL_POSITION_NED", 10.0, lambda m: m.z < -0.9)
                # the deprecated SET_MODE message: PX4 POSCTL
                mark = c.mark()
                c.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 16)
                ack = await c.wait_type("COMMAND_ACK", 2.0, lambda m: m.command == mav.MAV_CMD_DO_SET_MODE, since=mark)
                assert ack.result == 0
                await c.wait_type("HEARTBEAT", 3.0, lambda m: px4_mode(m.custom_mode) == (3, 0))
                # disarming in the air is refused; not landed
                assert await c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED

                # position setpoints: stream, offboard, fly 1 m north
                async def stream() -> None:
                    while True:
                        c.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED,
                                                                 POS_MASK, 1.0, 0.0, -1.0,
                                                                 0, 0, 0, 0, 0, 0, 0, 0)
                        await asyncio.sleep(0.05)

                task = asyncio.create_task(stream(), name="position-stream")
                try:
                    t0 = (await c.wait_type("ATTITUDE", 2.0)).time_boot_ms
                    t = (await c.wait_type("ATTITUDE", 5.0, lambda m: m.time_boot_ms > t0 + 1050)).time_boot_ms
                    for _ in range(20):  # the stream has run ~1 s on the simulator's clock
                        if await c.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0:
                            break
                        t = (await c.wait_type("ATTITUDE", 5.0, lambda m, t=t: m.time_boot_ms > t + 50)).time_boot_ms
                    else:
                        raise AssertionError("OFFBOARD never accepted")
                    await c.wait_type("LOCAL_POSITION_NED", 10.0, lambda m: abs(m.x - 1.0) < 0.1 and abs(m.z + 1) < 0.1)
                    # back to HOLD with COMMAND_INT, then land
                    assert await command_int(c, mav.MAV_CMD_DO_SET_MODE, (1, 4, 3)) == 0
                finally:
                    task.cancel()
                assert await c.command(mav.MAV_CMD_NAV_LAND) == 0
                await c.wait_type("HEARTBEAT", 15.0, lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                ext = await c.wait_type("EXTENDED_SYS_STATE", 2.0)
                assert ext.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
            finally:
                c.close()
            assert await sim.stop() == 0, sim.log_tail()

    asyncio.run(run())
