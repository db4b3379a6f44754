"""What the companion asks the autopilot to fly: one setpoint, in the form the wire needs.

``SetpointCommand`` is the boundary between the pure controller (``core``) and the
encoders (``companion.io``): an attitude (or body rates) and a collective thrust,
plus the reference's climb rate for autopilots whose thrust field is a climb-rate
command (ArduPilot GUIDED with GUID_OPTIONS bit 3 clear).
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.core.frames import Quat, Vec3


@dataclass(frozen=True, slots=True)
class SetpointCommand:
    t_s: float  # vehicle time the setpoint was computed for
    q_ned_b: Quat  # body-to-NED attitude (w, x, y, z); with ``rates_b`` set it is informational only
    thrust_n: float  # N, collective thrust along -z_b
    thrust_norm: float  # 0..1, PX4-normalised collective thrust (through the vehicle's output map)
    climb_rate_m_s: float  # m/s, up positive: -vel_ned_z of the reference the setpoint tracks
    rates_b: Vec3 | None = None  # rad/s, body FRD: send body rates (all-zero quaternion) instead of an attitude
    engaged: bool = False  # the companion is (or wants to be) flying the vehicle
