"""The one MAVLink link layer, shared by the simulator's autopilot endpoint and the daemon.

URLs, asyncio transports, framing and counters, MAVLink 2 signing, the tlog writer
and the PX4 / ArduPilot mode tables. It imports pymavlink and pyserial and nothing
of the project but ``companion.core`` (an import-linter contract); ``sim`` and ``companion.io`` both import it.
"""
