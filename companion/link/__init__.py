"""The one MAVLink link layer, shared by the simulator's autopilot endpoint and the daemon.

URLs, asyncio transports, framing and counters, MAVLink 2 signing, the tlog writer
and the PX4 / ArduPilot mode tables. It imports pymavlink and nothing of the
project but ``companion.core``; ``sim`` and ``companion.io`` both import it.
"""
