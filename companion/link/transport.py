"""Links: UDP (udpin / udpout), TCP server (tcpin) and client (tcp), serial; asyncio only.

Each peer (UDP source address, TCP connection, the serial device) gets its own parser
and a token bucket: a peer that floods is dropped at the door, before any parsing.
Received bytes go to the owner through ``on_rx`` (which queues them, bounded); nothing
is parsed in the protocol callbacks.

Every link has ``open()``, ``close()`` (idempotent), ``send_frames()``,
``has_destination`` and ``bound_url``. A link that ends by itself (the TCP server we
connected to went away, the serial device was unplugged, the socket failed) sets its
``lost`` event, records ``lost_reason`` and calls ``on_lost`` once; ``close()`` does
neither. A lost link stays lost: the owner opens a new one, e.g. with
:class:`LinkKeeper`, which reopens with a capped exponential backoff.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import os
import socket
import termios
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import serial

from companion.link._mav import MAVLink
from companion.link.codec import LinkCounters, bundle
from companion.link.urls import LinkKind, LinkUrl

log = logging.getLogger(__name__)

MAX_UDP_PEERS = 8  # udpin answers at most this many peers (least recently heard evicted)
RX_RATE_BYTES_S = 2_000_000.0  # per-peer budget; above it datagrams are dropped as a flood
RX_BURST_BYTES = 262_144.0
TCP_WRITE_LIMIT_BYTES = 262_144  # a client that does not read loses frames beyond this backlog
SOCKET_BUFFER_BYTES = 1 << 20
UDP_READS_PER_WAKEUP = 8  # datagrams read per readiness callback (the loop's other callbacks wait no longer)
UDP_READ_BYTES = 65536  # a UDP datagram's largest payload fits
RESOLVE_TIMEOUT_S = 5.0  # a host name the resolver cannot answer in this time is an open failure
TCP_CONNECT_TIMEOUT_S = 5.0  # an autopilot that does not accept in this time is down (retry with backoff)
SERIAL_OPEN_TIMEOUT_S = 5.0  # some USB adapters stall open(2) while they enumerate
SERIAL_READ_BYTES = 4096
# Frames queued for a serial port beyond this much line time are dropped (counted): at 57600 baud
# a deep queue means setpoints arriving seconds late, which is worse than losing them.
SERIAL_MAX_BACKLOG_S = 0.25
SERIAL_MIN_BACKLOG_BYTES = 2048  # at least a few whole frames, whatever the baud rate
# A link must stay up this long before the reconnect backoff starts again from its initial delay:
# a peer that accepts and drops at once must not be hammered at the shortest interval.
LINK_STABLE_S = 5.0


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
LostCallback = Callable[["Link", str], None]  # (the link, why) -- called once, in the loop


class Link:
    """Base: send bundles of frames to every destination; report received bytes and loss."""

    def __init__(self, url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback,
                 on_lost: LostCallback | None = None) -> None:
        self.url = url
        self.counters = counters
        self._new_parser = new_parser
        self._on_rx = on_rx
        self._on_lost = on_lost
        self.local_address: tuple[str, int] = (url.host, url.port)
        self.lost = asyncio.Event()  # set once when the link ends by itself (not by close())
        self.lost_reason: str | None = None
        self._opened = False
        self._closed = False

    async def open(self) -> None:
        """Open the link; OSError (with the reason) if it cannot be opened. Once only."""
        if self._opened:
            raise RuntimeError(f"{self.url}: open() called twice (open a new link to reconnect)")
        self._opened = True
        await self._open()

    async def _open(self) -> None:
        raise NotImplementedError

    @property
    def is_open(self) -> bool:
        return self._opened and not self._closed and not self.lost.is_set()

    @property
    def has_destination(self) -> bool:
        raise NotImplementedError

    def send_frames(self, frames: list[bytes]) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Release the socket / device; safe to call more than once, and after a loss."""
        if self._closed:
            return
        self._closed = True
        self._release()

    def _release(self) -> None:
        raise NotImplementedError

    def _mark_lost(self, reason: str) -> None:
        """The link ended by itself: release it, tell the owner once."""
        if self._closed or self.lost.is_set():
            return
        self.lost_reason = reason
        self.lost.set()
        log.warning("MAVLink %s lost: %s", self.url, reason)
        try:
            self._release()
        finally:  # the owner hears of the loss even if releasing a dead device fails
            if self._on_lost is not None:
                self._on_lost(self, reason)

    @property
    def bound_url(self) -> str:
        """The URL with the port the OS actually gave us (for ``:0``)."""
        if not self.url.kind.listens:
            return str(self.url)
        host, port = self.local_address[:2]
        return str(LinkUrl(self.url.kind, host, port))


