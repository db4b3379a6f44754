"""pymavlink's MAVLink 2 ``common`` dialect: the one import of pymavlink in the link layer."""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported anywhere in the process

from pymavlink.dialects.v20 import common as mav

MAVLink = mav.MAVLink
Message = mav.MAVLink_message

__all__ = ["MAVLink", "Message", "mav"]
