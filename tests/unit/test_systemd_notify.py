"""systemd's notify protocol against a fake NOTIFY_SOCKET (a unix datagram socket in the test):
READY=1 once the link is open, STATUS= always, WATCHDOG=1 only while the loop and the link are
healthy, STOPPING=1 at the end."""

from __future__ import annotations

import asyncio
import os
import socket
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from companion.runtime.services import notify_task
from companion.runtime.systemd import Notifier


@pytest.fixture
def notify_socket(tmp_path: Path) -> Any:
    path = tmp_path / "notify"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.setblocking(False)
    yield path, s
    s.close()


def drain(s: socket.socket) -> list[str]:
    out = []
    while True:
        try:
            out.append(s.recv(4096).decode())
        except BlockingIOError:
            return out


def fake_daemon() -> Any:
    ctrl = SimpleNamespace(state=SimpleNamespace(value="monitor"))
    return SimpleNamespace(link=None, _autopilot_present=False, _inhibited=False, ap_state=None, bus=None, events=[],
                           authority=SimpleNamespace(value="autopilot"), driver=SimpleNamespace(controller=ctrl),
                           stats=SimpleNamespace(imu_samples=0, events=0))


def test_from_env(notify_socket: Any) -> None:
    path, _ = notify_socket
    assert Notifier.from_env({}) is None
    n = Notifier.from_env({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "2000000"})
    assert n is not None and n.watchdog_s == 2.0
    # a watchdog meant for another process is not ours to feed
    n = Notifier.from_env({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"})
    assert n is not None and (n.watchdog_s is None or os.getpid() == 1)
    n = Notifier.from_env({"NOTIFY_SOCKET": "@companion-test-abstract"})
    assert n is not None and n.address.startswith("\0")
    assert n.send("READY=1") is False  # nobody bound there: counted, not raised
    assert n.failed == 1


def test_ready_status_and_watchdog_only_while_healthy(notify_socket: Any) -> None:
    path, sock = notify_socket
    d = fake_daemon()

    async def body() -> list[list[str]]:
        n = Notifier(str(path), watchdog_s=0.1)  # pings every 50 ms
        done = asyncio.Event()
        task = asyncio.create_task(notify_task(d, n, done))
        phases = []
        # GIVEN no link yet: status, but neither READY nor a watchdog ping
        await asyncio.sleep(0.2)
        phases.append(drain(sock))
        # WHEN the link opens: READY=1 once, then pings
        d.link = object()
        d._autopilot_present = True
        await asyncio.sleep(0.3)
        phases.append(drain(sock))
        # WHEN the link drops: pings stop (systemd restarts the service after WatchdogSec)
        d.link = None
        await asyncio.sleep(0.2)
        drain(sock)  # the tick in flight when the link dropped
        await asyncio.sleep(0.2)
        phases.append(drain(sock))
        # WHEN the loop blocks for longer than the healthy lag: the next tick does not ping
        d.link = object()
        await asyncio.sleep(0.12)
        drain(sock)
        time.sleep(0.6)  # noqa: ASYNC251 - the blocking call in the loop that the watchdog is there to catch
        await asyncio.sleep(0.01)
        phases.append(drain(sock))
        done.set()
        await task
        phases.append(drain(sock))
        return phases

    before, up, down, stalled, end = asyncio.run(body())
    assert before and all(m.startswith("STATUS=") for m in before)
    assert not any("READY=1" in m or "WATCHDOG=1" in m for m in before)
    assert sum(m.count("READY=1") for m in up) == 1
    assert sum("WATCHDOG=1" in m for m in up) >= 3
    assert down and not any("WATCHDOG=1" in m for m in down)
    assert any("MAVLink link down" in m for m in down)
    assert stalled and "WATCHDOG=1" not in stalled[0] and "event loop" in stalled[0]
    assert end[-1] == "STOPPING=1"


def test_status_says_why_reflexes_are_inhibited() -> None:
    from companion.runtime.services import _status_line, inhibit_reason

    d = fake_daemon()
    assert inhibit_reason(d) is None
    d._inhibited = True
    d.events = [{"type": "fault", "fault": "stale_input", "detail": "no IMU sample for 40 ms"},
                {"type": "link", "what": "link_up"}]
    assert inhibit_reason(d) == "stale_input: no IMU sample for 40 ms"
    assert "reflexes inhibited (stale_input: no IMU sample for 40 ms)" in _status_line(d, "ok")
    # recovered: no reason any more
    d._inhibited = False
    assert inhibit_reason(d) is None and "inhibited" not in _status_line(d, "ok")
