"""Link URLs: every scheme parses, any unicast address is accepted (parse only, nothing is
opened), and bad URLs raise a ValueError that names what is wrong."""

from __future__ import annotations

import ipaddress

import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.link.urls import LinkKind, LinkUrl, parse_url


@pytest.mark.parametrize(
    ("url", "kind", "host", "port"),
    [
        ("udpout:127.0.0.1:14540", LinkKind.UDP_OUT, "127.0.0.1", 14540),
        ("udpout://127.0.0.1:14540", LinkKind.UDP_OUT, "127.0.0.1", 14540),
        ("udpin://127.0.0.1:0", LinkKind.UDP_IN, "127.0.0.1", 0),
        ("udp:127.0.0.1:14550", LinkKind.UDP_IN, "127.0.0.1", 14550),
        ("tcpin:localhost:5760", LinkKind.TCP_IN, "127.0.0.1", 5760),
        ("tcpin://127.0.0.1:0", LinkKind.TCP_IN, "127.0.0.1", 0),
        ("tcp:127.0.0.1:5760", LinkKind.TCP_OUT, "127.0.0.1", 5760),
        ("tcpout://127.0.0.1:5760", LinkKind.TCP_OUT, "127.0.0.1", 5760),
        ("UDPIN:127.0.0.1:14550", LinkKind.UDP_IN, "127.0.0.1", 14550),
        ("  udpin:127.0.0.1:14550\n", LinkKind.UDP_IN, "127.0.0.1", 14550),
        # a vehicle's own network: the product never refuses a unicast address
        ("udpout:192.168.144.10:14550", LinkKind.UDP_OUT, "192.168.144.10", 14550),
        ("tcp:10.41.1.1:5760", LinkKind.TCP_OUT, "10.41.1.1", 5760),
        ("udpin:0.0.0.0:14540", LinkKind.UDP_IN, "0.0.0.0", 14540),
        ("tcpin:0.0.0.0:5760", LinkKind.TCP_IN, "0.0.0.0", 5760),
        ("udpin:[::1]:14550", LinkKind.UDP_IN, "::1", 14550),
        ("udpout:[fd00:0:0::7]:14550", LinkKind.UDP_OUT, "fd00::7", 14550),
        ("tcpin:[::]:5760", LinkKind.TCP_IN, "::", 5760),
        # host names are kept as written and resolved when the link opens
        ("tcp:flight-controller.local:5760", LinkKind.TCP_OUT, "flight-controller.local", 5760),
        ("udpout:router:14550", LinkKind.UDP_OUT, "router", 14550),
    ],
)
def test_network_urls_parse(url: str, kind: LinkKind, host: str, port: int) -> None:
    u = parse_url(url)
    assert (u.kind, u.host, u.port) == (kind, host, port)
    assert not u.is_serial and u.device == "" and u.baud_bps == 0
    assert parse_url(str(u)) == u  # the canonical form parses back to the same URL


@pytest.mark.parametrize(
    ("url", "device", "baud"),
    [
        ("serial:/dev/ttyACM0:57600", "/dev/ttyACM0", 57600),
        ("serial:///dev/ttyACM0:57600", "/dev/ttyACM0", 57600),  # MAVSDK
        ("/dev/ttyUSB0:921600", "/dev/ttyUSB0", 921600),  # pymavlink
        ("SERIAL:/dev/serial/by-id/usb-ArduPilot_Pixhawk6X-if00:115200",
         "/dev/serial/by-id/usb-ArduPilot_Pixhawk6X-if00", 115200),
        ("serial:COM3:57600", "COM3", 57600),
    ],
)
def test_serial_urls_parse(url: str, device: str, baud: int) -> None:
    u = parse_url(url)
    assert (u.kind, u.device, u.baud_bps) == (LinkKind.SERIAL, device, baud)
    assert u.is_serial and str(u) == f"serial:{device}:{baud}"
    assert parse_url(str(u)) == u


@pytest.mark.parametrize(
    ("url", "why"),
    [
        ("", "empty"),
        ("127.0.0.1:14550", "unknown scheme"),
        ("udpin", "no scheme"),
        ("ftp:127.0.0.1:21", "unknown scheme 'ftp'"),
        ("udpin:127.0.0.1", "missing :PORT"),
        ("udpin::14550", "missing HOST"),
        ("udpin:127.0.0.1:", "missing port"),
        ("udpin:127.0.0.1:x", "port 'x' is not a number"),
        ("udpin:127.0.0.1:65536", "out of range"),
        ("udpin:127.0.0.1:-1", "out of range"),
        ("udpout:127.0.0.1:0", "needs the peer's port"),
        ("tcp:127.0.0.1:0", "needs the peer's port"),
        ("udpout:0.0.0.0:14550", "is not a destination"),
        ("tcp:[::]:5760", "is not a destination"),
        ("udpout:255.255.255.255:14550", "broadcast"),
        ("udpin:255.255.255.255:1", "broadcast"),
        ("udpout:239.255.0.1:14550", "multicast"),
        ("udpin:::1:14550", "IPv6 address goes in brackets"),
        ("udpin:[::1:14550", "unclosed"),
        ("udpin:[::1]14550", "missing :PORT"),
        ("udpin:[127.0.0.1]:14550", "brackets are for IPv6"),
        ("udpin:[not-an-ip]:14550", "not an IPv6 address"),
        ("udpin:300.1.1.1:14550", "neither an IP address nor a host name"),
        ("udpin:bad_host!:14550", "neither an IP address nor a host name"),
        ("serial:/dev/ttyS0", "DEVICE:BAUD"),
        ("/dev/ttyS0", "DEVICE:BAUD"),
        ("serial::57600", "DEVICE:BAUD"),
        ("serial:/dev/ttyS0:fast", "baud rate 'fast' is not a number"),
        ("serial:/dev/ttyS0:0", "baud rate 0 is out of range"),
        ("serial:/dev/ttyS0:100000000", "out of range"),
        ("serial:/dev/tty S0:57600", "white space"),
    ],
)
def test_bad_urls_raise_naming_the_problem(url: str, why: str) -> None:
    with pytest.raises(ValueError, match="MAVLink URL") as e:
        parse_url(url)
    assert why in str(e.value)


unicast_v4 = st.ip_addresses(v=4).filter(
    lambda a: not (a.is_multicast or a.is_unspecified or a == ipaddress.IPv4Address("255.255.255.255")))
unicast_v6 = st.ip_addresses(v=6).filter(lambda a: not (a.is_multicast or a.is_unspecified))


@given(st.one_of(unicast_v4, unicast_v6), st.integers(1, 65535),
       st.sampled_from([LinkKind.UDP_IN, LinkKind.UDP_OUT, LinkKind.TCP_IN, LinkKind.TCP_OUT]),
       st.booleans())
def test_any_unicast_address_round_trips(addr: ipaddress.IPv4Address | ipaddress.IPv6Address, port: int,
                                         kind: LinkKind, mavsdk_style: bool) -> None:
    host = f"[{addr}]" if addr.version == 6 else str(addr)
    sep = "://" if mavsdk_style else ":"
    u = parse_url(f"{kind.value}{sep}{host}:{port}")
    assert u == LinkUrl(kind, addr.compressed, port)
    assert parse_url(str(u)) == u
