"""The application's MAVSDK mission against a simulated autopilot, realistic timing."""

import asyncio

import pytest
from droneapp.flight import takeoff_and_land


@pytest.mark.parametrize("sim_vehicle", [{"autopilot": "ardupilot", "speed": 4}, {"autopilot": "px4", "speed": 4}],
                         indirect=True, ids=["ardupilot", "px4"])
def test_takeoff_and_land(sim_vehicle):
    report = asyncio.run(takeoff_and_land(sim_vehicle.mavsdk_url, altitude_m=1.5))
    assert report.autopilot == sim_vehicle.autopilot
    if sim_vehicle.autopilot == "ardupilot" and sim_vehicle.realistic:
        assert report.arm_attempts > 1  # refused during the warm-up, as a real ArduPilot does
    truth = sim_vehicle.truth  # ends the flight, reads truth.csv / contacts.jsonl
    assert truth.max_altitude_m > 1.3  # metres above the ground (the app lands once it saw 1.35 m)
    assert abs(truth.altitude_m[-1] - truth.altitude_m[0]) < 0.05  # back where it rested before take-off
    assert truth.contacts == [] or all(c["obstacle"] == "ground" for c in truth.contacts)
