"""The MAVLink endpoint's event loop: pace the simulator against the wall clock and
serve it over one link.

One asyncio loop, two named tasks:

* ``mavlink-sim-loop``: each wakeup applies what was received (bounded), steps the
  physics up to ``speed x`` elapsed wall time (many steps per wakeup, then sleeps
  until the next step is due: no busy spinning), and sends what the steps produced
  in bundled datagrams. Commands therefore act between physics steps, on the
  simulator's clock, deterministically.
* ``mavlink-status``: a periodic log line and, when drop counters moved, a
  STATUSTEXT report.

Received bytes are queued (bounded, drop-newest with a counter) by the transport's
callbacks and parsed only in the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

from companion.link._mav import Message, mav
from companion.link.codec import LinkCounters, MavCodec
from companion.link.modes import AutopilotKind
from companion.link.signals import stop_on_signals
from companion.link.tlog import TlogWriter
from companion.link.transport import Link, Peer, open_link
from companion.link.urls import LinkUrl
from sim.mavlink.faults import FaultInjector, StreamFault
from sim.mavlink.handlers import Dispatcher
from sim.mavlink.personalities import FAST, Personality, Timing, make_personality
from sim.mavlink.streams import MessageFactory, StreamScheduler, statustext_messages
from sim.simulator import SimImuSample, Simulator

log = logging.getLogger(__name__)

WAKE_PERIOD_S = 0.002  # shortest sleep between wakeups (wall); at --speed 1 that is 2 physics steps
MAX_BATCH_WALL_S = 0.02  # step for at most this long per wakeup before serving I/O again
MAX_LAG_S = 0.25  # wall seconds behind schedule before we re-anchor (run slower than --speed)
RX_QUEUE_MAX = 1024  # received datagrams waiting to be parsed; beyond: dropped and counted
RX_PER_WAKEUP = 256  # datagrams parsed per wakeup at most (floods cannot starve the physics)
HEARTBEAT_WALL_MAX_S = 1.0  # at --speed < 1 still send a heartbeat every wall second (peers time out)
LOAD_WINDOW_S = 1.0


class StopReason(Enum):
    DURATION = "duration"
    SIGNAL = "signal"
    REQUESTED = "requested"
    LINK_LOST = "link-lost"  # tcp client / serial: the peer or the device went away


@dataclass(frozen=True, slots=True)
class ServerConfig:
    url: LinkUrl
    autopilot: AutopilotKind = AutopilotKind.PX4
    speed: float = 1.0  # simulated seconds per wall second
    end_t_s: float | None = None  # stop when the simulation reaches this time (None: until stopped)
    signing_key: bytes | None = None
    tlog_path: Path | None = None
    faults: tuple[StreamFault, ...] = ()  # what the autopilot's streams get wrong (sim/mavlink/faults.py)
    sysid: int = 1
    compid: int = 1
    timing: Timing = FAST  # fast (arm at once) or the real autopilot's timing (docs/MAVLINK_SIM.md)
    status_period_s: float = 5.0  # wall seconds between status log lines / STATUSTEXT reports

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"speed must be a positive number, got {self.speed}")
        if not 1 <= self.sysid <= 255:
            raise ValueError(f"sysid must be 1..255, got {self.sysid}")


@dataclass(frozen=True, slots=True)
class RunStats:
    sim_time_s: float
    wall_time_s: float
    steps: int
    stop_reason: StopReason
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def real_time_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.inf


class MavlinkSimServer:
    """A :class:`Simulator` served as a MAVLink autopilot over one link."""

    def __init__(self, sim: Simulator, cfg: ServerConfig, on_ready: Callable[[str], None] | None = None) -> None:
        self.sim = sim
        self.cfg = cfg
        self._on_ready = on_ready
        self.counters = LinkCounters()
        self.codec = MavCodec(cfg.sysid, cfg.compid, self.counters, cfg.signing_key)
        self.personality: Personality = make_personality(cfg.autopilot, sim, self.notify, cfg.timing)
        params = self.personality.params
        if "SIM_SPEEDUP" in params:
            params.force("SIM_SPEEDUP", cfg.speed)
        for name in ("MAV_SYS_ID", "SYSID_THISMAV"):
            if name in params:
                params.force(name, cfg.sysid)
        self.boot_unix_us = int(time.time() * 1e6)
        self.factory = MessageFactory(sim, self.personality, self.codec.mav, self.boot_unix_us, self._load,
                                      self._error_summary)
        self.factory.faults = FaultInjector(cfg.faults)
        self.sched = StreamScheduler(self.factory, self.personality, sim.dt_s, sim.imu.rate_hz, sim.t_s)
        self.dispatcher = Dispatcher(sim, self.personality, self.sched, self.factory, self.counters, self,
                                     cfg.sysid, cfg.compid)
        sim.imu_listeners.append(self._on_imu)
        self.tlog: TlogWriter | None = None
        self.link: Link | None = None
        self._rx: asyncio.Queue[tuple[Peer, bytes]] = asyncio.Queue(maxsize=RX_QUEUE_MAX)
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_reason = StopReason.REQUESTED
        self._chunk_id = 0
        self._busy_s = 0.0
        self._load_t0 = time.monotonic()
        self._load_value = 0.0
        self._reported_drops = 0
        self.steps = 0

    # ------------------------------------------------------------ outbox API
    def _t_unix_us(self) -> int:
        return self.boot_unix_us + round(self.sim.t_s * 1e6)

    def send(self, msg: Message) -> None:
        self.codec.send(msg, self._t_unix_us())

    def notify(self, severity: int, text: str) -> None:
        """STATUSTEXT to every peer (and the log)."""
        self._chunk_id = self._chunk_id % 0xFFFF + 1
        for m in statustext_messages(self.codec.mav, severity, text, self._chunk_id):
            self.send(m)
        log.log(logging.WARNING if severity <= mav.MAV_SEVERITY_WARNING else logging.INFO,
                "t=%.3f STATUSTEXT: %s", self.sim.t_s, text)

    def status_lines(self) -> list[str]:
        c = self.counters
        lines = [f"sim t={self.sim.t_s:.1f}s rx={c.rx_frames} tx={c.tx_frames}"]
        tokens = [f"{k}={v}" for k, v in self.counters.drops().items()]
        cur = "rx drop"
        for tok in tokens:
            if len(cur) + 1 + len(tok) > 50:
                lines.append(cur)
                cur = "rx drop"
            cur += " " + tok
        lines.append(cur)
        return lines

    def send_status_report(self) -> None:
        for line in self.status_lines():
            for m in statustext_messages(self.codec.mav, mav.MAV_SEVERITY_INFO, line, 0):
                self.send(m)

    def _error_summary(self) -> tuple[int, int, int, int, int, int]:
        c = self.counters
        return (c.rx_frames, c.total_drops(), c.rx_bad_crc, c.rx_junk + c.rx_truncated + c.rx_malformed,
                c.rx_unknown_id, c.rx_bad_signature + c.rx_unsigned + c.rx_rejected_setpoints + c.rx_flood
                + c.rx_overflow)

    def _load(self) -> float:
        return self._load_value

    # ------------------------------------------------------------------ rx/tx
    def _on_imu(self, sample: SimImuSample) -> None:
        self.sched.on_imu(sample, self.send)

    def _on_rx(self, peer: Peer, data: bytes) -> None:
        try:
            self._rx.put_nowait((peer, data))
        except asyncio.QueueFull:
            self.counters.rx_overflow += 1

    def _drain_rx(self) -> None:
        q = self._rx
        tlog = self.tlog
        for _ in range(RX_PER_WAKEUP):
            try:
                peer, data = q.get_nowait()
            except asyncio.QueueEmpty:
                return
            for m in self.codec.decode(peer.parser, data, peer.datagram):
                if tlog is not None:
                    tlog.record(self._t_unix_us(), m.get_msgbuf())
                try:
                    self.dispatcher.handle(m, peer)
                except Exception:  # bad input never stops the simulator
                    self.counters.rx_handler_errors += 1
                    if self.counters.rx_handler_errors <= 10:
                        log.exception("t=%.3f handling %s from %s failed", self.sim.t_s, m.get_type(), peer.name)

    def _flush(self) -> None:
        frames, stamps = self.codec.take()
        link = self.link
        if not frames or link is None or not link.has_destination:
            return
        link.send_frames(frames)
        c = self.counters
        c.tx_frames += len(frames)
        c.tx_bytes += sum(len(f) for f in frames)
        if self.tlog is not None:
            for s, f in zip(stamps, frames):
                self.tlog.record(s, f)
            self.tlog.flush()

    # ------------------------------------------------------------------ control
    def request_stop(self, reason: StopReason = StopReason.REQUESTED) -> None:
        self._stop_reason = reason
        if self._stop is not None:
            self._stop.set()

    def request_stop_threadsafe(self) -> None:
        """Stop from another thread (in-process use)."""
        loop = self._loop
        if loop is not None:
            loop.call_soon_threadsafe(self.request_stop)

    def _on_link_lost(self, _link: Link, reason: str) -> None:
        # the simulator serves one link for one run: a vanished peer ends the run (the daemon reconnects)
        log.warning("t=%.3f MAVLink link lost (%s): stopping", self.sim.t_s, reason)
        self.request_stop(StopReason.LINK_LOST)

    @property
    def bound_url(self) -> str | None:
        return self.link.bound_url if self.link is not None else None

    async def run(self) -> RunStats:
        """Serve until the end time, a stop request or SIGINT/SIGTERM."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._stop = asyncio.Event()
        on_exit = contextlib.ExitStack()
        on_exit.enter_context(stop_on_signals(loop, self.request_stop, StopReason.SIGNAL))
        if self.cfg.tlog_path is not None:
            self.tlog = TlogWriter(self.cfg.tlog_path)
        wall0 = time.monotonic()
        sim_t0 = self.sim.t_s
        try:
            self.link = await open_link(self.cfg.url, self.counters, self.codec.new_parser, self._on_rx,
                                        on_lost=self._on_link_lost)
            log.info("MAVLink %s personality on %s, speed %gx", self.cfg.autopilot.value, self.link.bound_url,
                     self.cfg.speed)
            if self._on_ready is not None:
                self._on_ready(self.link.bound_url)
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._sim_loop(), name="mavlink-sim-loop")
                tg.create_task(self._status_loop(), name="mavlink-status")
        finally:
            on_exit.close()
            with contextlib.suppress(Exception):
                self._flush()
            if self.link is not None:
                self.link.close()
            if self.tlog is not None:
                self.tlog.close()
        wall = time.monotonic() - wall0
        stats = RunStats(self.sim.t_s - sim_t0, wall, self.steps, self._stop_reason, self.counters.as_dict())
        log.info("MAVLink sim stopped (%s): %.2f s simulated in %.2f s (%.2fx), tx %d rx %d, drops %s",
                 stats.stop_reason.value, stats.sim_time_s, wall, stats.real_time_factor, self.counters.tx_frames,
                 self.counters.rx_frames, self.counters.drops())
        return stats

    # -------------------------------------------------------------------- tasks
    async def _sim_loop(self) -> None:
        assert self._stop is not None
        stop = self._stop
        sim = self.sim
        dt = sim.dt_s
        speed = self.cfg.speed
        end = self.cfg.end_t_s if self.cfg.end_t_s is not None else math.inf
        sched = self.sched
        tick = self.personality.tick
        send = self.send
        anchor_wall = time.monotonic()
        anchor_sim = sim.t_s
        last_lag_log = -math.inf
        while not stop.is_set():
            t_start = time.monotonic()
            self._drain_rx()
            now = time.monotonic()
            target = min(anchor_sim + (now - anchor_wall) * speed, end)
            deadline = now + MAX_BATCH_WALL_S
            n = 0
            while sim.t_s + 0.5 * dt <= target:
                sim.step()
                t = sim.t_s
                tick(t)
                if t + 1e-7 >= sched.next_due_s:
                    sched.emit_due(t, send)
                n += 1
                if (n & 15) == 0 and time.monotonic() > deadline:
                    break
            self.steps += n
            now = time.monotonic()
            if now - self.factory.last_heartbeat_wall > HEARTBEAT_WALL_MAX_S:
                send(self.factory.heartbeat())
            self._flush()
            if sim.t_s + 0.5 * dt >= end:
                self._stop_reason = StopReason.DURATION
                stop.set()
                break
            lag_wall = (target - sim.t_s) / speed
            if lag_wall > MAX_LAG_S:
                anchor_wall, anchor_sim = now, sim.t_s  # cannot keep up: run as fast as we can from here
                if now - last_lag_log > 10.0:
                    last_lag_log = now
                    log.info("simulation is slower than --speed %g (%.0f ms behind); running flat out", speed,
                             lag_wall * 1e3)
            self._account_load(t_start, now)
            next_wall = anchor_wall + (sim.t_s + dt - anchor_sim) / speed
            delay = next_wall - time.monotonic()
            await asyncio.sleep(max(delay, WAKE_PERIOD_S) if delay > 0 else 0)

    def _account_load(self, t_start: float, t_end: float) -> None:
        self._busy_s += t_end - t_start
        elapsed = t_end - self._load_t0
        if elapsed >= LOAD_WINDOW_S:
            self._load_value = min(1.0, self._busy_s / elapsed)
            self._busy_s = 0.0
            self._load_t0 = t_end

    async def _status_loop(self) -> None:
        assert self._stop is not None
        stop = self._stop
        period = self.cfg.status_period_s
        while not stop.is_set():
            try:
                async with asyncio.timeout(period):
                    await stop.wait()
            except TimeoutError:
                pass
            if stop.is_set():
                return
            c = self.counters
            drops = c.total_drops()
            log.info("t=%.1f s load %.0f%% tx %d frames rx %d frames, drops %s", self.sim.t_s,
                     self._load_value * 100.0, c.tx_frames, c.rx_frames, c.drops())
            if drops != self._reported_drops:
                self._reported_drops = drops
                log.warning("MAVLink input dropped: %s", c.drops())
                self.send_status_report()
