"""Link URLs in pymavlink / MAVSDK style.

Network: ``SCHEME:HOST:PORT`` or ``SCHEME://HOST:PORT`` with SCHEME one of

* ``udpin`` (``udp``): listen on HOST:PORT, answer every peer that has sent to us;
* ``udpout``: send to HOST:PORT from an ephemeral port, accept replies on it;
* ``tcp`` (``tcpout``): a TCP client that connects to HOST:PORT (an autopilot, mavlink-router);
* ``tcpin``: a TCP server on HOST:PORT; every connected client gets the stream.

Serial: ``serial:/dev/ttyACM0:57600``, ``serial:///dev/ttyACM0:57600`` (MAVSDK) or the
bare ``/dev/ttyACM0:57600`` (pymavlink) or ``/dev/ttyACM0,57600`` (MAVProxy).

Any address is accepted: a vehicle's flight controller may sit on its own Ethernet
or Wi-Fi network. HOST is an IPv4 literal, an IPv6 literal in brackets
(``udpin:[::1]:14550``) or a hostname; hostnames are resolved when the link opens
(asyncio's resolver, off the loop), not here. What is refused is what the transports
cannot do: broadcast and multicast (the links speak to single peers), and the
unspecified address (0.0.0.0, ::) as a destination. Defaults and examples use loopback.
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from enum import Enum


class LinkKind(Enum):
    UDP_OUT = "udpout"  # we send to HOST:PORT from an ephemeral port; replies come back to it
    UDP_IN = "udpin"  # we listen on HOST:PORT and answer every peer that has sent to us
    TCP_OUT = "tcp"  # we connect to HOST:PORT (client); one peer
    TCP_IN = "tcpin"  # we listen on HOST:PORT; every connected client gets the stream
    SERIAL = "serial"  # a serial device at a baud rate

    @property
    def listens(self) -> bool:
        """HOST:PORT is ours (a local address to bind), not the peer's."""
        return self in (LinkKind.UDP_IN, LinkKind.TCP_IN)


_SCHEMES = {"udpout": LinkKind.UDP_OUT, "udpin": LinkKind.UDP_IN, "udp": LinkKind.UDP_IN,
            "tcp": LinkKind.TCP_OUT, "tcpout": LinkKind.TCP_OUT, "tcpin": LinkKind.TCP_IN,
            "serial": LinkKind.SERIAL}
_EXPECTED = ("expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, "
             "serial:/dev/ttyX:BAUD or /dev/ttyX:BAUD")
# RFC 1123 host names: dot-separated labels of letters, digits and inner hyphens
_HOSTNAME = re.compile(r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}"
                       r"[A-Za-z0-9])?)*\.?$")
MAX_BAUD_BPS = 20_000_000  # far above any UART; a larger number is a typo


@dataclass(frozen=True, slots=True)
class LinkUrl:
    """A parsed link URL. Network kinds use ``host``/``port``; serial uses ``device``/``baud_bps``."""

    kind: LinkKind
    host: str = ""  # IP literal (IPv6 without brackets) or hostname
    port: int = 0  # 0 (udpin/tcpin only): the OS picks a free port
    device: str = ""  # serial only: /dev/ttyACM0, COM3, ...
    baud_bps: int = 0  # serial only

    @property
    def is_serial(self) -> bool:
        return self.kind is LinkKind.SERIAL

    def with_port(self, port: int) -> LinkUrl:
        return LinkUrl(self.kind, self.host, port, self.device, self.baud_bps)

    def __str__(self) -> str:
        if self.kind is LinkKind.SERIAL:
            return f"serial:{self.device}:{self.baud_bps}"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.kind.value}:{host}:{self.port}"


