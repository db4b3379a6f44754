"""The companion itself lost during a reflex: ``companion run`` SIGKILLed or SIGSTOPped (its own process,
ended by its PID) while it flies the vehicle. The simulated PX4's offboard-loss failsafe must take over
within COM_OF_LOSS_T + 0.5 s, with no flyaway; a restarted daemon finds the vehicle in the autopilot's
hands and does not grab control unasked."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import sys
from pathlib import Path
from typing import Any

import pytest

from companion.demo.orchestrate import DAEMON_CONFIG
from tests.integration.sim_mavlink_support import SimProcess

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180), pytest.mark.xdist_group("live-daemon")]

COM_OF_LOSS_T_S = 1.0  # the PX4 personality's default
MODE_LINE = re.compile(r"t=(\d+\.\d+) mode (\w+) -> (\w+)")


class DaemonProc:
    """``companion run --status-json`` in a child process; its stdout parsed as it comes."""

    def __init__(self, log: Path, *args: str) -> None:
        self.args = [sys.executable, "-m", "companion.cli", "-v", "run", "--config", str(DAEMON_CONFIG),
                     "--status-json", *args]
        self.log_path = log
        self.proc: asyncio.subprocess.Process | None = None
        self.events: list[dict[str, Any]] = []
        self.last_status: dict[str, Any] | None = None
        self._reader: asyncio.Task[None] | None = None
        self._changed = asyncio.Event()

    async def start(self) -> None:
        self._log = self.log_path.open("wb")
        env = dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1")
        self.proc = await asyncio.create_subprocess_exec(*self.args, env=env, stdout=asyncio.subprocess.PIPE,
                                                         stderr=self._log)
        self._reader = asyncio.create_task(self._read())

    async def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        while line := await self.proc.stdout.readline():
            try:
                d = json.loads(line)
            except ValueError:
                continue
            if d.get("kind") == "event":
                self.events.append(d)
            else:
                self.last_status = d
            self._changed.set()

    async def wait_event(self, pred: Any, timeout_s: float) -> dict[str, Any]:
        async with asyncio.timeout(timeout_s):
            while True:
                for e in self.events:
                    if pred(e):
                        return e
                self._changed.clear()
                await self._changed.wait()

    def signal(self, sig: int) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, sig)

    async def end(self) -> int | None:
        p = self.proc
        if p is None:
            return None
        if p.returncode is None:
            for s in (signal.SIGCONT, signal.SIGKILL):  # a stopped child is woken to be killed
                try:
                    os.kill(p.pid, s)
                except ProcessLookupError:
                    break
        rc = await p.wait()
        if self._reader is not None:
            self._reader.cancel()
        self._log.close()
        return rc


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP])
def test_companion_lost_during_a_reflex_the_autopilot_fails_safe(tmp_path: Path, sig: int) -> None:
    async def body() -> None:
        d1 = DaemonProc(tmp_path / "d1.log", "--link", "udpin:127.0.0.1:0", "--reaction", "stop",
                        "--set", "control.settle_time_s=30.0")
        await d1.start()
        up = await d1.wait_event(lambda e: e.get("what") == "link_up", 60.0)
        port = int(str(up["detail"]).rsplit(":", 1)[1])
        sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{port}", scenario="wall",
                         extra=["--duration", "16", "--truth", str(tmp_path / "truth")])
        async with sim:
            # GIVEN the companion flying a stop reflex after the wall (OFFBOARD granted)
            reflex = await d1.wait_event(lambda e: e.get("type") == "reflex", 60.0)
            await d1.wait_event(lambda e: e.get("type") == "mode_change" and e.get("new_mode") == "offboard", 5.0)
            await asyncio.sleep(0.3)
            # WHEN it dies (or freezes) mid-reflex
            t_lost = float((d1.last_status or {}).get("t_s", reflex["t_s"]))
            d1.signal(sig)
            await asyncio.sleep(2.5)
            # THEN a restarted daemon on the same port follows the autopilot again and does not take control
            await d1.end()
            d2 = DaemonProc(tmp_path / "d2.log", "--link", f"udpin:127.0.0.1:{port}", "--reaction", "stop")
            await d2.start()
            await d2.wait_event(lambda e: e.get("what") == "autopilot_found", 30.0)
            await asyncio.sleep(1.0)
            assert sim.proc is not None and sim.proc.returncode is None
            assert await sim.wait(60.0) == 0
            rc2 = await d2.end()
        assert rc2 is not None
        log = (tmp_path / "sim.log").read_text()
        changes = [(float(m.group(1)), m.group(2), m.group(3)) for m in MODE_LINE.finditer(log)]
        failsafe = [c for c in changes if c[1] == "offboard" and c[0] > t_lost - 0.05]
        assert failsafe, changes
        # the autopilot's offboard-loss failsafe took over within COM_OF_LOSS_T + 0.5 s of the loss
        assert failsafe[0][0] - t_lost <= COM_OF_LOSS_T_S + 0.5, (t_lost, failsafe)
        assert failsafe[0][2] in ("hold", "position", "land")
        # and nobody took OFFBOARD again: the restarted daemon left the vehicle to the autopilot
        assert [c for c in changes if c[2] == "offboard" and c[0] > failsafe[0][0]] == [], changes
        assert not [e for e in d2.events if e.get("type") == "reflex"]
        # no flyaway: the vehicle stayed near the wall at its height
        rows = (tmp_path / "truth" / "truth.csv").read_text().splitlines()
        last = dict(zip(rows[0].split(","), map(float, rows[-1].split(","))))
        assert -0.5 < last["pos_ned_x"] < 1.0 and abs(last["pos_ned_y"]) < 0.3 and -1.5 < last["pos_ned_z"] < -0.5

    asyncio.run(body())


def test_companion_lost_in_interaction_mode_and_restarted(tmp_path: Path) -> None:
    async def body() -> None:
        d1 = DaemonProc(tmp_path / "d1.log", "--link", "udpin:127.0.0.1:0", "--mode", "admittance")
        await d1.start()
        up = await d1.wait_event(lambda e: e.get("what") == "link_up", 60.0)
        port = int(str(up["detail"]).rsplit(":", 1)[1])
        sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{port}", scenario="push",
                         extra=["--duration", "14", "--truth", str(tmp_path / "truth")])
        async with sim:
            # GIVEN the companion flying admittance interaction (OFFBOARD)
            await d1.wait_event(lambda e: e.get("type") == "mode_change" and e.get("new_mode") == "offboard", 60.0)
            await asyncio.sleep(0.5)
            t_lost = float((d1.last_status or {}).get("t_s", 0.0))
            # WHEN it is killed
            d1.signal(signal.SIGKILL)
            await d1.end()
            await asyncio.sleep(2.0)
            # THEN a daemon restarted in admittance mode beside the flying vehicle leaves it to the autopilot
            d2 = DaemonProc(tmp_path / "d2.log", "--link", f"udpin:127.0.0.1:{port}", "--mode", "admittance")
            await d2.start()
            await d2.wait_event(lambda e: e.get("what") == "autopilot_found", 30.0)
            assert await sim.wait(60.0) == 0
            await d2.end()
        changes = [(float(m.group(1)), m.group(2), m.group(3)) for m in MODE_LINE.finditer((tmp_path / "sim.log")
                                                                                              .read_text())]
        failsafe = [c for c in changes if c[1] == "offboard" and c[0] > t_lost - 0.05]
        assert failsafe and failsafe[0][0] - t_lost <= COM_OF_LOSS_T_S + 0.5, (t_lost, changes)
        assert [c for c in changes if c[2] == "offboard" and c[0] > failsafe[0][0]] == [], changes
        assert "already flying" in (tmp_path / "d2.log").read_text()
        rows = (tmp_path / "truth" / "truth.csv").read_text().splitlines()
        last = dict(zip(rows[0].split(","), map(float, rows[-1].split(","))))
        assert abs(last["pos_ned_x"]) < 2.0 and abs(last["pos_ned_y"]) < 0.5 and -1.5 < last["pos_ned_z"] < -0.5

    asyncio.run(body())
