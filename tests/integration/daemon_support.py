"""An in-process Daemon under test: its events and setpoints, waits with timeouts (no sleeps for
synchronisation), start and stop."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.config.service import load_service_config
from companion.core.control.command import SetpointCommand
from companion.runtime.app import Daemon

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "companion" / "sim.toml"
STALE_S = 0.1 + 0.01  # streams.stale_timeout_s, and the microseconds between the check and the send


class Watcher:
    """Events and setpoints of one in-process daemon; waits on events with timeouts."""

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []
        self.setpoints: list[tuple[SetpointCommand, float]] = []
        self.stale_sends = 0
        self._waiters: list[tuple[Callable[[dict[str, Any]], bool], asyncio.Future[dict[str, Any]]]] = []
        self.daemon: Daemon | None = None

    def on_event(self, e: dict[str, Any]) -> None:
        self.events.append(e)
        for w in list(self._waiters):
            pred, fut = w
            if not fut.done() and pred(e):
                fut.set_result(e)
                self._waiters.remove(w)

    def on_setpoint(self, cmd: SetpointCommand, _t: float) -> None:
        assert self.daemon is not None
        self.setpoints.append((cmd, time.monotonic()))
        if self.daemon.imu_age_s > STALE_S:
            self.stale_sends += 1

    async def wait(self, pred: Callable[[dict[str, Any]], bool], timeout_s: float) -> dict[str, Any]:
        for e in self.events:
            if pred(e):
                return e
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._waiters.append((pred, fut))
        async with asyncio.timeout(timeout_s):
            return await fut

    def of(self, t: str, **kw: Any) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("type") == t and all(e.get(k) == v for k, v in kw.items())]


def is_(t: str, **kw: Any) -> Callable[[dict[str, Any]], bool]:
    return lambda e: e.get("type") == t and all(e.get(k) == v for k, v in kw.items())


async def start_daemon(tmp_path: Path, *extra: str) -> tuple[Daemon, Watcher, asyncio.Task[int], int]:
    cfg = load_service_config(CONFIG, ["link.url=\"udpin:127.0.0.1:0\"", f"journal.path=\"{tmp_path / 'j.jsonl'}\"",
                                       "control.reaction=\"stop\"", "link.autopilot_timeout_s=1.5", *extra])
    w = Watcher()
    d = Daemon(cfg, on_setpoint=w.on_setpoint, on_event=w.on_event)
    w.daemon = d
    task = asyncio.create_task(d.run(), name="daemon-under-test")
    up = await w.wait(is_("link", what="link_up"), 10.0)
    return d, w, task, int(str(up["detail"]).rsplit(":", 1)[1])


async def stop_daemon(d: Daemon, task: asyncio.Task[int]) -> int:
    d.request_stop()
    async with asyncio.timeout(5.0):
        return await task
