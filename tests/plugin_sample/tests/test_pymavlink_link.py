"""The application's pymavlink helpers against one and against several simulated vehicles."""

import pytest
from droneapp.link import connect, read_param


@pytest.mark.sim_vehicle(autopilot="ardupilot", speed=2)
def test_reads_a_parameter(sim_vehicle):
    m = connect(sim_vehicle.pymavlink_url)
    try:
        assert m.target_system == sim_vehicle.sysid
        assert read_param(m, "MOT_SPIN_MIN") == pytest.approx(0.15)
    finally:
        m.close()


def test_a_swarm_of_three(sim_vehicle_factory):
    vehicles = sim_vehicle_factory.fleet(2, speed=2)  # started side by side
    vehicles.append(sim_vehicle_factory(autopilot="ardupilot", speed=2))
    assert [v.sysid for v in vehicles] == [1, 2, 3]
    assert len({v.port for v in vehicles}) == 3  # one URL each
    for v in vehicles:
        m = connect(v.pymavlink_url)
        try:
            assert m.target_system == v.sysid
            name = "MAV_SYS_ID" if v.autopilot == "px4" else "SYSID_THISMAV"
            assert read_param(m, name, bytewise=v.autopilot == "px4") == v.sysid
        finally:
            m.close()


@pytest.mark.sim_vehicle(signing=True, speed=2)
def test_signed_link_needs_the_key(sim_vehicle):
    assert sim_vehicle.signing_key is not None and len(sim_vehicle.signing_key) == 32
    m = connect(sim_vehicle.pymavlink_url)  # we hear it (pymavlink without a key reads signed frames) ...
    try:
        with pytest.raises(TimeoutError):
            read_param(m, "MAV_SYS_ID", timeout_s=1.5)  # ... but it ignores our unsigned request
    finally:
        m.close()
