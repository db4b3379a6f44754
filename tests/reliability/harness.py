"""An in-process Daemon fed straight through its receive path (``Daemon._on_rx``), without a socket.

The daemon is built as ``companion run`` builds it (configs/companion/sim.toml), its link is a
:class:`FakeLink` that records every frame sent and answers COMMAND_LONG with an accepted
COMMAND_ACK (a minimal autopilot), and :class:`Autopilot` makes a PX4 autopilot's streams
(HEARTBEAT, HIGHRES_IMU, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ACTUATOR_OUTPUT_STATUS) on
the vehicle's clock. Must run inside an event loop (the daemon spawns tasks).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.config.service import load_service_config
from companion.link._mav import MAVLink, mav
from companion.link.transport import Peer
from companion.runtime.app import Daemon

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "companion" / "sim.toml"
G = 9.80665


class FakeLink:
    """Stands in for the UDP link: records what the daemon sends, acknowledges its commands."""

    bound_url = "udpin:127.0.0.1:0"

    def __init__(self, daemon: Daemon, ap_peer: Peer, ap: MAVLink) -> None:
        self.d = daemon
        self.peer = ap_peer
        self.ap = ap
        self.parser = MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser.robust_parsing = True
        self.sent: dict[int, int] = {}  # message id -> frames sent
        self.setpoint_frames: list[bytes] = []
        self.ack = True

    @property
    def has_destination(self) -> bool:
        return True

    @property
    def is_open(self) -> bool:
        return True

    def send_frames(self, frames: list[bytes]) -> None:
        # cheap (it runs inside the timed receive path): look at the message id only, decode later
        for f in frames:
            msgid = f[7] | f[8] << 8 | f[9] << 16 if f[0] == 0xFD else f[5]
            self.sent[msgid] = self.sent.get(msgid, 0) + 1
            if msgid == mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
                self.setpoint_frames.append(f)
            elif msgid == mav.MAVLINK_MSG_ID_COMMAND_LONG and self.ack:
                m = self.parser.decode(bytearray(f))
                ack = self.ap.command_ack_encode(m.command, mav.MAV_RESULT_ACCEPTED, 0, 0, m.get_srcSystem(),
                                                 m.get_srcComponent()).pack(self.ap)
                asyncio.get_running_loop().call_soon(self.d._on_rx, self.peer, bytes(ack))

    def setpoints(self) -> list[Any]:
        """Every SET_ATTITUDE_TARGET sent, decoded by pymavlink (CRC checked)."""
        p = MAVLink(None, srcSystem=1, srcComponent=1)
        return [p.decode(bytearray(f)) for f in self.setpoint_frames]

    def close(self) -> None:
        pass


def udp_peer(daemon: Daemon, port: int, datagram: bool = True) -> Peer:
    """A peer as the UDP link builds it (its own parser from the daemon's codec)."""
    return Peer(name=f"udp:127.0.0.1:{port}", parser=daemon.codec.new_parser(), datagram=datagram)


class Autopilot:
    """A hovering PX4 autopilot's streams, one ``tick()`` per 4 ms of vehicle time."""

    def __init__(self, sysid: int = 1, compid: int = 1, signing_key: bytes | None = None) -> None:
        self.mav = MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if signing_key is not None:
            from companion.link.signing import sign_outgoing

            sign_outgoing(self.mav, signing_key)
        self.t_us = 10_000_000
        self.k = 0

    def frame(self, msg: Any) -> bytes:
        return bytes(msg.pack(self.mav))

    def heartbeat(self, armed: bool = True, custom_mode: int = 3 << 16) -> bytes:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return self.frame(self.mav.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, custom_mode,
                                                    mav.MAV_STATE_ACTIVE, 3))

    def tick(self, accel_x: float = 0.0) -> bytes:
        """One datagram: IMU + attitude, a position every 5th, outputs every 2nd, HEARTBEAT every 250th."""
        self.k += 1
        self.t_us += 4000
        t_ms = self.t_us // 1000
        m = self.mav
        frames = [self.frame(m.highres_imu_encode(self.t_us, accel_x, 0.0, -G, 0.0, 0.0, 0.0, 0, 0, 0, 1000, 0, 0,
                                                  20.0, 0x3F, 0)),
                  self.frame(m.attitude_quaternion_encode(t_ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4))]
        if self.k % 5 == 0:
            frames.append(self.frame(m.local_position_ned_encode(t_ms, 0.0, 0.0, -1.5, 0.0, 0.0, 0.0)))
        if self.k % 2 == 0:
            frames.append(self.frame(m.actuator_output_status_encode(self.t_us, 4, [0.5] * 4 + [0.0] * 28)))
        if self.k % 250 == 0:
            frames.append(self.heartbeat())
        return b"".join(frames)

    def ping(self, seq: int) -> bytes:
        """A frame the daemon decodes and ignores: the resync probe."""
        return self.frame(self.mav.ping_encode(self.t_us, seq & 0xFFFFFFFF, 0, 0))


def make_daemon(*overrides: str) -> Daemon:
    cfg = load_service_config(CONFIG, ['link.url="udpin:127.0.0.1:0"', 'control.reaction="stop"', *overrides])
    return Daemon(cfg)


async def attach(d: Daemon, ap: Autopilot, ap_peer: Peer) -> FakeLink:
    """Wire the daemon to the loop and a FakeLink (as ``run()`` and the link task would)."""
    d._loop = asyncio.get_running_loop()
    d._stop = asyncio.Event()
    link = FakeLink(d, ap_peer, ap.mav)
    d.link = link  # type: ignore[assignment]
    return link


async def follow(d: Daemon, ap: Autopilot, ap_peer: Peer, warm_ticks: int = 500) -> None:
    """A real HEARTBEAT makes the daemon follow the autopilot; its streams are configured (acknowledged)
    and ``warm_ticks`` of hover data flow."""
    d._on_rx(ap_peer, ap.heartbeat())
    for _ in range(200):
        await asyncio.sleep(0)
        if d.encoder is not None:
            break
    assert d.encoder is not None, "the daemon did not configure the autopilot"
    for _ in range(warm_ticks):
        d._on_rx(ap_peer, ap.tick())
    await asyncio.sleep(0)


def tilt_deg(q: tuple[float, float, float, float]) -> float:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    x, y = x / n, y / n
    return math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y)))))


async def shutdown(d: Daemon) -> None:
    for t in list(d._tasks):
        t.cancel()
    await asyncio.sleep(0)
    if d._ts_store is not None:
        d._ts_store.close()


async def until(cond: Callable[[], bool], timeout_s: float) -> None:
    """Wait for a condition on a running daemon's state (polled every 10 ms), TimeoutError after ``timeout_s``."""
    async with asyncio.timeout(timeout_s):
        while not cond():  # noqa: ASYNC110 - the daemon's clock and authority: no event to wait on
            await asyncio.sleep(0.01)
