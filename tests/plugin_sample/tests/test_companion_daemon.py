"""The companion daemon on a simulated vehicle: connected, and its journal readable."""

import pytest


@pytest.mark.sim_vehicle(autopilot="px4", speed=2, realistic=False)
def test_daemon_finds_the_autopilot(companion_daemon, sim_vehicle):
    events = companion_daemon.events
    assert any(e.get("type") == "link" and e.get("what") == "autopilot_found" for e in events)
    assert companion_daemon.stop() == 0
    assert sim_vehicle.running
