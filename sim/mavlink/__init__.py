"""The simulator as a MAVLink autopilot: PX4 or ArduPilot Copter personality.

``companion sim --scenario NAME --mavlink URL`` serves the simulated vehicle so
that MAVSDK, pymavlink tools and the companion daemon can fly it. Everything
here runs on the simulator's clock: each MAVLink timestamp is simulated time.
See docs/MAVLINK_SIM.md for the contract (URLs, modes, streams, commands,
parameters, offboard semantics, signing, tlog, counters). The link itself (URLs,
transports, framing, signing, tlog, mode tables) is ``companion.link``, shared with the daemon.
"""

from __future__ import annotations

import os

# pymavlink reads this at import time: MAVLink 2 framing for mavutil users in this process.
os.environ["MAVLINK20"] = "1"

from sim.mavlink.server import MavlinkSimServer, ServerConfig

__all__ = ["MavlinkSimServer", "ServerConfig"]