async def _resolve(url: LinkUrl, socktype: int) -> tuple[int, tuple[Any, ...]]:
    """(address family, socket address) of ``url``'s HOST:PORT; the resolver runs off the loop."""
    loop = asyncio.get_running_loop()
    flags = socket.AI_PASSIVE if url.kind.listens else 0
    try:
        async with asyncio.timeout(RESOLVE_TIMEOUT_S):
            infos = await loop.getaddrinfo(url.host, url.port, type=socktype, flags=flags)
    except TimeoutError:
        raise TimeoutError(f"{url}: resolving {url.host!r} took longer than {RESOLVE_TIMEOUT_S} s") from None
    except socket.gaierror as e:
        raise OSError(f"{url}: cannot resolve {url.host!r}: {e}") from e
    if not infos:
        raise OSError(f"{url}: {url.host!r} has no address")
    family, _type, _proto, _canon, sockaddr = infos[0]
    return family, sockaddr


def _local_for(remote: tuple[Any, ...], family: int) -> str:
    """Where udpout binds: loopback for a loopback peer (nothing else can reach the port), else any."""
    if ipaddress.ip_address(remote[0]).is_loopback:
        return "::1" if family == socket.AF_INET6 else "127.0.0.1"
    return "::" if family == socket.AF_INET6 else "0.0.0.0"


def _name(prefix: str, addr: tuple[Any, ...] | None) -> str:
    return f"{prefix}:{addr[0]}:{addr[1]}" if addr else f"{prefix}:?"


class _UdpProtocol(asyncio.DatagramProtocol):
    """Each readiness callback reads what the socket already holds, up to UDP_READS_PER_WAKEUP datagrams
    (asyncio reads one per loop iteration: an autopilot's IMU frame arrives as several datagrams, each
    costing a loop iteration, an epoll call and a callback of its own); the order is the socket's."""

    def __init__(self, link: UdpLink, sock: socket.socket) -> None:
        self._link = link
        self._sock = sock

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        link = self._link
        link._received(data, addr)
        sock = self._sock
        for _ in range(UDP_READS_PER_WAKEUP - 1):
            if link._transport is None:
                return  # closed meanwhile
            try:
                data, addr = sock.recvfrom(UDP_READ_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # as asyncio's own read would report it
                self.error_received(exc)
                return
            link._received(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable from a peer that went away: count, keep serving
        self._link.counters.tx_errors += 1
        log.debug("udp error: %s", exc)

    def connection_lost(self, exc: Exception | None) -> None:
        self._link._mark_lost(f"socket closed: {exc}" if exc else "socket closed")


class UdpLink(Link):
    """``udpin`` (answers every peer heard, up to MAX_UDP_PEERS) or ``udpout`` (one fixed peer)."""

    def __init__(self, url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback,
                 on_lost: LostCallback | None = None) -> None:
        if url.kind not in (LinkKind.UDP_IN, LinkKind.UDP_OUT):
            raise ValueError(f"UdpLink needs a udpin/udpout URL, got {url}")
        super().__init__(url, counters, new_parser, on_rx, on_lost)
        self._transport: asyncio.DatagramTransport | None = None
        self._peers: OrderedDict[tuple[Any, ...], Peer] = OrderedDict()
        self._remote: tuple[Any, ...] | None = None

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        family, sockaddr = await _resolve(self.url, socket.SOCK_DGRAM)
        if self.url.kind is LinkKind.UDP_IN:
            local: tuple[Any, ...] = sockaddr
        else:
            self._remote = sockaddr
            local = (_local_for(sockaddr, family), 0)
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER_BYTES)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
            sock.setblocking(False)
            sock.bind(local)
        except OSError as e:
            sock.close()
            raise OSError(e.errno, f"{self.url}: cannot bind {local[0]}:{local[1]}: {e.strerror}") from e
        transport, _ = await loop.create_datagram_endpoint(lambda: _UdpProtocol(self, sock), sock=sock)
        self._transport = transport
        self.local_address = sock.getsockname()[:2]
        log.info("MAVLink %s bound to %s:%d", self.url.kind.value, *self.local_address)

    def _received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        peer = self._peers.get(addr)
        if peer is None:
            peer = Peer(name=_name("udp", addr), parser=self._new_parser(), datagram=True)
            self._peers[addr] = peer
            if len(self._peers) > MAX_UDP_PEERS:
                old, _ = self._peers.popitem(last=False)
                log.info("MAVLink: forgetting peer %s:%d (more than %d peers)", old[0], old[1], MAX_UDP_PEERS)
            log.info("MAVLink: new peer %s", peer.name)
        else:
            self._peers.move_to_end(addr)
        if not peer.bucket.take(len(data)):
            self.counters.rx_flood += 1
            return
        self._on_rx(peer, data)

    @property
    def has_destination(self) -> bool:
        return self._transport is not None and (self._remote is not None or bool(self._peers))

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

    def _release(self) -> None:
        if self._transport is not None:
            t, self._transport = self._transport, None
            t.close()


def _write_limited(t: asyncio.Transport, data: bytes, n_frames: int, counters: LinkCounters) -> None:
    """Write unless the peer is not reading: beyond the backlog limit the frames are dropped (counted)."""
    if t.is_closing():
        return
    if t.get_write_buffer_size() > TCP_WRITE_LIMIT_BYTES:
        counters.tx_dropped += n_frames
        return
    t.write(data)


class _TcpServerProtocol(asyncio.Protocol):
    def __init__(self, link: TcpServerLink) -> None:
        self._link = link
        self.transport: asyncio.Transport | None = None
        self.peer: Peer | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)
        self.peer = Peer(name=_name("tcp", transport.get_extra_info("peername")), parser=self._link._new_parser(),
                         datagram=False)
        self._link._conns.add(self)
        log.info("MAVLink: TCP client %s connected", self.peer.name)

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
    """``tcpin``: every connected client gets the stream. Clients come and go; the server is never lost."""

    def __init__(self, url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback,
                 on_lost: LostCallback | None = None) -> None:
        if url.kind is not LinkKind.TCP_IN:
            raise ValueError(f"TcpServerLink needs a tcpin URL, got {url}")
        super().__init__(url, counters, new_parser, on_rx, on_lost)
        self._server: asyncio.Server | None = None
        self._conns: set[_TcpServerProtocol] = set()

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        family, sockaddr = await _resolve(self.url, socket.SOCK_STREAM)
        self._server = await loop.create_server(lambda: _TcpServerProtocol(self), sockaddr[0], sockaddr[1],
                                                family=family, reuse_address=True)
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
            if c.transport is not None:
                _write_limited(c.transport, data, len(frames), self.counters)

    def _release(self) -> None:
        for c in list(self._conns):
            if c.transport is not None:
                c.transport.close()
        self._conns.clear()
        if self._server is not None:
            s, self._server = self._server, None
            s.close()


