"""deploy/: the example config loads, the unit is a hardened notify service, and the mavlink-router
example sends to the port the example config listens on."""

from __future__ import annotations

import configparser
import re
from pathlib import Path

from companion.config.service import load_service_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def unit() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in (DEPLOY / "companion.service").read_text().splitlines():
        m = re.match(r"^([A-Za-z]+)=(.*)$", line)
        if m:
            out.setdefault(m.group(1), []).append(m.group(2))
    return out


def test_the_example_config_loads() -> None:
    cfg = load_service_config(DEPLOY / "companion.toml")
    assert cfg.zenoh.enabled and cfg.zenoh.connect == ["tcp/127.0.0.1:7447"]
    assert cfg.journal.path is not None


def test_the_unit_is_notify_with_a_watchdog_and_hardened() -> None:
    u = unit()
    assert u["Type"] == ["notify"] and u["NotifyAccess"] == ["main"]
    assert float(u["WatchdogSec"][0]) > 0
    assert u["User"] == ["companion"] and u["NoNewPrivileges"] == ["yes"] and u["ProtectSystem"] == ["strict"]
    families = set(u["RestrictAddressFamilies"][0].split())
    assert families == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}
    assert u["CapabilityBoundingSet"] == [""]
    assert "--config /etc/companion/companion.toml" in u["ExecStart"][0]


def test_mavlink_router_feeds_the_companions_port() -> None:
    c = configparser.ConfigParser()
    c.read(DEPLOY / "mavlink-router.conf")
    ep = c["UdpEndpoint companion"]
    url = load_service_config(DEPLOY / "companion.toml").link.url
    assert url == f"udpin:{ep['Address'].strip()}:{ep['Port'].strip()}"
    assert c["UartEndpoint autopilot"]["Device"].startswith("/dev/")
