"""Support for the MAVLink simulator's integration tests.

``SimProcess`` is the pytest plugin's (``sim.harness``: ``python -m companion.cli sim --mavlink
...`` as a child process, stopped and reaped by its PID); ``MavClient`` talks to it with
pymavlink's parser on an asyncio datagram endpoint and lets a test wait on messages with timeouts.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
from collections.abc import Callable
from typing import cast

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mav

from companion.link.signing import sign_outgoing
from sim import harness
from sim.harness import READY_TIMEOUT_S, REPO, free_udp_port, url_port

__all__ = ["REPO", "MavClient", "SimProcess", "free_udp_port", "mav", "px4_mode", "roll_pitch_deg", "url_port"]
STOP_TIMEOUT_S = 30.0

Message = mav.MAVLink_message
Pred = Callable[[Message], bool]


class SimProcess(harness.SimProcess):
    """The plugin's ``sim.harness.SimProcess`` with the async names these tests use
    (``await sim.start()``, ``await sim.stop()``, ``await sim.wait()``, ``async with sim``)."""

    async def start(self, timeout_s: float = READY_TIMEOUT_S) -> str:  # type: ignore[override]
        return await self.astart(timeout_s)

    async def stop(self, sig: int = signal.SIGINT, timeout_s: float = STOP_TIMEOUT_S) -> int | None:  # type: ignore[override]
        return await self.astop(sig, timeout_s)

    async def wait(self, timeout_s: float = STOP_TIMEOUT_S) -> int:  # type: ignore[override]
        return await self.await_exit(timeout_s)


class MavClient(asyncio.DatagramProtocol):
    """A GCS-like pymavlink peer on an asyncio UDP socket; keeps every message it receives."""

    def __init__(self, sysid: int = 255, compid: int = 190, signing_key: bytes | None = None,
                 target_system: int = 1) -> None:
        self.target_system = target_system  # the vehicle's system id (companion sim --sysid)
        self.transport: asyncio.DatagramTransport | None = None
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if signing_key is not None:
            sign_outgoing(self.mav, signing_key, link_id=1)
        self.history: list[Message] = []
        self.bad = 0
        self._waiters: list[tuple[Pred, asyncio.Future[Message]]] = []

    # file-like, for MAVLink.send()
    def write(self, data: bytes) -> None:
        assert self.transport is not None
        self.transport.sendto(data)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        for m in self.mav.parse_buffer(data) or []:
            if m.get_msgId() < 0:
                self.bad += 1
                continue
            self.history.append(m)
            for w in list(self._waiters):
                pred, fut = w
                if not fut.done() and pred(m):
                    fut.set_result(m)
                    self._waiters.remove(w)

    async def connect(self, port: int) -> MavClient:
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", 0),
                                            remote_addr=("127.0.0.1", port))
        return self

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    def send_raw(self, data: bytes) -> None:
        self.write(data)

    # ------------------------------------------------------------------- waits
    def mark(self) -> int:
        return len(self.history)

    async def wait_msg(self, pred: Pred, timeout_s: float, since: int | None = None) -> Message:
        """The first message (at or after history index ``since``, default: from now) matching ``pred``."""
        if since is not None:
            for m in self.history[since:]:
                if pred(m):
                    return m
        fut: asyncio.Future[Message] = asyncio.get_running_loop().create_future()
        entry = (pred, fut)
        self._waiters.append(entry)
        try:
            async with asyncio.timeout(timeout_s):
                return await fut
        finally:
            if entry in self._waiters:
                self._waiters.remove(entry)

    async def wait_type(self, mtype: str, timeout_s: float, pred: Pred | None = None,
                        since: int | None = None) -> Message:
        return await self.wait_msg(lambda m: m.get_type() == mtype and (pred is None or pred(m)), timeout_s, since)

    async def command(self, command: int, *params: float, timeout_s: float = 3.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        mark = self.mark()
        self.mav.command_long_send(self.target_system, 1, command, 0, *p)
        ack = await self.wait_type("COMMAND_ACK", timeout_s, lambda m: m.command == command, since=mark)
        return int(ack.result)

    async def set_rate(self, msg_id: int, hz: float) -> int:
        return await self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    async def hello(self, timeout_s: float = 10.0) -> Message:
        """Announce ourselves (udpin needs a first datagram) and wait for the autopilot's heartbeat."""
        self.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        return await self.wait_type("HEARTBEAT", timeout_s, lambda m: m.get_srcComponent() == 1)

    async def param_set(self, name: str, value: float, ptype: int = mav.MAV_PARAM_TYPE_REAL32,
                        timeout_s: float = 3.0) -> float:
        mark = self.mark()
        self.mav.param_set_send(self.target_system, 1, name.encode(), value, ptype)
        pv = await self.wait_type("PARAM_VALUE", timeout_s, lambda m: m.param_id == name, since=mark)
        return float(pv.param_value)

    async def status_counters(self, timeout_s: float = 3.0) -> dict[str, int]:
        """Ask for the status STATUSTEXT report (REQUEST_MESSAGE 253) and parse its ``key=value`` drops."""
        mark = self.mark()
        result = await self.command(mav.MAV_CMD_REQUEST_MESSAGE, 253, timeout_s=timeout_s)
        assert result == mav.MAV_RESULT_ACCEPTED
        first = await self.wait_type("STATUSTEXT", timeout_s, lambda m: m.text.startswith("rx drop"), since=mark)
        idx = self.history.index(first)
        counters: dict[str, int] = {}
        for m in self.history[idx:]:
            if m.get_type() == "STATUSTEXT" and m.text.startswith("rx drop"):
                for tok in m.text.split()[2:]:
                    k, _, v = tok.partition("=")
                    counters[k] = int(v)
            if set(counters) >= {"crc", "junk", "trunc", "bad", "unk", "sig", "unsig", "flood", "ovf", "sp", "err"}:
                break
        return counters


def px4_mode(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 HEARTBEAT custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def roll_pitch_deg(q: tuple[float, float, float, float]) -> tuple[float, float]:
    w, x, y, z = q
    roll = math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))))
    return roll, pitch
