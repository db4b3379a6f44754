"""Fails on purpose: its report must carry the simulator's log tail and the truth summary."""

import pytest
from droneapp.link import connect, read_param


@pytest.mark.sim_vehicle(autopilot="ardupilot", realistic=False)  # speed: --sim-speed
def test_expects_the_wrong_spin_min(sim_vehicle):
    m = connect(sim_vehicle.pymavlink_url)
    try:
        assert read_param(m, "MOT_SPIN_MIN") == pytest.approx(0.5), "deliberately wrong"
    finally:
        m.close()