def parse_url(url: str) -> LinkUrl:
    """Parse a link URL (module docstring); ValueError naming what is wrong."""
    text = url.strip()
    if not text:
        raise ValueError(f"MAVLink URL {url!r} is empty: {_EXPECTED}")
    if text.startswith("/"):
        return _parse_serial(url, text)
    scheme, sep, rest = text.partition(":")
    if not sep:
        raise ValueError(f"MAVLink URL {url!r} has no scheme: {_EXPECTED}")
    kind = _SCHEMES.get(scheme.lower())
    if kind is None:
        raise ValueError(f"MAVLink URL {url!r}: unknown scheme {scheme!r}; {_EXPECTED}")
    rest = rest.removeprefix("//")
    if kind is LinkKind.SERIAL:
        return _parse_serial(url, rest)
    return _parse_network(url, kind, rest)


def _parse_serial(url: str, rest: str) -> LinkUrl:
    # DEVICE:BAUD, or MAVProxy's DEVICE,BAUD
    device, sep, baud_s = rest.rpartition(",") if "," in rest else rest.rpartition(":")
    if not sep or not device:
        raise ValueError(f"MAVLink URL {url!r}: a serial link needs DEVICE:BAUD, e.g. serial:/dev/ttyACM0:57600")
    try:
        baud = int(baud_s)
    except ValueError:
        raise ValueError(f"MAVLink URL {url!r}: baud rate {baud_s!r} is not a number") from None
    if not 0 < baud <= MAX_BAUD_BPS:
        raise ValueError(f"MAVLink URL {url!r}: baud rate {baud} is out of range (1..{MAX_BAUD_BPS})")
    if any(c.isspace() for c in device):
        raise ValueError(f"MAVLink URL {url!r}: serial device {device!r} contains white space")
    return LinkUrl(LinkKind.SERIAL, device=device, baud_bps=baud)


def _parse_network(url: str, kind: LinkKind, rest: str) -> LinkUrl:
    if rest.startswith("["):
        host, close, tail = rest[1:].partition("]")
        if not close:
            raise ValueError(f"MAVLink URL {url!r}: unclosed '[' in the IPv6 address")
        if not tail.startswith(":"):
            raise ValueError(f"MAVLink URL {url!r}: missing :PORT after [{host}]")
        port_s = tail[1:]
        bracketed = True
    else:
        host, sep, port_s = rest.rpartition(":")
        if not sep:
            raise ValueError(f"MAVLink URL {url!r}: missing :PORT (expected {kind.value}:HOST:PORT)")
        if not host:
            raise ValueError(f"MAVLink URL {url!r}: missing HOST (expected {kind.value}:HOST:PORT)")
        if ":" in host:
            raise ValueError(f"MAVLink URL {url!r}: an IPv6 address goes in brackets, e.g. udpin:[::1]:14550")
        bracketed = False
    if not port_s:
        raise ValueError(f"MAVLink URL {url!r}: missing port")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"MAVLink URL {url!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"MAVLink URL {url!r}: port {port} is out of range (0..65535)")
    if port == 0 and not kind.listens:
        raise ValueError(f"MAVLink URL {url!r}: {kind.value} needs the peer's port (0 only for udpin/tcpin)")
    if host.lower() == "localhost":
        host = "127.0.0.1"  # not left to the resolver: it may answer ::1 first
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        if bracketed:
            raise ValueError(f"MAVLink URL {url!r}: {host!r} is not an IPv6 address") from None
        if not _HOSTNAME.match(host) or host.replace(".", "").isdigit():
            raise ValueError(f"MAVLink URL {url!r}: {host!r} is neither an IP address nor a host name") from None
        return LinkUrl(kind, host, port)
    if bracketed and addr.version != 6:
        raise ValueError(f"MAVLink URL {url!r}: brackets are for IPv6 addresses only")
    if addr.is_multicast or (addr.version == 4 and addr == ipaddress.IPv4Address("255.255.255.255")):
        raise ValueError(f"MAVLink URL {url!r}: {host} is a broadcast/multicast address; links speak to single peers")
    if addr.is_unspecified and not kind.listens:
        raise ValueError(f"MAVLink URL {url!r}: {host} is not a destination ({kind.value} needs the peer's address)")
    return LinkUrl(kind, addr.compressed, port)
