"""Sockets: UDP (udpout / udpin) and a TCP server (tcpin), asyncio protocols only.

Each peer (UDP source address or TCP connection) gets its own parser and a token
bucket: a peer that floods is dropped at the door, before any parsing. Received
bytes go to the server through ``on_rx`` (which queues them, bounded); nothing is
parsed in the protocol callbacks.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

from companion.link._mav import MAVLink
from companion.link.codec import LinkCounters, bundle
from companion.link.urls import LinkKind, LinkUrl

log = logging.getLogger(__name__)

MAX_UDP_PEERS = 8  # udpin answers at most this many peers (least recently heard evicted)
RX_RATE_BYTES_S = 2_000_000.0  # per-peer budget; above it datagrams are dropped as a flood
RX_BURST_BYTES = 262_144.0
TCP_WRITE_LIMIT_BYTES = 262_144  # a client that does not read loses frames beyond this backlog
SOCKET_BUFFER_BYTES = 1 << 20


class TokenBucket:
    """Byte budget refilled at ``rate`` per second up to ``burst`` (wall clock)."""

    __slots__ = ("_t", "burst", "rate", "tokens")

    def __init__(self, rate: float, burst: float) -> None:
        self.rate = rate
        self.burst = burst
        self.tokens = burst
        self._t = time.monotonic()

    def take(self, n: int) -> bool:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self._t) * self.rate)
        self._t = now
        if self.tokens < n:
            return False
        self.tokens -= n
        return True


@dataclass(slots=True, eq=False)
class Peer:
    """One source of bytes: its parser state, its rate limit, what it said it is."""

    name: str
    parser: MAVLink
    datagram: bool  # UDP: frames never span datagrams
    bucket: TokenBucket = field(default_factory=lambda: TokenBucket(RX_RATE_BYTES_S, RX_BURST_BYTES))
    sysid: int | None = None
    compid: int | None = None
    mav_type: int | None = None


RxCallback = Callable[[Peer, bytes], None]
ParserFactory = Callable[[], MAVLink]


class Link:
    """Base: send bundles of frames to every destination; report received bytes."""

    def __init__(self, url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback) -> None:
        self.url = url
        self.counters = counters
        self._new_parser = new_parser
        self._on_rx = on_rx
        self.local_address: tuple[str, int] = (url.host, url.port)

    @property
    def has_destination(self) -> bool:
        raise NotImplementedError

    def send_frames(self, frames: list[bytes]) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    @property
    def bound_url(self) -> str:
        """The URL with the port the OS actually gave us (for ``:0``)."""
        host, port = self.local_address
        if self.url.kind is LinkKind.UDP_OUT:
            return str(self.url)
        return f"{self.url.kind.value}:{host}:{port}"


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self._link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._link._received(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable from a peer that went away: count, keep serving
        self._link.counters.tx_errors += 1
        log.debug("udp error: %s", exc)


class UdpLink(Link):
    def __init__(self, url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback) -> None:
        super().__init__(url, counters, new_parser, on_rx)
        self._transport: asyncio.DatagramTransport | None = None
        self._peers: OrderedDict[tuple[str, int], Peer] = OrderedDict()
        self._remote: tuple[str, int] | None = (url.host, url.port) if url.kind is LinkKind.UDP_OUT else None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER_BYTES)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
            if self.url.kind is LinkKind.UDP_IN:
                sock.bind((self.url.host, self.url.port))
            else:
                sock.bind((self.url.host, 0))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        transport, _ = await loop.create_datagram_endpoint(lambda: _UdpProtocol(self), sock=sock)
        self._transport = transport
        self.local_address = sock.getsockname()[:2]
        log.info("MAVLink %s bound to %s:%d", self.url.kind.value, *self.local_address)

    def _received(self, data: bytes, addr: tuple[str, int]) -> None:
        peer = self._peers.get(addr)
        if peer is None:
            peer = Peer(name=f"udp:{addr[0]}:{addr[1]}", parser=self._new_parser(), datagram=True)
            self._peers[addr] = peer
            if len(self._peers) > MAX_UDP_PEERS:
                old, _ = self._peers.popitem(last=False)
                log.info("MAVLink: forgetting peer %s:%d (more than %d peers)", *old, MAX_UDP_PEERS)
            log.info("MAVLink: new peer %s", peer.name)
        else:
            self._peers.move_to_end(addr)
        if not peer.bucket.take(len(data)):
            self.counters.rx_flood += 1
            return
        self._on_rx(peer, data)

    @property
    def has_destination(self) -> bool:
        return self._remote is not None or bool(self._peers)

    def send_frames(self, frames: list[bytes]) -> None:
        t = self._transport
        if t is None or not frames:
            return
        dests = [self._remote] if self._remote is not None else list(self._peers)
        if not dests:
            return
        for dgram in bundle(frames):
            for addr in dests:
                t.sendto(dgram, addr)

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class _TcpProtocol(asyncio.Protocol):
    def __init__(self, link: TcpServerLink) -> None:
        self._link = link
        self.transport: asyncio.Transport | None = None
        self.peer: Peer | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)
        addr = transport.get_extra_info("peername")
        name = f"tcp:{addr[0]}:{addr[1]}" if addr else "tcp:?"
        self.peer = Peer(name=name, parser=self._link._new_parser(), datagram=False)
        self._link._conns.add(self)
        log.info("MAVLink: TCP client %s connected", name)

    def data_received(self, data: bytes) -> None:
        peer = self.peer
        assert peer is not None
        if not peer.bucket.take(len(data)):
            self._link.counters.rx_flood += 1
            return
        self._link._on_rx(peer, data)

    def connection_lost(self, exc: Exception | None) -> None:
        self._link._conns.discard(self)
        log.info("MAVLink: TCP client %s disconnected", self.peer.name if self.peer else "?")


class TcpServerLink(Link):
    def __init__(self, url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback) -> None:
        super().__init__(url, counters, new_parser, on_rx)
        self._server: asyncio.Server | None = None
        self._conns: set[_TcpProtocol] = set()

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(lambda: _TcpProtocol(self), self.url.host, self.url.port,
                                                reuse_address=True)
        sock = self._server.sockets[0]
        self.local_address = sock.getsockname()[:2]
        log.info("MAVLink tcpin listening on %s:%d", *self.local_address)

    @property
    def has_destination(self) -> bool:
        return bool(self._conns)

    def send_frames(self, frames: list[bytes]) -> None:
        if not frames or not self._conns:
            return
        data = b"".join(frames)
        for c in list(self._conns):
            t = c.transport
            if t is None or t.is_closing():
                continue
            if t.get_write_buffer_size() > TCP_WRITE_LIMIT_BYTES:
                self.counters.tx_dropped += len(frames)
                continue
            t.write(data)

    def close(self) -> None:
        for c in list(self._conns):
            if c.transport is not None:
                c.transport.close()
        self._conns.clear()
        if self._server is not None:
            self._server.close()
            self._server = None


async def open_link(url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback) -> Link:
    link: UdpLink | TcpServerLink
    if url.kind is LinkKind.TCP_IN:
        link = TcpServerLink(url, counters, new_parser, on_rx)
    else:
        link = UdpLink(url, counters, new_parser, on_rx)
    await link.open()
    return link
