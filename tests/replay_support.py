"""Shared by the replay tests and bench/bench_replay.py: a .tlog of the simulator's wall scenario."""

from __future__ import annotations

import struct
from pathlib import Path


def write_sim_tlog(path: Path, duration_s: float) -> None:
    """The wall scenario, recorded as the simulator's MAVLink autopilot would send it to a companion that
    asked for every IMU sample: HIGHRES_IMU, ATTITUDE_QUATERNION and ACTUATOR_OUTPUT_STATUS per IMU sample,
    LOCAL_POSITION_NED at 50 Hz, HEARTBEAT and EXTENDED_SYS_STATE at 1 Hz (8-byte big-endian µs + frame)."""
    from companion.link._mav import MAVLink
    from companion.link.modes import AutopilotKind
    from sim.mavlink.personalities import make_personality
    from sim.mavlink.streams import MessageFactory
    from sim.scenario import load_scenario
    from sim.simulator import Simulator

    sim = Simulator(load_scenario("wall"), seed=1)
    pers = make_personality(AutopilotKind.PX4, sim, lambda sev, text: None)
    packer = MAVLink(None, srcSystem=1, srcComponent=1)
    fac = MessageFactory(sim, pers, packer, 0, lambda: 0.0, lambda: (0, 0, 0, 0, 0, 0))
    f = path.open("wb")

    def send(msg) -> None:
        f.write(struct.pack(">Q", round(sim.t_s * 1e6)) + msg.pack(packer))

    state = {"next_hb": 0.0, "next_pos": 0.0}

    def on_imu(s) -> None:
        if sim.t_s >= state["next_hb"] - 1e-9:
            send(fac.heartbeat())
            send(fac.extended_sys_state())
            state["next_hb"] += 1.0
        if sim.t_s >= state["next_pos"] - 1e-9:
            send(fac.local_position_ned())
            state["next_pos"] += 0.02
        send(fac.actuator_output_status())
        send(fac.attitude_quaternion())
        send(fac.highres_imu(s))

    sim.imu_listeners.append(on_imu)
    n = round(duration_s / sim.dt_s)
    done = 0
    while done < n:
        done += sim.advance(n - done)
    f.close()
