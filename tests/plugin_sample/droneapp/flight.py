"""Take off and land with MAVSDK, as an integrator's mission script would."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import TypeVar

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

T = TypeVar("T")


@dataclass(frozen=True)
class FlightReport:
    autopilot: str
    arm_attempts: int
    connect_s: float  # wall seconds, connect to discovered
    arm_s: float  # wall seconds until arming was accepted
    max_alt_m: float
    wall_s: float


async def first(gen: AsyncIterator[T], pred: Callable[[T], bool], timeout_s: float) -> T:
    async with asyncio.timeout(timeout_s):
        async for v in gen:
            if pred(v):
                return v
    raise AssertionError("subscription ended")


async def arm_when_ready(action: ActionAsync, timeout_s: float) -> int:
    """A real autopilot refuses to arm until its estimator is ready: retry until it accepts."""
    attempts = 0
    async with asyncio.timeout(timeout_s):
        while True:
            attempts += 1
            try:
                await action.arm()
                return attempts
            except ActionError:
                await asyncio.sleep(1.0)


async def takeoff_and_land(url: str, altitude_m: float = 1.5, timeout_s: float = 120.0) -> FlightReport:
    t0 = time.monotonic()
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(url)
        system = await sdk.first_autopilot(15.0)
        assert system is not None, "no autopilot"
        t_conn = time.monotonic() - t0
        autopilot = "px4" if int(await system.autopilot_type()) == 1 else "ardupilot"
        action, telemetry = ActionAsync(system), TelemetryAsync(system)
        if autopilot == "ardupilot":
            await telemetry.set_rate_position_velocity_ned(10.0)  # ArduPilot streams nothing unasked
        await action.set_takeoff_altitude(altitude_m)
        attempts = await arm_when_ready(action, timeout_s)
        t_arm = time.monotonic() - t0
        await action.takeoff()
        pv = await first(telemetry.subscribe_position_velocity_ned(),
                         lambda p: p.position.down_m < -(altitude_m - 0.15), 30.0)
        await action.land()
        await first(telemetry.subscribe_armed(), lambda a: not a, 30.0)
    return FlightReport(autopilot, attempts, t_conn, t_arm, -pv.position.down_m, time.monotonic() - t0)
