"""The companion daemon on a simulated vehicle: connected, its journal readable, its Zenoh endpoint open."""

import socket

import pytest


@pytest.mark.sim_vehicle(autopilot="px4", speed=2, realistic=False)
@pytest.mark.companion_daemon(zenoh=True)
def test_daemon_finds_the_autopilot(companion_daemon, sim_vehicle):
    events = companion_daemon.events
    assert any(e.get("type") == "link" and e.get("what") == "autopilot_found" for e in events)
    # its Zenoh endpoint (tcp/127.0.0.1:PORT) accepts connections
    host, port = companion_daemon.zenoh_endpoint.removeprefix("tcp/").rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=5.0):
        pass
    assert companion_daemon.stop() == 0
    assert sim_vehicle.running