class _TcpClientProtocol(asyncio.Protocol):
    def __init__(self, link: TcpClientLink) -> None:
        self._link = link

    def data_received(self, data: bytes) -> None:
        self._link._received(data)

    def eof_received(self) -> bool | None:
        return None  # close our side too: the server will not talk to us again

    def connection_lost(self, exc: Exception | None) -> None:
        self._link._mark_lost(f"connection closed: {exc}" if exc else "connection closed by the peer")


class TcpClientLink(Link):
    """``tcp``: one connection to an autopilot or a router; its closing is a loss."""

    def __init__(self, url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback,
                 on_lost: LostCallback | None = None) -> None:
        if url.kind is not LinkKind.TCP_OUT:
            raise ValueError(f"TcpClientLink needs a tcp URL, got {url}")
        super().__init__(url, counters, new_parser, on_rx, on_lost)
        self._transport: asyncio.Transport | None = None
        self._peer: Peer | None = None

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(TCP_CONNECT_TIMEOUT_S):
                transport, _ = await loop.create_connection(lambda: _TcpClientProtocol(self), self.url.host,
                                                            self.url.port)
        except TimeoutError:
            raise TimeoutError(f"{self.url}: no connection within {TCP_CONNECT_TIMEOUT_S} s") from None
        except OSError as e:
            raise OSError(e.errno, f"{self.url}: cannot connect: {e.strerror or e}") from e
        self._transport = cast(asyncio.Transport, transport)
        if self._closed or self.lost.is_set():  # closed (or refused) while connecting
            self._transport.close()
            self._transport = None
            return
        self.local_address = transport.get_extra_info("sockname")[:2]
        self._peer = Peer(name=_name("tcp", transport.get_extra_info("peername")), parser=self._new_parser(),
                          datagram=False)
        log.info("MAVLink tcp connected to %s", self._peer.name)

    def _received(self, data: bytes) -> None:
        peer = self._peer
        if peer is None:
            return
        if not peer.bucket.take(len(data)):
            self.counters.rx_flood += 1
            return
        self._on_rx(peer, data)

    @property
    def has_destination(self) -> bool:
        return self._transport is not None and not self._transport.is_closing()

    def send_frames(self, frames: list[bytes]) -> None:
        if frames and self._transport is not None:
            _write_limited(self._transport, b"".join(frames), len(frames), self.counters)

    def _release(self) -> None:
        if self._transport is not None:
            t, self._transport = self._transport, None
            t.close()


