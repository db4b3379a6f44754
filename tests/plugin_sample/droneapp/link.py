"""pymavlink helpers of the application: wait for the vehicle, read a parameter."""

from __future__ import annotations

import os
import struct

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil


def connect(url: str, timeout_s: float = 10.0) -> mavutil.mavfile:
    m = mavutil.mavlink_connection(url, source_system=250, source_component=190)
    # the vehicle answers whoever writes first: announce ourselves, then wait for its HEARTBEAT
    m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = m.wait_heartbeat(timeout=timeout_s)
    if hb is None:
        raise TimeoutError(f"no HEARTBEAT on {url}")
    return m


_INT_TYPES = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}  # MAV_PARAM_TYPE -> struct


def read_param(m: mavutil.mavfile, name: str, timeout_s: float = 5.0, bytewise: bool = False) -> float:
    """A parameter's value; ``bytewise``: PX4's encoding (an integer's bytes in the float field)."""
    m.mav.param_request_read_send(m.target_system, m.target_component, name.encode(), -1)
    msg = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=timeout_s,
                       condition=f"PARAM_VALUE.param_id == '{name}'")
    if msg is None:
        raise TimeoutError(f"no PARAM_VALUE for {name}")
    if bytewise and msg.param_type in _INT_TYPES:
        raw = struct.pack("<f", msg.param_value)
        fmt = _INT_TYPES[msg.param_type]
        return float(struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0])
    return float(msg.param_value)
