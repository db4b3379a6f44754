"""The simulator and the daemon as two processes over UDP loopback: the main job and the
daemon's integration tests run this one orchestration.

1. ``companion run --link udpin:127.0.0.1:0 --status-json ...``: the daemon binds a free
   port and announces it in its first ``link_up`` event on stdout;
2. ``companion sim --scenario S --mavlink udpout:127.0.0.1:PORT ...``: the simulated
   autopilot sends to it and flies the scenario, writing its truth and tlog;
3. when the simulation ends the daemon is stopped with SIGINT (control handed back,
   exit 0) and both exit codes, the daemon's status stream and its journal are kept.

Children are started by this process and ended by their PID only, also when the
caller is cancelled or times out.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.config.paths import config_root
from companion.io.journal import read_journal

READY_TIMEOUT_S = 120.0  # the first start after a kernel change recompiles the physics (numba)
STOP_TIMEOUT_S = 10.0
DAEMON_CONFIG = config_root() / "companion" / "sim.toml"


@dataclass(frozen=True, slots=True)
class DemoSpec:
    scenario: str = "wall"
    reaction: str | None = "bounce"
    mode: str | None = None  # monitor | admittance | impedance
    autopilot: str = "px4"
    speed: float = 1.0
    seed: int | None = None
    duration_s: float | None = None
    daemon_args: tuple[str, ...] = ()
    sim_args: tuple[str, ...] = ()


@dataclass(slots=True)
class DemoResult:
    out_dir: Path
    spec: DemoSpec
    sim_rc: int | None = None
    daemon_rc: int | None = None
    wall_s: float = 0.0
    events: list[dict[str, Any]] = field(default_factory=list)  # the daemon's journal
    statuses: list[dict[str, Any]] = field(default_factory=list)
    last_status: dict[str, Any] | None = None

    @property
    def ok(self) -> bool:
        return self.sim_rc == 0 and self.daemon_rc == 0

    def of_type(self, t: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("type") == t]


def _cli() -> list[str]:
    return [sys.executable, "-m", "companion.cli"]


class _Child:
    def __init__(self, name: str, args: list[str], log_path: Path) -> None:
        self.name = name
        self.args = args
        self.log_path = log_path
        self.proc: asyncio.subprocess.Process | None = None
        self._log: Any = None

    async def start(self) -> None:
        self._log = self.log_path.open("wb")
        env = dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1")
        self.proc = await asyncio.create_subprocess_exec(*self.args, env=env,
                                                         stdout=asyncio.subprocess.PIPE, stderr=self._log)

    async def stop(self, sig: int = signal.SIGINT, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        p = self.proc
        if p is None:
            return None
        if p.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(sig)
            try:
                async with asyncio.timeout(timeout_s):
                    await p.wait()
            except TimeoutError:
                self.kill()
                await p.wait()
        return p.returncode

    def kill(self) -> None:
        p = self.proc
        if p is not None and p.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGKILL)

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def log_tail(self, n: int = 30) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


class DemoRun:
    """One run; ``on_status`` / ``on_event`` see the daemon's stream live (the terminal view)."""

    def __init__(self, spec: DemoSpec, out_dir: Path, *, on_status: Callable[[dict[str, Any]], None] | None = None,
                 on_event: Callable[[dict[str, Any]], None] | None = None, verbose: bool = True) -> None:
        self.spec = spec
        self.out = out_dir
        self.on_status = on_status
        self.on_event = on_event
        self.verbose = verbose
        self.result = DemoResult(out_dir, spec)
        self.daemon: _Child | None = None
        self.sim: _Child | None = None
        self._port: asyncio.Future[int] | None = None
        self.verbose = verbose

    def daemon_args(self) -> list[str]:
        s = self.spec
        a = [*_cli(), "-v", "run", "--config", str(DAEMON_CONFIG),
             "--link", "udpin:127.0.0.1:0", "--journal", str(self.out / "events.jsonl"), "--status-json"]
        if s.reaction:
            a += ["--reaction", s.reaction]
        if s.mode:
            a += ["--mode", s.mode]
        return a + list(s.daemon_args)

    def sim_args(self, port: int) -> list[str]:
        s = self.spec
        a = [*_cli(), "-v", "sim", "--scenario", s.scenario, "--mavlink", f"udpout:127.0.0.1:{port}",
             "--autopilot", s.autopilot, "--speed", f"{s.speed:g}", "--tlog", str(self.out / "sim.tlog"),
             "--truth", str(self.out)]
        if s.seed is not None:
            a += ["--seed", str(s.seed)]
        if s.duration_s is not None:
            a += ["--duration", f"{s.duration_s:g}"]
        return a + list(s.sim_args)

    async def _read_daemon(self) -> None:
        assert self.daemon is not None and self.daemon.proc is not None and self.daemon.proc.stdout is not None
        stdout = self.daemon.proc.stdout
        while True:
            line = await stdout.readline()
            if not line:
                return
            try:
                d = json.loads(line)
            except ValueError:
                continue
            if d.get("kind") == "status":
                self.result.last_status = d
                self.result.statuses.append(d)
                if self.on_status is not None:
                    self.on_status(d)
            elif d.get("kind") == "event":
                if d.get("type") == "link" and d.get("what") == "link_up" and self._port is not None \
                        and not self._port.done():
                    self._port.set_result(int(str(d["detail"]).rsplit(":", 1)[1]))
                if self.on_event is not None:
                    self.on_event(d)

    async def run(self) -> DemoResult:
        self.out.mkdir(parents=True, exist_ok=True)
        journal = self.out / "events.jsonl"
        for p in (journal, self.out / "sim.tlog"):
            p.unlink(missing_ok=True)
        t0 = time.monotonic()
        self._port = asyncio.get_running_loop().create_future()
        self.daemon = _Child("daemon", self.daemon_args(), self.out / "daemon.log")
        reader: asyncio.Task[None] | None = None
        try:
            await self.daemon.start()
            reader = asyncio.create_task(self._read_daemon(), name="demo-daemon-stdout")
            try:
                async with asyncio.timeout(READY_TIMEOUT_S):
                    done, _ = await asyncio.wait({self._port, reader}, return_when=asyncio.FIRST_COMPLETED)
            except TimeoutError:
                raise RuntimeError(f"the daemon did not come up:\n{self.daemon.log_tail()}") from None
            if not self._port.done():
                raise RuntimeError(f"the daemon exited before it was ready:\n{self.daemon.log_tail()}")
            port = self._port.result()
            self.sim = _Child("sim", self.sim_args(port), self.out / "sim.log")
            await self.sim.start()
            assert self.sim.proc is not None
            self.result.sim_rc = await self.sim.proc.wait()
            self.result.daemon_rc = await self.daemon.stop(signal.SIGINT)
            if reader is not None:
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(2.0):
                        await reader
        finally:
            for c in (self.sim, self.daemon):
                if c is not None:
                    if c.proc is not None and c.proc.returncode is None:
                        await c.stop(signal.SIGTERM, 5.0)
                    c.close()
            if reader is not None and not reader.done():
                reader.cancel()
        self.result.wall_s = time.monotonic() - t0
        if journal.exists():
            self.result.events = read_journal(journal)
        return self.result

    def log_tails(self) -> str:
        parts = []
        for c in (self.daemon, self.sim):
            if c is not None:
                parts.append(f"--- {c.name} ({c.log_path})\n{c.log_tail()}")
        return "\n".join(parts)