class SerialLink(Link):
    """``serial``: a UART (USB CDC-ACM, FTDI, a Pi's ttyAMA0) at a fixed baud rate, 8N1, no flow control.

    pyserial opens the port and sets termios (raw mode, baud, exclusive lock); the bytes then go
    through the event loop directly (``add_reader`` / ``add_writer`` on its non-blocking fd) rather
    than through pyserial-asyncio: one dependency less, and the same bounded write backlog policy
    as TCP, sized in line time because a serial link is slow.
    """

    def __init__(self, url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback,
                 on_lost: LostCallback | None = None) -> None:
        if url.kind is not LinkKind.SERIAL:
            raise ValueError(f"SerialLink needs a serial URL, got {url}")
        super().__init__(url, counters, new_parser, on_rx, on_lost)
        self._port: serial.Serial | None = None
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wbuf = bytearray()
        self._writing = False
        # 10 bits per byte on the wire (start, 8 data, stop)
        self.backlog_limit_bytes = max(SERIAL_MIN_BACKLOG_BYTES, int(url.baud_bps / 10 * SERIAL_MAX_BACKLOG_S))
        self._peer = Peer(name=f"serial:{url.device}", parser=new_parser(), datagram=False)

    def _open_port(self) -> serial.Serial:
        port = serial.Serial()
        port.port = self.url.device
        port.baudrate = self.url.baud_bps
        port.bytesize = serial.EIGHTBITS
        port.parity = serial.PARITY_NONE
        port.stopbits = serial.STOPBITS_ONE
        port.xonxoff = False  # MAVLink is binary: 0x11/0x13 are data
        port.rtscts = False
        port.timeout = 0  # non-blocking: the loop decides when to read
        port.write_timeout = 0
        port.exclusive = True  # a second process on the same UART would steal half of each frame
        port.open()
        return port

    async def _open(self) -> None:
        self._loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(SERIAL_OPEN_TIMEOUT_S):
                # open(2) and the termios calls are quick on a healthy port but may stall on a USB adapter
                port = await asyncio.to_thread(self._open_port)
        except TimeoutError:
            raise TimeoutError(f"{self.url}: opening the port took longer than {SERIAL_OPEN_TIMEOUT_S} s") from None
        except serial.SerialException as e:
            raise OSError(getattr(e, "errno", None), f"{self.url}: {e}") from e
        if self._closed:
            port.close()
            return
        self._port = port
        self._fd = port.fileno()
        self._loop.add_reader(self._fd, self._on_readable)
        log.info("MAVLink serial %s open at %d baud", self.url.device, self.url.baud_bps)

    def _on_readable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            data = os.read(fd, SERIAL_READ_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as e:  # EIO: the device is gone (USB unplugged, pty master closed)
            self._mark_lost(f"read failed: {e}")
            return
        if not data:  # readable but nothing to read: hang-up
            self._mark_lost("device disconnected")
            return
        if not self._peer.bucket.take(len(data)):
            self.counters.rx_flood += 1
            return
        self._on_rx(self._peer, data)

    @property
    def has_destination(self) -> bool:
        return self._fd is not None

    def send_frames(self, frames: list[bytes]) -> None:
        if not frames or self._fd is None:
            return
        data = b"".join(frames)
        if len(self._wbuf) + len(data) > self.backlog_limit_bytes:
            self.counters.tx_dropped += len(frames)  # whole frames only: a partial frame would corrupt the stream
            return
        self._wbuf += data
        if not self._writing:
            self._flush_wbuf()

    def _flush_wbuf(self) -> None:
        fd = self._fd
        if fd is None:
            return
        while self._wbuf:
            try:
                n = os.write(fd, self._wbuf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                self._mark_lost(f"write failed: {e}")
                return
            del self._wbuf[:n]
        want_writer = bool(self._wbuf)
        if want_writer != self._writing and self._loop is not None:
            if want_writer:
                self._loop.add_writer(fd, self._flush_wbuf)
            else:
                self._loop.remove_writer(fd)
            self._writing = want_writer

    def _release(self) -> None:
        fd, port = self._fd, self._port
        self._fd, self._port = None, None
        self._wbuf.clear()
        if fd is not None and self._loop is not None:
            self._loop.remove_reader(fd)
            if self._writing:
                self._loop.remove_writer(fd)
        self._writing = False
        if port is not None:
            # discard unsent output first: close(2) on a tty otherwise waits for it to drain (up to 30 s)
            with contextlib.suppress(OSError, termios.error, serial.SerialException):  # EIO once the device is gone
                port.reset_output_buffer()
            with contextlib.suppress(OSError):
                port.close()


_LINKS: dict[LinkKind, type[Link]] = {LinkKind.UDP_IN: UdpLink, LinkKind.UDP_OUT: UdpLink,
                                      LinkKind.TCP_IN: TcpServerLink, LinkKind.TCP_OUT: TcpClientLink,
                                      LinkKind.SERIAL: SerialLink}


def make_link(url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback,
              on_lost: LostCallback | None = None) -> Link:
    """The (unopened) link for ``url``'s kind."""
    return _LINKS[url.kind](url, counters, new_parser, on_rx, on_lost)


async def open_link(url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback,
                    on_lost: LostCallback | None = None) -> Link:
    """Make and open the link for ``url``; OSError (naming the URL) if it cannot be opened."""
    link = make_link(url, counters, new_parser, on_rx, on_lost)
    try:
        await link.open()
    except BaseException:
        link.close()
        raise
    return link


@dataclass(slots=True)
class Backoff:
    """Capped exponential delay between reconnection attempts: initial, x factor, ..., max."""

    initial_s: float = 0.5
    max_s: float = 10.0
    factor: float = 2.0
    _next_s: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        if not (0 < self.initial_s <= self.max_s and self.factor >= 1.0):
            raise ValueError(f"backoff needs 0 < initial_s <= max_s and factor >= 1, got {self}")
        self._next_s = self.initial_s

    def next_delay_s(self) -> float:
        d = self._next_s
        self._next_s = min(self.max_s, self._next_s * self.factor)
        return d

    def reset(self) -> None:
        self._next_s = self.initial_s


class LinkKeeper:
    """Keeps one link to ``url`` open: opens it, waits for its loss, reopens after a capped backoff.

    ``run()`` runs until cancelled (it closes the link on the way out). ``link`` is the open
    link or None while down; ``up`` is set while a link is open. ``on_up(link)`` / ``on_down(reason)``
    report each change once. Use ``send_frames`` to send on whatever link is up (dropped while down).
    """

    def __init__(self, url: LinkUrl, counters: LinkCounters, new_parser: ParserFactory, on_rx: RxCallback, *,
                 backoff: Backoff | None = None, on_up: Callable[[Link], None] | None = None,
                 on_down: Callable[[str], None] | None = None, stable_s: float = LINK_STABLE_S) -> None:
        self.url = url
        self.stable_s = stable_s
        self.counters = counters
        self._new_parser = new_parser
        self._on_rx = on_rx
        self.backoff = backoff if backoff is not None else Backoff()
        self._on_up = on_up
        self._on_down = on_down
        self.link: Link | None = None
        self.up = asyncio.Event()
        self.opens = 0  # successful opens (1 + reconnections)
        self.failures = 0  # failed open attempts

    def send_frames(self, frames: list[bytes]) -> bool:
        """Send on the current link; False (nothing sent) while the link is down."""
        link = self.link
        if link is None or not link.is_open:
            return False
        link.send_frames(frames)
        return True

    async def run(self) -> None:
        failing = False
        try:
            while True:
                try:
                    link = await open_link(self.url, self.counters, self._new_parser, self._on_rx)
                except OSError as e:
                    self.failures += 1
                    delay = self.backoff.next_delay_s()
                    # logged once when the link starts failing, then quietly until it comes back
                    log.log(logging.DEBUG if failing else logging.WARNING, "MAVLink %s: %s; retrying in %.1f s",
                            self.url, e, delay)
                    failing = True
                    await asyncio.sleep(delay)
                    continue
                failing = False
                t_up_s = time.monotonic()
                self.link = link
                self.opens += 1
                self.up.set()
                log.info("MAVLink %s up (%s)", self.url, link.bound_url)
                if self._on_up is not None:
                    self._on_up(link)
                try:
                    await link.lost.wait()
                finally:
                    self.up.clear()
                    self.link = None
                    link.close()
                reason = link.lost_reason or "lost"
                if time.monotonic() - t_up_s >= self.stable_s:
                    self.backoff.reset()
                if self._on_down is not None:
                    self._on_down(reason)
                await asyncio.sleep(self.backoff.next_delay_s())
        finally:
            if self.link is not None:
                self.link.close()
                self.link = None
            self.up.clear()
