"""Link URLs in pymavlink / MAVSDK style: ``udpout:127.0.0.1:14540``, ``udpin://127.0.0.1:0``,
``tcpin:127.0.0.1:5760``. Loopback addresses only (docs/DESIGN.md, "Network rules")."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from enum import Enum


class LinkKind(Enum):
    UDP_OUT = "udpout"  # we send to HOST:PORT from an ephemeral port; replies come back to it
    UDP_IN = "udpin"  # we listen on HOST:PORT and answer every peer that has sent to us
    TCP_IN = "tcpin"  # we listen on HOST:PORT; every connected client gets the stream


_ALIASES = {"udpout": LinkKind.UDP_OUT, "udpin": LinkKind.UDP_IN, "udp": LinkKind.UDP_IN,
            "tcpin": LinkKind.TCP_IN}


@dataclass(frozen=True, slots=True)
class LinkUrl:
    kind: LinkKind
    host: str
    port: int  # 0 (udpin/tcpin only): the OS picks a free port

    def __str__(self) -> str:
        return f"{self.kind.value}:{self.host}:{self.port}"


def parse_url(url: str) -> LinkUrl:
    """Parse ``SCHEME:HOST:PORT`` or ``SCHEME://HOST:PORT``; ValueError with the reason."""
    text = url.strip()
    scheme, sep, rest = text.partition(":")
    if not sep or scheme.lower() not in _ALIASES:
        raise ValueError(f"MAVLink URL {url!r}: expected udpout:HOST:PORT, udpin:HOST:PORT or tcpin:HOST:PORT")
    kind = _ALIASES[scheme.lower()]
    rest = rest.removeprefix("//")
    host, sep, port_s = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"MAVLink URL {url!r}: missing HOST:PORT")
    host = host.strip("[]")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"MAVLink URL {url!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"MAVLink URL {url!r}: port out of range")
    if port == 0 and kind is LinkKind.UDP_OUT:
        raise ValueError(f"MAVLink URL {url!r}: udpout needs the peer's port")
    if host == "localhost":
        host = "127.0.0.1"
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"MAVLink URL {url!r}: {host!r} is not an IP address") from None
    if not addr.is_loopback:
        raise ValueError(f"MAVLink URL {url!r}: only loopback addresses are allowed (127.0.0.1)")
    if addr.version != 4:
        raise ValueError(f"MAVLink URL {url!r}: IPv4 loopback only")
    return LinkUrl(kind, host, port)
