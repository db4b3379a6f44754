"""The real MAVSDK (4.x) flies the simulator: connect, arm, take off, offboard attitude
pattern, stop, land, disarm — with the PX4 and the ArduPilot personality."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from sim.runner import load_truth_csv
from tests.integration.sim_mavlink_support import SimProcess, free_udp_port

mavsdk = pytest.importorskip("mavsdk")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync, OffboardError  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

T = TypeVar("T")
TAKEOFF_ALT_M = 1.5
PATTERN_DEG = [(10.0, 0.0), (-10.0, 0.0), (0.0, 10.0), (0.0, 0.0)]  # (roll, pitch) segments
DWELL_S = 0.8  # hold each attitude this long once reached (a flight pattern, not a synchronisation)


async def first(gen: AsyncIterator[T], pred: Callable[[T], bool], timeout_s: float) -> T:
    """The first item of a MAVSDK subscription that satisfies ``pred`` (TimeoutError otherwise)."""
    async with asyncio.timeout(timeout_s):
        async for v in gen:
            if pred(v):
                return v
    raise AssertionError("subscription ended")


def tilt_thrust(hover_norm: float, roll_deg: float, pitch_deg: float, vehicle: Any) -> float:
    """PX4 collective thrust that keeps the altitude at this tilt."""
    c = math.cos(math.radians(roll_deg)) * math.cos(math.radians(pitch_deg))
    return float(vehicle.thrust_norm_from_n(vehicle.thrust_n_from_norm(hover_norm) / c))


async def fly(autopilot: str, tmp_path: Path) -> Path:
    port = free_udp_port()
    truth = tmp_path / "truth"
    # PX4 at real time (the everyday setup); ArduPilot twice as fast, as with SITL's --speedup
    speed = 1.0 if autopilot == "px4" else 2.0
    sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{port}", speed=speed, autopilot=autopilot,
                     extra=["--duration", "90", "--truth", str(truth)])
    vehicle = load_vehicle("paper-quad")
    async with sim:
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as drone_sdk:
            await drone_sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await drone_sdk.first_autopilot(15.0)
            assert system is not None, sim.log_tail()
            expected_type = 1 if autopilot == "px4" else 2  # mavsdk.Autopilot: Px4 / ArduPilot
            assert int(await system.autopilot_type()) == expected_type
            action, offboard = ActionAsync(system), OffboardAsync(system)
            telemetry, param = TelemetryAsync(system), ParamAsync(system)
            if autopilot == "px4":
                hover = await param.get_param_float("MPC_THR_HOVER")
                assert hover == pytest.approx(vehicle.hover_thrust_norm, abs=1e-6)
            else:
                hover = 0.5  # ArduPilot GUIDED: thrust is a climb rate, 0.5 holds altitude
                # ArduPilot streams nothing unless asked
                await telemetry.set_rate_position_velocity_ned(20.0)
                await telemetry.set_rate_attitude_euler(50.0)
            await action.set_takeoff_altitude(TAKEOFF_ALT_M)

            # GIVEN an armed vehicle hovering at the take-off altitude
            await action.arm()
            await first(telemetry.subscribe_armed(), lambda a: a, 5.0)
            await action.takeoff()
            await first(telemetry.subscribe_position_velocity_ned(),
                        lambda pv: pv.position.down_m < -(TAKEOFF_ALT_M - 0.1), 15.0)

            # WHEN offboard starts with attitude setpoints and flies the pattern
            def setpoint(r: float, p: float) -> Attitude:
                th = tilt_thrust(hover, r, p, vehicle) if autopilot == "px4" else hover
                return Attitude(r, p, 0.0, th)

            await offboard.set_attitude(setpoint(0.0, 0.0))
            if autopilot == "px4":
                # PX4 refuses OFFBOARD until setpoints have streamed for 1 s; MAVSDK now streams at 20 Hz
                with pytest.raises(OffboardError):
                    await offboard.start()
                async with asyncio.timeout(5.0):
                    while True:
                        try:
                            await offboard.start()
                            break
                        except OffboardError:
                            await asyncio.sleep(0.2)  # retry pacing while the stream builds up
            else:
                await offboard.start()  # ArduPilot GUIDED takes setpoints at once
            for r, p in PATTERN_DEG:
                await offboard.set_attitude(setpoint(r, p))
                await first(telemetry.subscribe_attitude_euler(),
                            lambda e, r=r, p=p: abs(e.roll_deg - r) < 1.5 and abs(e.pitch_deg - p) < 1.5, 4.0)
                await asyncio.sleep(DWELL_S)
            await offboard.stop()

            # THEN it lands and disarms on command, no command having timed out
            await action.land()
            await first(telemetry.subscribe_armed(), lambda a: not a, 30.0)
            await action.disarm()  # already disarmed by the land detector: accepted
            assert not await first(telemetry.subscribe_in_air(), lambda v: True, 5.0)
        code = await sim.stop()
        assert code == 0, sim.log_tail()
    return truth / "truth.csv"


def attitude_runs(truth_csv: Path) -> tuple[list[tuple[float, float]], np.ndarray, np.ndarray]:
    header, data = load_truth_csv(truth_csv)
    i = header.index("q_w")
    w, x, y, z = (data[:, i + k] for k in range(4))
    roll = np.degrees(np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    pitch = np.degrees(np.arcsin(np.clip(2 * (w * y - z * x), -1, 1)))
    return [(float(a), float(b)) for a, b in zip(roll, pitch)], data[:, 0], data[:, header.index("pos_ned_z")]


def assert_pattern_flown(truth_csv: Path) -> None:
    """Each tilted segment appears in order in the truth for at least 0.6 s, within 1.5 degrees."""
    rp, t, _ = attitude_runs(truth_csv)
    dt = float(t[1] - t[0])
    k = 0
    for r_cmd, p_cmd in PATTERN_DEG[:3]:
        run = 0
        while k < len(rp):
            r, p = rp[k]
            k += 1
            run = run + 1 if abs(r - r_cmd) < 1.5 and abs(p - p_cmd) < 1.5 else 0
            if run * dt >= 0.6:
                break
        else:
            pytest.fail(f"segment roll {r_cmd} pitch {p_cmd} not found in the truth in order")


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_mavsdk_flies_offboard_attitude_pattern(autopilot: str, tmp_path: Path) -> None:
    truth_csv = asyncio.run(fly(autopilot, tmp_path))
    assert_pattern_flown(truth_csv)
    _, t, z = attitude_runs(truth_csv)
    assert z.min() < -(TAKEOFF_ALT_M - 0.15), "never reached the take-off altitude"
    assert z[-1] > -0.1, "did not land"
    if autopilot == "ardupilot":
        # climb-rate semantics: thrust 0.5 held the altitude through the whole tilted pattern
        flying = t > t[np.argmax(z < -(TAKEOFF_ALT_M - 0.15))]
        airborne = z[flying][: int(4.0 / float(t[1] - t[0]))]
        assert np.ptp(airborne) < 0.3
