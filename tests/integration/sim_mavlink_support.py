"""Support for the MAVLink simulator's integration tests.

``SimProcess`` runs ``python -m companion.cli sim --mavlink ...`` as a child process
(killed by its PID on the way out); ``MavClient`` talks to it with pymavlink's parser
on an asyncio datagram endpoint and lets a test wait on messages with timeouts.
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import math
import os
import re
import signal
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mav

REPO = Path(__file__).resolve().parents[2]
# the first start after a change to sim/kernel.py recompiles the physics kernel (numba): be patient
READY_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 30.0
_READY = re.compile(r"mavlink-sim ready (\S+)")

Message = mav.MAVLink_message
Pred = Callable[[Message], bool]


def free_udp_port() -> int:
    """A currently free loopback UDP port (for peers that must listen first, e.g. MAVSDK udpin)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def url_port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


class SimProcess:
    """``companion sim --mavlink`` in a subprocess; stderr (the log) goes to ``log_path``."""

    def __init__(self, log_path: Path, *, mavlink: str, scenario: str = "ground", speed: float = 1.0,
                 autopilot: str = "px4", extra: list[str] | None = None) -> None:
        self.log_path = log_path
        self.args = [sys.executable, "-m", "companion.cli", "-v", "sim", "--scenario", scenario,
                     "--mavlink", mavlink, "--speed", str(speed), "--autopilot", autopilot, *(extra or [])]
        self.proc: asyncio.subprocess.Process | None = None
        self.url: str | None = None
        self.t_ready_wall: float | None = None
        self._log: Any = None

    async def start(self) -> str:
        self._log = self.log_path.open("wb")
        env = dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1")
        self.proc = await asyncio.create_subprocess_exec(*self.args, cwd=REPO, env=env,
                                                         stdout=asyncio.subprocess.PIPE, stderr=self._log)
        atexit.register(self.kill)  # even if a test is torn down mid-await (pytest-timeout)
        assert self.proc.stdout is not None
        async with asyncio.timeout(READY_TIMEOUT_S):
            while True:
                line = (await self.proc.stdout.readline()).decode()
                if not line:
                    raise RuntimeError(f"simulator exited before it was ready:\n{self.log_tail()}")
                m = _READY.search(line)
                if m:
                    self.url = m.group(1)
                    self.t_ready_wall = time.monotonic()
                    return self.url

    async def wait(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        assert self.proc is not None
        async with asyncio.timeout(timeout_s):
            return await self.proc.wait()

    async def stop(self, sig: int = signal.SIGINT, timeout_s: float = STOP_TIMEOUT_S) -> int:
        assert self.proc is not None
        if self.proc.returncode is None:
            self.proc.send_signal(sig)
        return await self.wait(timeout_s)

    def kill(self) -> None:
        """Last resort, by our child's PID only."""
        if self.proc is not None and self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.proc.pid, signal.SIGKILL)

    def log_tail(self, n: int = 40) -> str:
        if self._log is not None:
            self._log.flush()
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    async def __aenter__(self) -> SimProcess:
        try:
            await self.start()
        except BaseException:
            await self.__aexit__()  # __aexit__ is not called when __aenter__ fails: no orphan child
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        try:
            if self.proc is not None and self.proc.returncode is None:
                try:
                    await self.stop(timeout_s=10.0)
                except TimeoutError:
                    self.kill()
                    await self.proc.wait()
        finally:
            if self._log is not None:
                self._log.close()


class MavClient(asyncio.DatagramProtocol):
    """A GCS-like pymavlink peer on an asyncio UDP socket; keeps every message it receives."""

    def __init__(self, sysid: int = 255, compid: int = 190, signing_key: bytes | None = None) -> None:
        self.transport: asyncio.DatagramTransport | None = None
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if signing_key is not None:
            s = self.mav.signing
            s.secret_key = signing_key
            s.sign_outgoing = True
            s.link_id = 1
            s.timestamp = int((time.time() - 1420070400) * 100_000)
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
        self.mav.command_long_send(1, 1, command, 0, *p)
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
        self.mav.param_set_send(1, 1, name.encode(), value, ptype)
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
