"""Zenoh dying mid-flight for real: the peer the daemon connects to is another process
(tests/integration/zenoh_peer_proc.py, loopback tcp on a free port, multicast scouting off), absent at
start, SIGKILLed by its PID mid-flight, then replaced by a new process (router mode) on the same
endpoint. The daemon flies on, journals everything, and what the dead peer missed reaches the new one."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from companion.io.journal import read_journal
from companion.runtime.app import Daemon
from tests.integration.daemon_support import Watcher, is_
from tests.integration.sim_mavlink_support import SimProcess
from tests.integration.test_zenoh_bus import ROOT, daemon_config, stop, timed
from tests.integration.zenoh_support import endpoint, free_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

PEER_SCRIPT = Path(__file__).with_name("zenoh_peer_proc.py")


class PeerProcess:
    """zenoh_peer_proc.py in its own process; its JSON lines file read back."""

    def __init__(self, out: Path, ep: str, mode: str, after: int) -> None:
        self.out, self.ep, self.mode, self.after = out, ep, mode, after
        self.proc: asyncio.subprocess.Process | None = None

    async def start(self) -> PeerProcess:
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, str(PEER_SCRIPT), "--listen", self.ep, "--mode", self.mode, "--out", str(self.out),
            "--after", str(self.after), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL)
        assert self.proc.stdout is not None
        async with asyncio.timeout(15.0):
            line = await self.proc.stdout.readline()
        assert line.strip() == b"ready", line
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def lines(self) -> list[dict[str, Any]]:
        if not self.out.exists():
            return []
        out = []
        for ln in self.out.read_text().splitlines():
            with contextlib.suppress(ValueError):
                out.append(json.loads(ln))
        return out

    def seqs(self) -> set[int]:
        return {int(x["rec"]["seq"]) for x in self.lines()}

    async def wait_for(self, seq: int, timeout_s: float) -> None:
        """Until every seq up to ``seq`` that belongs to this peer is in its file (polled)."""
        deadline = time.monotonic() + timeout_s
        while max(self.seqs(), default=0) < seq:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.out.name}: seq {seq} not received; has {sorted(self.seqs())}")
            await asyncio.sleep(0.05)

    async def kill(self, sig: int) -> None:
        if self.proc is None or self.proc.returncode is not None:
            return
        os.kill(self.proc.pid, sig)
        try:
            async with asyncio.timeout(5.0):
                await self.proc.wait()
        except TimeoutError:
            os.kill(self.proc.pid, signal.SIGKILL)
            await self.proc.wait()


def journal_n(path: Path) -> int:
    return len(read_journal(path))


def test_peer_process_killed_mid_flight_and_replaced(tmp_path: Path) -> None:
    ep = endpoint(free_port())
    jpath = tmp_path / "j.jsonl"
    calls_ms: list[float] = []  # every call the loop makes into the bus
    sent: list[float] = []  # perf_counter of every setpoint handed to the socket
    peers: list[PeerProcess] = []

    async def body() -> dict[str, Any]:
        r: dict[str, Any] = {}
        w = Watcher()
        # GIVEN the daemon with a connect endpoint where nothing listens yet (absent at start)
        d = Daemon(daemon_config(tmp_path, f'zenoh.connect=["{ep}"]'), on_event=w.on_event,
                   on_setpoint=lambda _c, t: sent.append(t))
        task = asyncio.create_task(d.run(), name="daemon-under-test")
        try:
            up = await w.wait(is_("link", what="link_up"), 10.0)
            mav_port = int(str(up["detail"]).rsplit(":", 1)[1])
            bus = d.bus
            assert bus is not None
            # an outbox of 2: what the outage holds beyond that is re-read from the journal on disk
            bus.outbox.capacity = 2
            bus.offer_wrench = timed(bus.offer_wrench, calls_ms)  # type: ignore[method-assign]
            bus.offer_event = timed(bus.offer_event, calls_ms)  # type: ignore[method-assign]
            await asyncio.sleep(0.5)
            assert not bus.health()["subscribed"] and bus.outbox.cursor == 0 and journal_n(jpath) >= 1
            # WHEN a peer process comes up at the endpoint THEN it gets what was journaled without it
            p1 = PeerProcess(tmp_path / "peer1.jsonl", ep, "peer", after=0)
            peers.append(p1)
            await p1.start()
            await p1.wait_for(journal_n(jpath), 15.0)
            sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{mav_port}", scenario="wall",
                             speed=1.0, extra=["--duration", "6.5"])
            async with sim:
                # and the flight's first events live
                mc = await w.wait(is_("mode_change"), 40.0)
                await p1.wait_for(int(mc["seq"]), 10.0)
                # WHEN that process is SIGKILLed mid-flight, before the wall
                await p1.kill(signal.SIGKILL)
                r["p1_rc"] = p1.proc.returncode if p1.proc else None
                r["kill_seq"] = journal_n(jpath)
                r["collision_before_kill"] = any(e.get("type") == "collision" for e in w.events)
                t_kill, imu_kill, sp_kill = time.perf_counter(), d.stats.imu_samples, len(sent)
                deadline = time.monotonic() + 5.0
                while bus.health()["subscribed"] and time.monotonic() < deadline:  # noqa: ASYNC110 (polled state)
                    await asyncio.sleep(0.02)
                r["noticed_s"] = time.perf_counter() - t_kill
                assert not bus.health()["subscribed"], "the daemon still sees a subscriber 5 s after the kill"
                # THEN the daemon flies on: the wall, the reflex and its end with nobody listening
                await w.wait(is_("collision"), 30.0)
                await w.wait(is_("reflex_end"), 20.0)
                r["outage_events"] = journal_n(jpath) - r["kill_seq"]
                r["pending"] = bus.outbox.pending
                r["imu_in_outage"] = d.stats.imu_samples - imu_kill
                t_back = time.perf_counter()
                outage_sent = [t for t in sent[sp_kill:] if t <= t_back]
                r["setpoints_in_outage"] = len(outage_sent)
                r["max_setpoint_gap_s"] = max((b - a for a, b in itertools.pairwise([t_kill, *outage_sent, t_back])),
                                              default=t_back - t_kill)
                # WHEN a new process (router mode) listens on the same endpoint, with the last seq its
                # predecessor stored (a ground station keeps its store across restarts)
                a_seqs = p1.seqs()
                p2 = PeerProcess(tmp_path / "peer2.jsonl", ep, "router", after=max(a_seqs))
                peers.append(p2)
                await p2.start()
                # THEN it gets what the first one missed, then the rest live
                await p2.wait_for(journal_n(jpath), 15.0)
                await sim.wait(30.0)
                await w.wait(lambda e: e.get("what") == "autopilot_lost", 10.0)
                await p2.wait_for(journal_n(jpath), 10.0)
                r["reconnect_s"] = time.perf_counter() - t_back
        finally:
            rc = await stop(d, task)
            for p in peers:
                await p.kill(signal.SIGTERM)
        assert rc == 0
        r["stats"] = d.stats.as_dict()
        r["bus"] = d.bus.stats.as_dict() if d.bus is not None else {}
        return r

    t0 = time.monotonic()
    try:
        r = asyncio.run(body())
    finally:
        for p in peers:  # never leave a process behind, whatever failed
            if p.proc is not None and p.proc.returncode is None:
                os.kill(p.proc.pid, signal.SIGKILL)
    elapsed = time.monotonic() - t0
    journal = read_journal(jpath)
    n = len(journal)
    by_seq = {rec["seq"]: rec for rec in journal}
    l1, l2 = (p.lines() for p in peers)
    a = [x["rec"]["seq"] for x in l1 if x["via"] == "sub"]
    b = [x["rec"]["seq"] for x in l2 if x["via"] == "sub"]
    g = [x["rec"]["seq"] for x in l2 if x["via"] == "query"]
    # the first process was SIGKILLed (not a clean close)
    assert r["p1_rc"] == -signal.SIGKILL
    # absent at start: the first peer's first record is seq 1, caught up from the daemon's holdings
    assert a[0] == 1 and not any(x["via"] == "query" for x in l1)
    # each subscriber heard strictly increasing seqs (in order, none twice) ...
    assert a == sorted(set(a)) and b == sorted(set(b)) and g == sorted(set(g))
    # ... the live stream resumed after the first peer's last record, and the only seqs it did not
    # carry to either peer are the ones the second asked the journal for: a contiguous gap right after
    # the first peer's last record, filled before the next live one
    assert min(b) > max(a)
    assert g == list(range(max(a) + 1, min(b))), (max(a), g, min(b))
    # across both processes every seq 1..n arrived exactly once, equal to the journal
    got = a + g + b
    assert got == list(range(1, n + 1)), got
    assert [x["rec"] for x in l1] + [x["rec"] for x in l2] == [by_seq[s] for s in range(1, n + 1)]
    assert all(x["key"] == f"{ROOT}/event/{x['rec']['type']}" for x in l1 + l2)
    # the outage held the wall's events (the collision, the reflex, its end) ...
    assert r["outage_events"] >= 3 and r["pending"] >= 3
    outage = set(range(r["kill_seq"] + 1, r["kill_seq"] + 1 + r["outage_events"]))
    assert not r["collision_before_kill"]
    assert {by_seq[s]["type"] for s in outage} >= {"collision", "reflex", "reflex_end"}
    # ... published after the reconnection, beyond the outbox's 2 re-read from the journal on disk
    assert outage <= set(b) | set(g)
    assert r["bus"]["events_spilled"] >= 1 and r["bus"]["events_from_journal"] >= 1
    assert r["bus"]["events_lost"] == 0
    # the control path was not touched: IMU in, setpoints out throughout the outage, no handler error,
    # no call into the bus that waited for Zenoh
    assert r["imu_in_outage"] > 250 and r["setpoints_in_outage"] > 100
    assert r["max_setpoint_gap_s"] < 0.25, r["max_setpoint_gap_s"]
    assert r["stats"]["handler_errors"] == 0
    calls_ms.sort()
    assert calls_ms[int(0.99 * len(calls_ms))] < 5.0 and calls_ms[-1] < 50.0, calls_ms[-10:]
    print(f"\noutage test: {elapsed:.1f} s, {n} events, {len(g)} via the gap query, kill noticed in "
          f"{r['noticed_s'] * 1e3:.0f} ms, outage {r['outage_events']} events, max setpoint gap "
          f"{r['max_setpoint_gap_s'] * 1e3:.1f} ms, bus {r['bus']}")
    assert elapsed < 45.0


def test_the_peer_process_fills_a_gap_from_the_journal(tmp_path: Path) -> None:
    # GIVEN a journal from an earlier run of the daemon (seq continues across restarts), no peer then
    ep = endpoint(free_port())
    jpath = tmp_path / "j.jsonl"
    peers: list[PeerProcess] = []

    async def body() -> None:
        d = Daemon(daemon_config(tmp_path, f'zenoh.connect=["{endpoint(free_port())}"]'))
        task = asyncio.create_task(d.run())
        await asyncio.sleep(1.0)
        assert await stop(d, task) == 0
        n0 = journal_n(jpath)
        assert n0 >= 1
        # WHEN the daemon runs again with a peer process that has nothing yet (--after 0)
        p = PeerProcess(tmp_path / "peer.jsonl", ep, "peer", after=0)
        peers.append(p)
        await p.start()
        w = Watcher()
        d = Daemon(daemon_config(tmp_path, f'zenoh.connect=["{ep}"]'), on_event=w.on_event)
        task = asyncio.create_task(d.run())
        try:
            await w.wait(is_("link", what="link_up"), 10.0)
            # THEN the first live record (seq n0 + 1) shows the gap and the peer asks the journal for 1..n0
            await p.wait_for(journal_n(jpath), 15.0)
        finally:
            await stop(d, task)
            await p.kill(signal.SIGTERM)
        lines = p.lines()
        assert [x["via"] for x in lines][:n0 + 1] == ["query"] * n0 + ["sub"]
        assert [x["rec"] for x in lines] == read_journal(jpath)[:len(lines)]

    try:
        asyncio.run(body())
    finally:
        for p in peers:
            if p.proc is not None and p.proc.returncode is None:
                os.kill(p.proc.pid, signal.SIGKILL)
