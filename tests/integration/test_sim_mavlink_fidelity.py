"""Where a client can tell the simulator from the real autopilot (docs/MAVLINK_SIM.md, "Fidelity"):
ArduPilot's realistic timing (pre-arm warm-up, shaped take-off), base_mode flags, REQUEST_MESSAGE
of an unknown id, MOT_SPIN_MIN; --sysid; the fast default kept for the existing tests."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from tests.integration.sim_mavlink_support import MavClient, SimProcess, mav, url_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

GUIDED = 4
TAKEOFF_M = 1.5


async def read_param(c: MavClient, name: str) -> float:
    mark = c.mark()
    c.mav.param_request_read_send(c.target_system, 1, name.encode(), -1)
    pv = await c.wait_type("PARAM_VALUE", 3.0, lambda m: m.param_id == name, since=mark)
    return float(pv.param_value)


async def latest_t_s(c: MavClient) -> float:
    """The vehicle's clock: time_boot_ms of the next ATTITUDE."""
    m = await c.wait_type("ATTITUDE", 3.0)
    return m.time_boot_ms / 1000.0


async def climb_time_s(c: MavClient, z0: float) -> float:
    """Simulated seconds from NAV_TAKEOFF's ACK to 1.4 m above ``z0`` (LOCAL_POSITION_NED)."""
    assert await c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, TAKEOFF_M) == mav.MAV_RESULT_ACCEPTED
    t0 = await latest_t_s(c)
    lp = await c.wait_type("LOCAL_POSITION_NED", 30.0, lambda m: m.z < z0 - 1.4)
    return lp.time_boot_ms / 1000.0 - t0


def test_ardupilot_realistic_timing_flags_and_sysid(tmp_path: Path) -> None:
    async def run() -> None:
        # GIVEN an ArduPilot with realistic timing, system id 7, ten times faster than real time
        sim = SimProcess(tmp_path / "sim.log", mavlink="udpin:127.0.0.1:0", speed=10.0, autopilot="ardupilot",
                         extra=["--realistic", "--sysid", "7", "--duration", "120"])
        async with sim:
            assert sim.url is not None and "sysid=7 timing=realistic" in (sim.ready_line or "")
            c = await MavClient(target_system=7).connect(url_port(sim.url))
            try:
                hb = await c.hello()
                assert hb.get_srcSystem() == 7 and hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
                assert await read_param(c, "SYSID_THISMAV") == 7
                assert await read_param(c, "MOT_SPIN_MIN") == pytest.approx(0.15)
                assert await read_param(c, "WPNAV_SPEED_UP") == pytest.approx(250.0)
                # an unknown id: FAILED as on a real ArduPilot (PX4 says DENIED)
                assert await c.command(mav.MAV_CMD_REQUEST_MESSAGE, 9999) == mav.MAV_RESULT_FAILED
                assert await c.set_rate(mav.MAVLINK_MSG_ID_ATTITUDE, 20) == 0
                assert await c.set_rate(mav.MAVLINK_MSG_ID_SYS_STATUS, 5) == 0
                assert await c.set_rate(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20) == 0
                assert await c.command(mav.MAV_CMD_DO_SET_MODE, 1, GUIDED) == 0
                # WHEN it is asked to arm during the EKF / GPS warm-up
                # THEN it refuses (FAILED + a PreArm STATUSTEXT), has no position and says pre-arm unhealthy
                mark = c.mark()
                assert await c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_FAILED
                await c.wait_type("STATUSTEXT", 2.0, lambda m: m.text.startswith("PreArm"), since=mark)
                st = await c.wait_type("SYS_STATUS", 2.0)
                assert not st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
                assert await c.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION) \
                    == mav.MAV_RESULT_FAILED
                assert not [m for m in c.history if m.get_type() == "LOCAL_POSITION_NED"]
                # ... and accepts only ~33 simulated seconds after boot
                for _ in range(300):
                    if await c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED:
                        break
                    await asyncio.sleep(0.1)  # retry pacing, as a client of a real ArduPilot does
                else:
                    pytest.fail("arming never accepted")
                t_arm = await latest_t_s(c)
                assert 33.0 <= t_arm < 36.0
                st = await c.wait_type("SYS_STATUS", 2.0)
                assert st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
                lp = await c.wait_type("LOCAL_POSITION_NED", 2.0)
                hb = await c.wait_type("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1)
                assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
                assert not hb.base_mode & mav.MAV_MODE_FLAG_GUIDED_ENABLED  # no position control on the ground
                # WHEN it takes off THEN the climb takes the spool-up, throttle ramp and z kinematics
                climb = await climb_time_s(c, lp.z)
                print(f"climb to 1.4 m: {climb:.2f} s simulated")
                assert 3.5 < climb < 7.0, climb
                hb = await c.wait_type("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1)
                assert hb.custom_mode == GUIDED
                want = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
                        | mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
                        | mav.MAV_MODE_FLAG_SAFETY_ARMED)
                assert hb.base_mode == want  # as ArduCopter's base_mode(): never AUTO
            finally:
                c.close()
            assert await sim.stop() == 0, sim.log_tail()

    asyncio.run(run())


def test_ardupilot_fast_default_arms_at_once(tmp_path: Path) -> None:
    async def run() -> None:
        # GIVEN the simulator's default timing (what the other tests and `companion demo` use)
        sim = SimProcess(tmp_path / "sim.log", mavlink="udpin:127.0.0.1:0", speed=4.0, autopilot="ardupilot",
                         extra=["--duration", "60"])
        async with sim:
            assert sim.url is not None and "timing=fast" in (sim.ready_line or "")
            c = await MavClient().connect(url_port(sim.url))
            try:
                await c.hello()
                assert await c.set_rate(mav.MAVLINK_MSG_ID_ATTITUDE, 20) == 0
                assert await c.set_rate(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20) == 0
                lp = await c.wait_type("LOCAL_POSITION_NED", 2.0)  # position at once
                assert await c.command(mav.MAV_CMD_DO_SET_MODE, 1, GUIDED) == 0
                # THEN arming is accepted at once and the climb is the simple one (faster than the real one)
                assert await c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
                assert await latest_t_s(c) < 5.0
                climb = await climb_time_s(c, lp.z)
                print(f"fast climb to 1.4 m: {climb:.2f} s simulated")
                assert climb < 2.5
            finally:
                c.close()
            assert await sim.stop() == 0, sim.log_tail()

    asyncio.run(run())
