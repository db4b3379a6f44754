"""The companion daemon (``companion run``): MAVLink in, the one pipeline and driver, setpoints out.

One asyncio loop and a TaskGroup of named tasks:

- ``link``: opens the configured link (UDP, TCP, serial) and reopens it with capped
  exponential backoff when it drops;
- ``heartbeat``: our own HEARTBEAT as an onboard controller (component 191);
- ``setpoints``: the fixed-rate sender on its own timer. Setpoints computed on an IMU
  sample leave at once from the receive path (lowest latency); this task re-sends the
  latest one when no new one went out for a period, and never sends one built from
  stale input: without IMU data for ``stale_timeout_s`` it stops, inhibits reflexes
  and hands control back;
- ``watchdog``: the autopilot's HEARTBEAT timeout, measured stream rates against the
  requested ones;
- ``loop-lag``: how late the loop wakes up (a blocking call would show here);
- ``status``: a periodic log line and, with ``status_stream``, machine-readable status.

Received bytes are parsed in the transport callback and handled at once: decode →
``Pipeline.step`` → ``Driver.on_output`` → encode → send, with no queue between a
frame's arrival and its setpoint (the kernel's socket buffer is the only queue; a
loop that falls behind loses datagrams there, counted by the sender's sequence
numbers). Events are journaled (appended and flushed) before anything else sees
them; the status stream is keep-latest.

Everything on the vehicle's side runs on the autopilot's clock (message timestamps):
the control ticks, the estimator, the supervisor. Wall time is used only for what is
about the link itself: heartbeats, command time-outs, staleness of the stream.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, TextIO

from companion.config.service import ControlMode, ReturnMode, ServiceConfig
from companion.core.control.command import SetpointCommand
from companion.core.control.controller import ControlState, Transition
from companion.core.driver import PRESTREAM_S, Driver, DriverParams, DriverTick
from companion.core.pipeline import Pipeline, PipelineOutput
from companion.core.samples import AutopilotMode, AutopilotStateSample, ImuSample, LandedState
from companion.core.supervision.events import (
    Event,
    EventType,
    FaultEvent,
    FaultKind,
    LinkEvent,
    ModeChangeEvent,
    ReflexEvent,
    event_to_dict,
)
from companion.io.decode import DecoderConfig, MavlinkDecoder
from companion.io.encode import (
    SetpointEncoder,
    UnsafeSetpoint,
    encode_set_mode,
    px4_hold_custom_mode,
    px4_offboard_custom_mode,
    set_message_interval,
)
from companion.io.journal import Journal
from companion.link._mav import Message, mav
from companion.link.codec import LinkCounters, MavCodec
from companion.link.modes import GUID_OPTIONS_THRUST_AS_THRUST, AutopilotKind, CopterMode
from companion.link.signals import stop_on_signals
from companion.link.signing import SigningTimestampStore, load_signing_key
from companion.link.transport import Backoff, Link, LinkKeeper, Peer
from companion.link.urls import parse_url
from companion.runtime.services import make_bus, service_tasks

log = logging.getLogger(__name__)

COMMAND_TIMEOUT_S = 1.0  # MAVSDK waits ~2 s; a reflex cannot: retry sooner
COMMAND_RETRIES = 3
PARAM_TIMEOUT_S = 1.0
RATE_CHECK_PERIOD_S = 2.0  # wall seconds between stream-rate checks
RATE_CHECK_MIN_VEHICLE_S = 1.0  # vehicle seconds a rate is measured over, at least
LOOP_LAG_PERIOD_S = 0.02
STATUS_PERIOD_S = 0.1  # status stream (the demo's live view)
STATUS_LOG_PERIOD_S = 5.0
RELEASE_ON_EXIT_TIMEOUT_S = 1.0  # hand-back at shutdown: exit within 2 s whatever the autopilot says
TILT_ENCODER_MARGIN_DEG = 0.5  # the envelope clips to its limit exactly; the encoder's check must not trip on it
MODE_REQUEST_RETRY_S = 0.2
JUST_BOOTED_S = 5.0  # an autopilot first heard this soon after its boot was not flying for someone else
HANDBACK_POS_TOL_M = 0.01  # after a settled reflex, hand back once this close to its hold point
HANDBACK_MAX_WAIT_S = 3.0  # or after this long (vehicle clock) in the companion's hold
EVENTS_KEPT = 10_000  # Daemon.events keeps the latest this many (the journal keeps them all)
IMU_GAP_PERIODS = 3  # an IMU sample this many periods late inhibits reflexes (and hands control back)
# while the stream is silent, the wall-clock watchdog waits streams.stale_timeout_s (links and busy boards deliver
# in bursts; meanwhile no new setpoint is computed and the last one is only re-sent); a gap on the vehicle's clock
# (samples missing between two that arrived) is caught exactly, at IMU_GAP_PERIODS, when the stream resumes
STUCK_SAMPLES = 100  # equal consecutive IMU samples: a frozen sensor (PX4's DataValidator uses the same count)
BAD_SAMPLES = 3  # consecutive IMU samples the estimator rejects (stale attitude, implausible values, ...)
RECOVER_SAMPLES = 25  # good consecutive samples before reflexes are enabled again
IMU_PERIOD_WARMUP = 100  # samples before the stream's period is trusted for the gap check
STUCK_MOTION = 1e-3  # quaternion components / metres: the autopilot's own estimate moved while the IMU froze
# input lag: how late each IMU sample arrives against the stream's own pace (wall seconds per vehicle second,
# measured over the rate checks' windows); a loop that stalled finds a queue of old samples that arrive back to
# back with fresh wall times: more than streams.stale_timeout_s late inhibits (and hands control back) on the
# first of them, and they count as good for the recovery only once this close to the pace again
# the setpoint timer sends no copy of the last setpoint when the next tick's fresh one is due within the slack:
# this many IMU periods, at most RESEND_SLACK_MAX_PERIODS of the timer's (a tick runs on the first IMU sample at
# or after its mark: a 250 Hz IMU's ticks are 8 or 12 ms apart, and the 100 Hz timer re-sent 13-22 % of the
# setpoints 0-2 ms before a fresh one). A fresh setpoint past due (a late or stalled IMU) is not waited for.
RESEND_SLACK_IMU_PERIODS = 1.5
RESEND_SLACK_MAX_PERIODS = 0.5
INPUT_LAG_SLACK = 0.1  # the lag pays back 10 % faster than the pace, so arrival jitter never adds up
INPUT_FRESH_S = 0.05
PACE_LIMITS = (0.02, 50.0)  # wall s per vehicle s the pace is clamped to (a simulator at 1/50x .. 50x)
# the pace is measured only over windows in which the loop kept up (no loop stall, LOOP_STALL_MS, and no input lag
# as large): a loop that falls behind processes the vehicle's time slower than it passes, and would take that for
# the pace (a 50 ms stall in a window of >= 1 s moves it by <= 5 %, within INPUT_LAG_SLACK)
LOOP_STALL_MS = 50.0  # a loop wake-up this late is a fault event (the first 10, then every 100th; all counted)


# streams whose refused samples inhibit reflexes at once (BAD_SAMPLES in a row), by quantity
_CHECKED = {mav.MAVLINK_MSG_ID_HIGHRES_IMU: "IMU", mav.MAVLINK_MSG_ID_SCALED_IMU: "IMU",
            mav.MAVLINK_MSG_ID_RAW_IMU: "IMU", mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "attitude",
            mav.MAVLINK_MSG_ID_ATTITUDE: "attitude"}


class Authority(Enum):
    """Who flies the vehicle, as far as the companion knows."""

    AUTOPILOT = "autopilot"
    REQUESTING = "requesting"  # OFFBOARD / GUIDED asked for, not yet acknowledged
    COMPANION = "companion"
    RELEASING = "releasing"  # the hand-back mode asked for


@dataclass(frozen=True, slots=True)
class StreamRequest:
    name: str
    msg_id: int
    hz: float


@dataclass(slots=True)
class DaemonStats:
    imu_samples: int = 0
    setpoints_sent: int = 0
    setpoints_resent: int = 0
    unsafe_setpoints: int = 0  # refused by the encoder, never sent
    stale_inhibits: int = 0
    mode_requests: int = 0
    command_failures: int = 0
    reboots: int = 0
    link_opens: int = 0
    link_losses: int = 0
    autopilot_losses: int = 0
    handler_errors: int = 0
    events: int = 0
    loop_lag_max_ms: float = 0.0
    loop_lag_recent_ms: deque[float] = field(default_factory=lambda: deque(maxlen=500))
    loop_stalls: int = 0  # loop wake-ups LOOP_STALL_MS late or more
    input_lag_max_ms: float = 0.0  # the latest any IMU sample arrived against the stream's pace
    setpoint_gap_max_ms: float = 0.0  # longest wall time between setpoints sent (or the hand-back) while flying
    # the longest wall time from the arrival of the IMU sample whose tick asked for control to the mode request's
    # sendto (the companion's own share of a takeover's delay; the rest is the link and the autopilot)
    takeover_reaction_max_ms: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        lag = sorted(self.loop_lag_recent_ms)
        p99 = lag[min(len(lag) - 1, int(0.99 * len(lag)))] if lag else 0.0
        return {"imu_samples": self.imu_samples, "setpoints_sent": self.setpoints_sent,
                "setpoints_resent": self.setpoints_resent, "unsafe_setpoints": self.unsafe_setpoints,
                "stale_inhibits": self.stale_inhibits, "mode_requests": self.mode_requests,
                "command_failures": self.command_failures, "reboots": self.reboots, "link_opens": self.link_opens,
                "link_losses": self.link_losses, "autopilot_losses": self.autopilot_losses,
                "handler_errors": self.handler_errors, "events": self.events,
                "loop_lag_max_ms": round(self.loop_lag_max_ms, 3), "loop_lag_p99_ms": round(p99, 3),
                "loop_stalls": self.loop_stalls, "input_lag_max_ms": round(self.input_lag_max_ms, 3),
                "setpoint_gap_max_ms": round(self.setpoint_gap_max_ms, 3),
                "takeover_reaction_max_ms": round(self.takeover_reaction_max_ms, 3)}


class Daemon:
    """One vehicle, one link. ``await run()`` until SIGINT / SIGTERM / :meth:`request_stop`."""

    def __init__(self, cfg: ServiceConfig, *, status_stream: TextIO | None = None,
                 on_setpoint: Callable[[SetpointCommand, float], None] | None = None,
                 on_event: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.cfg = cfg
        self.vehicle = cfg.vehicle_params()
        self.vs = cfg.vehicle_settings()
        self.ls = cfg.link_settings()
        self.ss = cfg.stream_settings()
        self.cl = cfg.control_loop()
        self.aps = cfg.autopilot_settings()
        self.url = parse_url(self.ls.url)
        self.params = cfg.to_controller_params()
        self.pipeline = Pipeline(self.vehicle, cfg.to_pipeline_config())
        self.driver = Driver(self.vehicle, self.params, DriverParams(prestream_s=PRESTREAM_S))
        self.status_stream = status_stream
        self._on_setpoint = on_setpoint  # (command, perf_counter at send): benchmarks and tests
        self._on_event = on_event  # every event after it is journaled (in-process subscribers)
        self.stats = DaemonStats()
        self.counters = LinkCounters()
        key = load_signing_key(self.ls.signing_key_file) if self.ls.signing_key_file is not None else None
        self._ts_store = (SigningTimestampStore(self.ls.signing_timestamp_file)
                          if key is not None and self.ls.signing_timestamp_file is not None else None)
        self.codec = MavCodec(self.ls.own_sysid or 1, self.ls.own_compid, self.counters, key, self._ts_store)
        kind = None if self.aps.kind.value == "auto" else AutopilotKind(self.aps.kind.value)
        self.decoder = MavlinkDecoder(DecoderConfig(self.vehicle, sysid=self.vs.sysid or None, autopilot=kind,
                                                    imu_period_s=1.0 / self.ss.imu_hz if self.ss.imu_hz > 0 else None))
        js = cfg.journal_settings()
        self.journal = (Journal(js.path, rotate_bytes=js.rotate_bytes or 1 << 62) if js.path is not None else None)
        self.link: Link | None = None
        self.authority = Authority.AUTOPILOT
        self.autopilot_kind: AutopilotKind | None = kind
        self.target: tuple[int, int] | None = None  # the followed autopilot (sysid, compid)
        self.ap_state: AutopilotStateSample | None = None
        self.encoder: SetpointEncoder | None = None
        self.last_estimate: tuple[float, tuple[float, float, float], tuple[float, float, float]] | None = None
        # this run's latest events, for the summary and the status (bounded: hostile input can make an event per frame)
        self.events: deque[dict[str, Any]] = deque(maxlen=EVENTS_KEPT)
        self._stop: asyncio.Event | None = None
        self._done = asyncio.Event()  # set when the shutdown's hand-back is over: the link may close
        self._loop: asyncio.AbstractEventLoop | None = None
        self._acks: dict[int, asyncio.Future[int]] = {}
        self._params: dict[str, asyncio.Future[tuple[float, int]]] = {}
        self._last_imu_wall = -math.inf
        self._last_hb_wall = -math.inf
        self._autopilot_present = False
        self._inhibited = False
        self._inhibit_kind: FaultKind | None = None
        self._imu_timer: asyncio.TimerHandle | None = None
        self._imu_wall_period_s = 1.0 / max(self.ss.imu_hz, 1.0)
        self._prev_imu: tuple[Any, Any] = (None, None)
        self._stuck_n = 0
        self._stuck_ref: tuple[float, ...] | None = None
        self._stuck_declared = False
        self._bad_n = 0
        self._healthy_n = 0
        self._had_estimate = False
        self._rejects: dict[str, int] = {}  # consecutive messages the decoder refused, per quantity
        self._prev_imu_t: float | None = None
        self._imu_dt_n = 0
        self._imu_period_s = 1.0 / self.ss.imu_hz if self.ss.imu_hz > 0 else 0.02  # vehicle clock, running mean
        self._override = False  # the operator took control away: interaction mode does not grab it back
        self._check_already_flying = False
        self._last_cmd: SetpointCommand | None = None
        self._last_sp_wall = -math.inf
        self._gap_ref = -math.inf  # the last setpoint sent while the companion flies (send-gap measurement)
        self._lag_ref: tuple[float, float] | None = None  # (wall, vehicle time) of the previous IMU sample
        self._input_lag_s = 0.0
        self._pace: float | None = None  # wall seconds per vehicle second (1 in real time); None: not yet measured
        self._pace_ref: tuple[float, float] | None = None
        self._pace_window_lag_ms = 0.0  # the loop's latest wake-up in the current pace window
        self._mode_task: asyncio.Task[None] | None = None
        self._config_task: asyncio.Task[None] | None = None
        self._next_request_wall = 0.0
        self._return_custom_mode: int | None = None  # the autopilot's mode before the companion took over
        self._return_mode: AutopilotMode | None = None
        self._hold_t0: float | None = None  # vehicle time the reflex's hold began (hand-back pending)
        self._requested: list[StreamRequest] = []
        self._rate_counts: dict[int, int] = {}
        self._rate_window: tuple[float, dict[int, int]] | None = None
        self.measured_hz: dict[str, float] = {}
        self._low_streams: set[str] = set()
        self._tasks: set[asyncio.Task[Any]] = set()
        self.bus = make_bus(self)  # Zenoh ([zenoh] enabled): fed after the journal, never blocks the loop

    # ================================================================ events
    def _emit(self, ev: Event | dict[str, Any]) -> None:
        """Journal first (appended and flushed), then the status stream and the log."""
        d = ev if isinstance(ev, dict) else event_to_dict(ev)
        if self.journal is not None:
            d["seq"] = self.journal.append(d)
        self.stats.events += 1
        self.events.append(d)
        if self.bus is not None:
            self.bus.offer_event(d)
        if self.status_stream is not None:
            self._write_status({"kind": "event", **d})
        if self._on_event is not None:
            self._on_event(d)
        log.info("event %s t=%.3f %s", d.get("type"), d.get("t_s") or 0.0,
                 {k: v for k, v in d.items() if k not in ("v", "type", "t_s", "settings", "seq")})

    def _write_status(self, d: dict[str, Any]) -> None:
        s = self.status_stream
        if s is None:
            return
        try:
            s.write(json.dumps(d, separators=(",", ":")) + "\n")
            s.flush()
        except (OSError, ValueError):  # the reader went away: keep flying, stop writing
            self.status_stream = None

    @property
    def imu_age_s(self) -> float:
        """Wall seconds since the last accepted IMU sample (inf before the first)."""
        return time.monotonic() - self._last_imu_wall

    @property
    def bound_url(self) -> str | None:
        return self.link.bound_url if self.link is not None else None

    def _t(self) -> float:
        return self.decoder.t_latest_s if math.isfinite(self.decoder.t_latest_s) else 0.0

    # ================================================================== send
    def _send(self, msg: Message) -> None:
        link = self.link
        self.codec.send(msg, int(time.time() * 1e6))
        frames, _ = self.codec.take()
        if link is None or not frames:
            return
        link.send_frames(frames)
        c = self.counters
        c.tx_frames += len(frames)
        c.tx_bytes += sum(len(f) for f in frames)

    def _send_setpoint(self, cmd: SetpointCommand, resend: bool = False) -> bool:
        enc = self.encoder
        if enc is None or self.link is None:
            return False
        try:
            msg = enc.encode(self.codec.mav, cmd, max(0, round(cmd.t_s * 1000.0)))
        except UnsafeSetpoint as e:
            self.stats.unsafe_setpoints += 1
            if self.stats.unsafe_setpoints <= 10 or self.stats.unsafe_setpoints % 1000 == 0:
                self._emit(FaultEvent(cmd.t_s, FaultKind.UNSAFE_SETPOINT, str(e)))
            return False
        self._send(msg)
        now = time.perf_counter()
        self._last_sp_wall = mono = time.monotonic()
        flying = self.authority in (Authority.COMPANION, Authority.REQUESTING)
        if flying:
            self._note_send_gap(mono)
        self._gap_ref = mono if flying else -math.inf
        if resend:
            self.stats.setpoints_resent += 1
        else:
            self.stats.setpoints_sent += 1
        if self._on_setpoint is not None:
            self._on_setpoint(cmd, now)
        return True

    def _note_send_gap(self, now: float) -> None:
        if self._gap_ref > -math.inf:
            gap_ms = (now - self._gap_ref) * 1e3
            if gap_ms > self.stats.setpoint_gap_max_ms:
                self.stats.setpoint_gap_max_ms = gap_ms

    async def _command(self, msg: Message, command: int, what: str, *, first_sent: bool = False) -> bool:
        """Send a COMMAND_LONG and wait for its COMMAND_ACK (retried); a refusal is a fault event. ``first_sent``:
        the caller sent the first attempt in this loop iteration (no acknowledgement can have been read since)."""
        assert self._loop is not None
        result: int | None = None
        t0 = time.monotonic()
        for attempt in range(COMMAND_RETRIES):
            fut: asyncio.Future[int] = self._loop.create_future()
            self._acks[command] = fut
            if attempt > 0 or not first_sent:
                self._send(msg)
            try:
                async with asyncio.timeout(COMMAND_TIMEOUT_S):
                    result = await fut
            except TimeoutError:
                result = None
                continue
            finally:
                self._acks.pop(command, None)
            if result == mav.MAV_RESULT_ACCEPTED:
                log.debug("%s: accepted after %.1f ms (attempt %d)", what, (time.monotonic() - t0) * 1e3, attempt + 1)
                return True
            break  # refused: retrying the same command will not change the answer now
        self.stats.command_failures += 1
        self._emit(FaultEvent(self._t(), FaultKind.COMMAND_FAILED,
                              f"{what}: {'no COMMAND_ACK' if result is None else f'result {result}'}"))
        return False

    async def _param(self, name: str, value: float | None = None, ptype: int = mav.MAV_PARAM_TYPE_INT32
                     ) -> tuple[float, int] | None:
        """Read (``value`` None) or set a parameter; the PARAM_VALUE the autopilot answers with."""
        assert self._loop is not None and self.target is not None
        sysid, compid = self.target
        for _ in range(COMMAND_RETRIES):
            fut: asyncio.Future[tuple[float, int]] = self._loop.create_future()
            self._params[name] = fut
            if value is None:
                self._send(self.codec.mav.param_request_read_encode(sysid, compid, name.encode(), -1))
            else:
                self._send(self.codec.mav.param_set_encode(sysid, compid, name.encode(), float(value), ptype))
            try:
                async with asyncio.timeout(PARAM_TIMEOUT_S):
                    return await fut
            except TimeoutError:
                continue
            finally:
                self._params.pop(name, None)
        return None

    # ============================================================= receive
    def _on_rx(self, peer: Peer, data: bytes) -> None:
        for msg in self.codec.decode(peer.parser, data, peer.datagram):
            try:
                self._handle(msg)
            except Exception:  # bad input never stops the daemon
                self.stats.handler_errors += 1
                if self.stats.handler_errors <= 10:
                    log.exception("handling %s failed", msg.get_type())

    def _handle(self, msg: Message) -> None:
        mid = msg.get_msgId()
        if mid == mav.MAVLINK_MSG_ID_COMMAND_ACK:
            self._on_ack(msg)
            return
        if mid == mav.MAVLINK_MSG_ID_PARAM_VALUE:
            self._on_param_value(msg)
            return
        quantity = _CHECKED.get(mid)
        if quantity is not None:
            before = self.decoder.counters.rejected_total
            sample = self.decoder.decode(msg)
            if self.decoder.counters.rejected_total > before:
                # the followed autopilot's sample was refused (non-finite, implausible, non-unit, stale, duplicate)
                n = self._rejects[quantity] = self._rejects.get(quantity, 0) + 1
                if n == BAD_SAMPLES:
                    rej = {f"{k}.{r.value}": c for (k, r), c in self.decoder.counters.rejected.items()}
                    self._inhibit(FaultKind.BAD_INPUT, f"{BAD_SAMPLES} {quantity} samples in a row refused by the "
                                                       f"decoder (so far: {rej})")
            elif sample is not None:
                self._rejects[quantity] = 0
        else:
            sample = self.decoder.decode(msg)
        if self.decoder.take_reboot():
            self._on_reboot()
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT and self.decoder.source is not None \
                and (msg.get_srcSystem(), msg.get_srcComponent()) == self.decoder.source:
            self._on_autopilot_heartbeat()
        if sample is None:
            return
        self._rate_counts[mid] = self._rate_counts.get(mid, 0) + 1
        if isinstance(sample, ImuSample):
            self._on_imu(sample)
        elif isinstance(sample, AutopilotStateSample):
            self.pipeline.push(sample)
            self._on_autopilot_state(sample)
        else:
            self.pipeline.push(sample)

    def _on_ack(self, msg: Message) -> None:
        if self.target is not None and msg.get_srcSystem() != self.target[0]:
            return
        if msg.result == mav.MAV_RESULT_IN_PROGRESS:
            return
        fut = self._acks.get(msg.command)
        if fut is not None and not fut.done():
            fut.set_result(int(msg.result))

    def _on_param_value(self, msg: Message) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        fut = self._params.get(name.rstrip("\x00"))
        if fut is not None and not fut.done():
            fut.set_result((float(msg.param_value), int(msg.param_type)))

    def _already_flying(self, t_s: float) -> None:
        self._check_already_flying = False
        st = self.ap_state
        if st is not None and st.armed and t_s > JUST_BOOTED_S and self.cl.mode is not ControlMode.MONITOR:
            # the daemon (re)started beside a vehicle already flying: it is the autopilot's (perhaps after a
            # failsafe that took it from a companion that died); interaction waits for cmd/mode or a new flight
            self._override = True
            log.warning("t=%.1f the vehicle is already flying: interaction waits for cmd/mode or the next flight",
                        t_s)

    def _on_imu(self, s: ImuSample) -> None:
        if self._check_already_flying:
            self._already_flying(s.t_s)
        now = time.monotonic()
        lag_s = self._input_lag(now, s.t_s)
        if self._last_imu_wall > 0.0:
            gap = now - self._last_imu_wall
            if gap < 1.0:  # the expected arrival interval (wall), for the gap watchdog
                self._imu_wall_period_s += 0.05 * (gap - self._imu_wall_period_s)
        self._last_imu_wall = now
        self.stats.imu_samples += 1
        self._arm_imu_watchdog()
        if lag_s > self.ss.stale_timeout_s and self._autopilot_present:
            self._inhibit(FaultKind.STALE_INPUT, f"IMU sample {lag_s * 1e3:.0f} ms late (queued behind a stalled "
                                                 "loop or link): reflexes inhibited")
        if self._prev_imu_t is not None:
            dt = s.t_s - self._prev_imu_t
            self._imu_dt_n += 1
            # judged once the period is known: the stream starts at the autopilot's default rate, not ours
            if self._imu_dt_n > IMU_PERIOD_WARMUP and dt > IMU_GAP_PERIODS * self._imu_period_s:
                self._inhibit(FaultKind.STALE_INPUT, f"{dt * 1e3:.0f} ms without IMU samples (vehicle clock): "
                                                     "reflexes inhibited")
            elif dt > 0.0:  # the stream's own period (an autopilot may send fewer than requested)
                self._imu_period_s += 0.02 * (dt - self._imu_period_s)
        self._prev_imu_t = s.t_s
        self._check_stuck(s)
        out = self.pipeline.step(s)
        if out.per_sample is None and self._had_estimate:
            self._bad_n += 1
            if self._bad_n == BAD_SAMPLES:
                rejected = self.pipeline.raw.stats.rejected_steps  # built only here: it is not free
                reasons = ", ".join(f"{r.value} {n}" for r, n in rejected.items() if n) or "unknown"
                self._inhibit(FaultKind.BAD_INPUT, f"{BAD_SAMPLES} IMU samples in a row rejected by the estimator "
                                                   f"(so far: {reasons})")
        else:
            self._bad_n = 0
            self._had_estimate = self._had_estimate or out.per_sample is not None
        if self._inhibited:
            unhealthy = (self._bad_n or (self._stuck_declared and self._stuck_n > 0) or any(self._rejects.values())
                         or lag_s > INPUT_FRESH_S)
            self._healthy_n = 0 if unhealthy else self._healthy_n + 1
            if self._healthy_n >= RECOVER_SAMPLES:
                self._recover(s.t_s)
            else:
                for ev in out.events:  # journaled, but nothing of them drives a reflex
                    self._emit(ev)
                return
        self.driver.on_gyro(s.gyro_b)
        self._on_output(out)

    # ------------------------------------------------------------ input health
    def _input_lag(self, now: float, t_s: float) -> float:
        """How late this IMU sample arrives (wall s) against the stream's pace: a later arrival adds to the
        lag, an earlier one (a queue draining) pays it back; never below 0."""
        ref = self._lag_ref
        self._lag_ref = (now, t_s)
        pace = self._pace
        if ref is None or pace is None or not 0.0 < t_s - ref[1] < 1.0:
            return self._input_lag_s  # first, reordered, across a dropout, or the pace not known yet: not judged
        lag = self._input_lag_s + (now - ref[0]) - (1.0 + INPUT_LAG_SLACK) * pace * (t_s - ref[1])
        self._input_lag_s = lag = lag if lag > 0.0 else 0.0
        if lag * 1e3 > self.stats.input_lag_max_ms:
            self.stats.input_lag_max_ms = lag * 1e3
        return lag

    def _update_pace(self) -> None:
        """Wall seconds per vehicle second over at least RATE_CHECK_MIN_VEHICLE_S of the vehicle's clock: the
        latest IMU sample's time against its arrival. (Not the decoder's latest time: before the first sample
        that is 0.0, and a stream starting at 1 s of vehicle time after 1 s of wall time gave a pace of 0.5,
        which made every later sample look late: the lag then kept the pace from being measured again.)"""
        t, now = self._prev_imu_t, self._last_imu_wall
        ref = self._pace_ref
        if t is None or not math.isfinite(t):
            return
        if ref is None or t < ref[1]:
            self._pace_ref = (now, t)
            self._pace_window_lag_ms = 0.0
        elif t - ref[1] >= RATE_CHECK_MIN_VEHICLE_S:
            if self._pace_window_lag_ms < LOOP_STALL_MS and self._input_lag_s * 1e3 < LOOP_STALL_MS:
                self._pace = min(PACE_LIMITS[1], max(PACE_LIMITS[0], (now - ref[0]) / (t - ref[1])))
            self._pace_ref = (now, t)
            self._pace_window_lag_ms = 0.0

    def _check_stuck(self, s: ImuSample) -> None:
        """A frozen IMU repeats its values exactly; a real sensor's noise never does, but an ideal simulated
        one at rest may: frozen means equal samples while the autopilot's attitude or position moves."""
        if not (s.accel_b == self._prev_imu[0] and s.gyro_b == self._prev_imu[1]):
            self._prev_imu = (s.accel_b, s.gyro_b)
            self._stuck_n = 0
            self._stuck_declared = False
            return
        self._stuck_n += 1
        if self._stuck_n == 1:
            self._stuck_ref = self._motion_ref()
        elif self._stuck_n % STUCK_SAMPLES == 0 and not self._inhibited:
            now = self._motion_ref()
            ref = self._stuck_ref
            if ref is not None and now is not None and max(abs(a - b) for a, b in zip(ref, now)) > STUCK_MOTION:
                self._stuck_declared = True
                self._inhibit(FaultKind.STUCK_INPUT, f"{self._stuck_n} equal IMU samples while the vehicle moves: "
                                                     "the sensor or its driver froze")

    def _motion_ref(self) -> tuple[float, ...] | None:
        att = self.driver.state(self._t())
        if att is None:
            return None
        return (*att.q_ned_b, *att.pos_ned)

    def _imu_gap_limit_s(self) -> float:
        return max(IMU_GAP_PERIODS * self._imu_wall_period_s, self.ss.stale_timeout_s)

    def _arm_imu_watchdog(self) -> None:
        """The IMU gap watchdog: fires when no IMU sample has arrived for IMU_GAP_PERIODS periods (wall).
        One timer, moved on lazily: a sample only notes its arrival (``_last_imu_wall``); the timer, when it
        fires, waits out what is left of the limit after the latest sample (no timer made and cancelled per
        sample in the loop)."""
        if self._imu_timer is None and self._loop is not None:
            self._imu_timer = self._loop.call_later(self._imu_gap_limit_s(), self._check_imu_gap)

    def _check_imu_gap(self) -> None:
        self._imu_timer = None
        limit = self._imu_gap_limit_s()
        left = limit - (time.monotonic() - self._last_imu_wall)
        if left > 0.0 and self._loop is not None:
            self._imu_timer = self._loop.call_later(left, self._check_imu_gap)
            return
        self._on_imu_gap(limit)

    def _on_imu_gap(self, limit_s: float) -> None:
        if self._autopilot_present:
            self._inhibit(FaultKind.STALE_INPUT, f"no IMU sample for {limit_s * 1e3:.0f} ms: reflexes inhibited")

    def _inhibit(self, kind: FaultKind, detail: str) -> None:
        """Input not to be trusted: no reflex, no setpoint from it; control handed back at once."""
        self._healthy_n = 0
        if self._inhibited:
            if kind is not self._inhibit_kind:  # a different fault meanwhile is reported too (no second hand-back)
                self._inhibit_kind = kind
                self._emit(FaultEvent(self._t(), kind, detail))
            return
        self._inhibited = True
        self._inhibit_kind = kind
        self.stats.stale_inhibits += 1
        self._emit(FaultEvent(self._t(), kind, detail))
        if self.authority in (Authority.COMPANION, Authority.REQUESTING):
            self._release(kind.value)
        else:
            self.driver.hand_back()
        self._last_cmd = None

    def _recover(self, t_s: float) -> None:
        self._inhibited = False
        self._emit(FaultEvent(t_s, FaultKind.INPUT_RECOVERED, f"{RECOVER_SAMPLES} good IMU samples: reflexes enabled"))

    def _on_output(self, out: PipelineOutput) -> None:
        e = out.estimate
        if e is not None and e.valid:
            self.last_estimate = (e.t_s, e.force_ned, e.torque_ned)
        # the tick first: a collision's reflex setpoint and mode request leave before the sample's events are
        # journaled, streamed and logged (file and pipe writes; the collision event is one of them)
        tick = self.driver.on_output(out)
        if tick is not None:
            self._on_tick(tick)
        if e is not None and e.valid and self.bus is not None:
            self.bus.offer_wrench(e.t_s, e.force_ned, e.torque_ned)
        for ev in out.events:
            self._emit(ev)
        for c in out.calibration:
            self._emit(event_to_dict(c))

    # =========================================================== control
    def _on_tick(self, tick: DriverTick) -> None:
        # the reflex's setpoint and its mode request leave first; the transitions' events (journal, status
        # stream, log: file and pipe writes, several ms on a loaded machine) after them, queued behind the
        # mode request's task (call_soon keeps the order, and both run before the next datagram is read).
        # Their payloads are taken now: the driver may hand back below.
        events = [ev for ev in (self._transition_event(tr) for tr in tick.transitions) if ev is not None]
        try:
            self._act(tick)
        finally:
            if events:
                if self._loop is not None:
                    self._loop.call_soon(self._emit_all, events)
                else:
                    self._emit_all(events)

    def _emit_all(self, events: list[ReflexEvent]) -> None:
        for ev in events:
            self._emit(ev)

    def _act(self, tick: DriverTick) -> None:
        """Send the tick's setpoint; hand control back or ask for it."""
        cmd = tick.command
        self._last_cmd = cmd
        ardupilot = self.autopilot_kind is AutopilotKind.ARDUPILOT
        flying_us = self.authority in (Authority.COMPANION, Authority.REQUESTING)
        # PX4: stream from the start (OFFBOARD needs > 1 s of stream); ArduPilot's GUIDED needs none, and a
        # hold-here stream would steer a vehicle someone else put in GUIDED
        if not ardupilot or flying_us or tick.want_control:
            self._send_setpoint(cmd)
        state = tick.output.state
        if flying_us and self.cl.mode is ControlMode.MONITOR and state in (ControlState.HOLD, ControlState.MONITOR):
            if state is ControlState.HOLD and not self._hold_reached(tick):
                return  # the companion flies its hold a little longer: the autopilot would hold where it is now
            self._release("reflex_end")
        elif tick.want_control and self.authority is Authority.AUTOPILOT and not self._inhibited:
            if self.cl.mode is not ControlMode.MONITOR:
                if not self._airborne():
                    self._override = False  # on the ground: the next flight's interaction is the companion's
                    return  # interaction starts in the air: a vehicle on the ground is the autopilot's to lift
                if self._override:
                    return  # the operator took interaction control away: not grabbed back unasked
            self._request_control()

    def _hold_reached(self, tick: DriverTick) -> bool:
        """The reflex's hold point reached (a stop holds the collision point, a bounce its target; the
        autopilot's own hold keeps the position it is handed back at), or waited for long enough."""
        t = tick.command.t_s
        if self._hold_t0 is None:
            self._hold_t0 = t
        s = self.driver.state(t)
        r = tick.output.reference.pos_ned
        err = math.dist(r, s.pos_ned) if s is not None else 0.0
        if err <= HANDBACK_POS_TOL_M or t - self._hold_t0 >= HANDBACK_MAX_WAIT_S:
            self._hold_t0 = None
            return True
        return False

    def _airborne(self) -> bool:
        """In the air by the autopilot's land detector and by the supervisor's own phase."""
        ls = self.pipeline.landed_state
        if ls in (LandedState.ON_GROUND, LandedState.TAKEOFF, LandedState.LANDING):
            return False
        return not self.pipeline.supervisor.landed

    def _transition_event(self, tr: Transition) -> ReflexEvent | None:
        pos = self.driver.state(tr.t_s)
        p = pos.pos_ned if pos is not None else (math.nan, math.nan, math.nan)
        reaction = self.params.reaction.value
        if tr.new is ControlState.REFLEX:
            return ReflexEvent(tr.t_s, reaction, tr.new.value, tr.reason.value, p)
        if tr.old is ControlState.REFLEX:
            return ReflexEvent(tr.t_s, reaction, tr.new.value, tr.reason.value, p, EventType.REFLEX_END)
        return None

    def _takeover_mode(self) -> int:
        if self.autopilot_kind is AutopilotKind.ARDUPILOT:
            return int(CopterMode.GUIDED)
        return px4_offboard_custom_mode()

    def _hold_mode(self) -> int:
        if self.autopilot_kind is AutopilotKind.ARDUPILOT:
            return int(CopterMode.LOITER)
        return px4_hold_custom_mode()

    def _request_control(self) -> None:
        now = time.monotonic()
        if self.target is None or self.autopilot_kind is None or self.encoder is None:
            return
        if (self._mode_task is not None and not self._mode_task.done()) or now < self._next_request_wall:
            return
        st = self.ap_state
        if st is not None and st.mode is not AutopilotMode.OFFBOARD:
            self._return_custom_mode = st.custom_mode
            self._return_mode = st.mode
        self.authority = Authority.REQUESTING
        self.stats.mode_requests += 1
        # the first attempt leaves now, with the tick's setpoint: before this sample's events are journaled,
        # streamed and logged, and before the other callbacks queued in this loop iteration
        msg = self._mode_message(self._takeover_mode())
        self._send(msg)
        if self._last_imu_wall > 0.0:
            ms = (time.monotonic() - self._last_imu_wall) * 1e3
            if ms > self.stats.takeover_reaction_max_ms:
                self.stats.takeover_reaction_max_ms = ms
        self._mode_task = self._spawn(self._await_mode(msg, Authority.COMPANION, "take control", first_sent=True),
                                      "mode-request")

    def _release(self, reason: str) -> None:
        """Hand control back to the autopilot (the mode it was in, or its hold mode)."""
        if self.authority in (Authority.AUTOPILOT, Authority.RELEASING):
            return
        self._hold_t0 = None
        self.driver.hand_back()
        self._last_cmd = None
        target = self._hold_mode()
        prev = self._return_custom_mode
        if (self.aps.return_mode is ReturnMode.PREVIOUS and prev is not None
                and self._return_mode not in (None, AutopilotMode.OFFBOARD, AutopilotMode.OTHER)):
            target = prev
        log.info("t=%.3f handing control back (%s)", self._t(), reason)
        self._note_send_gap(time.monotonic())  # the autopilot went this long without a setpoint of ours
        self._gap_ref = -math.inf
        self.authority = Authority.RELEASING
        if self._mode_task is not None and not self._mode_task.done():
            self._mode_task.cancel()
        self._mode_task = self._spawn(self._set_mode(target, Authority.AUTOPILOT, f"hand back ({reason})"),
                                      "mode-release")

    def _mode_message(self, custom_mode: int) -> Message:
        assert self.target is not None and self.autopilot_kind is not None
        return encode_set_mode(self.codec.mav, self.autopilot_kind, custom_mode, target_system=self.target[0],
                               target_component=self.target[1])

    async def _set_mode(self, custom_mode: int, on_success: Authority, what: str) -> None:
        await self._await_mode(self._mode_message(custom_mode), on_success, what)

    async def _await_mode(self, msg: Message, on_success: Authority, what: str, *, first_sent: bool = False) -> None:
        """Send the DO_SET_MODE ``msg`` (unless ``first_sent``: its first attempt has left) until acknowledged;
        ``on_success`` is who flies then."""
        ok = await self._command(msg, mav.MAV_CMD_DO_SET_MODE, what, first_sent=first_sent)
        if ok:
            self.authority = on_success
        elif on_success is Authority.COMPANION:
            self.authority = Authority.AUTOPILOT
            self._next_request_wall = time.monotonic() + MODE_REQUEST_RETRY_S
        else:
            # the hand-back was refused or unanswered: stop streaming engaged setpoints either way; the
            # autopilot's own offboard-loss failsafe takes over
            self.authority = Authority.AUTOPILOT

    def _on_autopilot_state(self, st: AutopilotStateSample) -> None:
        old = self.ap_state
        self.ap_state = st
        if old is None:
            self._check_already_flying = True  # on the next IMU sample, which carries the vehicle's time
        if old is not None and old.mode is st.mode and old.armed == st.armed and old.custom_mode == st.custom_mode:
            return
        by_us = self.authority in (Authority.REQUESTING, Authority.RELEASING)
        self._emit(ModeChangeEvent(st.t_s, old.mode.value if old is not None else "unknown", st.mode.value,
                                   st.armed, st.custom_mode, by_us))
        if st.mode is AutopilotMode.OFFBOARD and self.authority is Authority.REQUESTING:
            self.authority = Authority.COMPANION
        elif self.authority is Authority.COMPANION and st.mode is not AutopilotMode.OFFBOARD:
            # the operator, an RC switch or a failsafe took over: respect it
            log.warning("t=%.3f the autopilot left %s (%s): control is the autopilot's", st.t_s,
                        AutopilotMode.OFFBOARD.value, st.mode.value)
            self.authority = Authority.AUTOPILOT
            self.driver.hand_back()
            self._override = True
        if not st.armed and self.authority is not Authority.AUTOPILOT:
            self.authority = Authority.AUTOPILOT
            self.driver.hand_back()

    # ======================================================== autopilot
    def _on_autopilot_heartbeat(self) -> None:
        self._last_hb_wall = time.monotonic()
        if self._autopilot_present:
            return
        self._autopilot_present = True
        src = self.decoder.source
        assert src is not None
        self.target = src
        self.autopilot_kind = self.decoder.autopilot or self.autopilot_kind
        if self.ls.own_sysid is None:
            self.codec.mav.srcSystem = src[0]
        if self.autopilot_kind is AutopilotKind.ARDUPILOT:
            self.driver.dp = DriverParams(fly_reference=self.driver.dp.fly_reference, prestream_s=0.0)
        kind = self.autopilot_kind.value if self.autopilot_kind is not None else "unknown"
        self._emit(LinkEvent(self._t(), "autopilot_found", f"{kind} system {src[0]} component {src[1]}"))
        self._configure()

    def _configure(self) -> None:
        if self._config_task is not None and not self._config_task.done():
            self._config_task.cancel()
        self._config_task = self._spawn(self._configure_autopilot(), "configure")

    def _streams(self) -> list[StreamRequest]:
        ss = self.ss
        outputs = (("SERVO_OUTPUT_RAW", mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW)
                   if self.autopilot_kind is AutopilotKind.ARDUPILOT
                   else ("ACTUATOR_OUTPUT_STATUS", mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS))
        out = [StreamRequest("HIGHRES_IMU", mav.MAVLINK_MSG_ID_HIGHRES_IMU, ss.imu_hz),
               StreamRequest("ATTITUDE_QUATERNION", mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, ss.attitude_hz),
               StreamRequest("LOCAL_POSITION_NED", mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, ss.position_hz),
               StreamRequest(outputs[0], outputs[1], ss.motor_outputs_hz),
               StreamRequest("EXTENDED_SYS_STATE", mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, ss.extended_sys_state_hz)]
        return [s for s in out if s.hz > 0]

    async def _configure_autopilot(self) -> None:
        """Streams by SET_MESSAGE_INTERVAL (each acknowledged), then the setpoint encoding."""
        assert self.target is not None
        sysid, compid = self.target
        self._requested = self._streams()
        for s in self._requested:
            msg = set_message_interval(self.codec.mav, s.msg_id, s.hz, target_system=sysid, target_component=compid)
            await self._command(msg, mav.MAV_CMD_SET_MESSAGE_INTERVAL, f"stream {s.name} at {s.hz:g} Hz")
        climb_rate = False
        up, down = 2.5, 1.5
        if self.autopilot_kind is AutopilotKind.ARDUPILOT:
            got = await self._param("GUID_OPTIONS")
            opts = int(got[0]) if got is not None else 0
            if not opts & GUID_OPTIONS_THRUST_AS_THRUST and self.aps.set_guid_options:
                got = await self._param("GUID_OPTIONS", opts | GUID_OPTIONS_THRUST_AS_THRUST,
                                        got[1] if got is not None else mav.MAV_PARAM_TYPE_INT32)
                opts = int(got[0]) if got is not None else opts
            climb_rate = not opts & GUID_OPTIONS_THRUST_AS_THRUST
            if climb_rate:
                for name in ("WPNAV_SPEED_UP", "WPNAV_SPEED_DN"):
                    v = await self._param(name)
                    if v is not None and math.isfinite(v[0]) and v[0] > 0:
                        if name.endswith("UP"):
                            up = v[0] / 100.0
                        else:
                            down = v[0] / 100.0
                log.warning("ArduPilot GUID_OPTIONS bit 3 is clear: SET_ATTITUDE_TARGET thrust is sent as a climb "
                            "rate (up %.2f m/s, down %.2f m/s at the limits)", up, down)
        assert self.autopilot_kind is not None
        self.encoder = SetpointEncoder(self.autopilot_kind, sysid, compid,
                                       self.params.envelope.tilt_max_deg + TILT_ENCODER_MARGIN_DEG,
                                       thrust_is_climb_rate=climb_rate, climb_up_m_s=up, climb_down_m_s=down,
                                       max_rate_rad_s=self.params.max_rate_rad_s + 1e-6)
        log.info("autopilot configured: %d streams, setpoints %s", len(self._requested),
                 "as climb rate" if climb_rate else "as normalised thrust")

    def _on_reboot(self) -> None:
        self._prev_imu_t = None
        self._imu_dt_n = 0
        self.stats.reboots += 1
        t = self._t()
        if self.authority is not Authority.AUTOPILOT:
            self.authority = Authority.AUTOPILOT
        self.pipeline.reset()
        self.driver.hand_back()
        self._last_cmd = None
        self.ap_state = None
        self._rate_window = None
        self._emit(FaultEvent(t, FaultKind.AUTOPILOT_REBOOT, "the autopilot's clock went back: state reset"))
        if self.target is not None:
            self._configure()

    # ============================================================== tasks
    def _spawn(self, coro: Any, name: str) -> asyncio.Task[Any]:
        t = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)
        return t

    async def _sleep(self, s: float) -> bool:
        """Sleep ``s`` or until stop; True if stopping."""
        assert self._stop is not None
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(s):
                await self._stop.wait()
        return self._stop.is_set()

    async def _link_task(self) -> None:
        """The link layer's keeper opens the link and reopens it with capped backoff when it drops."""
        keeper = LinkKeeper(self.url, self.counters, self.codec.new_parser, self._on_rx,
                            backoff=Backoff(self.ls.reconnect_backoff_initial_s, self.ls.reconnect_backoff_max_s),
                            on_up=self._on_link_up, on_down=self._on_link_down)
        self._keeper = keeper
        run = asyncio.ensure_future(keeper.run())
        try:
            await self._done.wait()  # after the shutdown's hand-back, which needs the link
        finally:
            run.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await run
            self.link = None

    def _on_link_up(self, link: Link) -> None:
        self.link = link
        self.stats.link_opens += 1
        self._emit(LinkEvent(self._t(), "link_up", link.bound_url))
        self._send(self._heartbeat())

    def _on_link_down(self, reason: str) -> None:
        self.stats.link_losses += 1
        self.link = None
        self._emit(LinkEvent(self._t(), "link_lost", reason))
        self._lose_autopilot("link lost")

    def _heartbeat(self) -> Message:
        state = mav.MAV_STATE_ACTIVE if self.authority is Authority.COMPANION else mav.MAV_STATE_STANDBY
        return self.codec.mav.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                               state, 3)

    async def _heartbeat_task(self) -> None:
        period = 1.0 / self.ls.heartbeat_hz
        while not await self._sleep(period):
            self._send(self._heartbeat())

    async def _setpoint_task(self) -> None:
        period = 1.0 / self.cl.setpoint_rate_hz
        while not await self._sleep(period):
            now = time.monotonic()
            stale = now - self._last_imu_wall > self.ss.stale_timeout_s
            if stale or self._inhibited:
                if stale and self._autopilot_present and self.stats.imu_samples > 0:
                    self._inhibit(FaultKind.STALE_INPUT,
                                  f"no IMU sample for {self.ss.stale_timeout_s:g} s: reflexes inhibited")
                continue  # never a setpoint built from stale data
            cmd = self._last_cmd
            if cmd is None or now - self._last_sp_wall < period:
                continue
            flying_us = self.authority in (Authority.COMPANION, Authority.REQUESTING)
            if self.autopilot_kind is AutopilotKind.ARDUPILOT and not flying_us:
                continue
            slack = min(RESEND_SLACK_IMU_PERIODS * self._imu_wall_period_s, RESEND_SLACK_MAX_PERIODS * period)
            if 0.0 <= self._fresh_setpoint_due_wall() - now <= slack:
                continue  # a fresh one comes with an IMU sample due within the slack: no copy just before it
            self._send_setpoint(cmd, resend=True)

    def _fresh_setpoint_due_wall(self) -> float:
        """When (monotonic) the next scheduled tick's setpoint should leave: the IMU sample at or after the
        driver's next tick time, counted in samples from the latest one at the stream's wall period (-inf when
        not known). Past due (a late or stalled stream): the resend goes out."""
        t_last, nxt = self._prev_imu_t, self.driver.next_tick_t_s
        if t_last is None or not math.isfinite(nxt) or self._imu_period_s <= 0.0:
            return -math.inf
        n = max(0, math.ceil((nxt - t_last) / self._imu_period_s - 1e-6))
        return self._last_imu_wall + n * self._imu_wall_period_s

    async def _watchdog_task(self) -> None:
        while not await self._sleep(RATE_CHECK_PERIOD_S / 4):
            now = time.monotonic()
            if self._autopilot_present and now - self._last_hb_wall > self.ls.autopilot_timeout_s:
                self._lose_autopilot(f"no HEARTBEAT for {self.ls.autopilot_timeout_s:g} s")
            self._check_rates()
            self._update_pace()

    def _lose_autopilot(self, why: str) -> None:
        if not self._autopilot_present:
            return
        self._autopilot_present = False
        self.stats.autopilot_losses += 1
        self.authority = Authority.AUTOPILOT
        self._gap_ref = -math.inf
        self.driver.hand_back()
        self._last_cmd = None
        self._emit(LinkEvent(self._t(), "autopilot_lost", why))

    def _check_rates(self) -> None:
        t = self.decoder.t_latest_s
        if not math.isfinite(t) or not self._requested:
            return
        if self._rate_window is None:
            self._rate_window = (t, dict(self._rate_counts))
            return
        t0, c0 = self._rate_window
        span = t - t0
        if span < RATE_CHECK_MIN_VEHICLE_S:
            return
        self._rate_window = (t, dict(self._rate_counts))
        for s in self._requested:
            hz = (self._rate_counts.get(s.msg_id, 0) - c0.get(s.msg_id, 0)) / span
            self.measured_hz[s.name] = round(hz, 1)
            low = hz < self.ss.min_rate_fraction * s.hz
            if low and s.name not in self._low_streams:
                self._low_streams.add(s.name)
                self._emit(FaultEvent(t, FaultKind.STREAM_RATE_LOW,
                                      f"{s.name}: {hz:.1f} Hz measured, {s.hz:g} Hz requested"))
            elif not low:
                self._low_streams.discard(s.name)

    async def _loop_lag_task(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            if await self._sleep(LOOP_LAG_PERIOD_S):
                return
            lag_ms = max(0.0, (loop.time() - t0 - LOOP_LAG_PERIOD_S) * 1e3)
            self.stats.loop_lag_recent_ms.append(lag_ms)
            if lag_ms > self._pace_window_lag_ms:
                self._pace_window_lag_ms = lag_ms
            if lag_ms > self.stats.loop_lag_max_ms:
                self.stats.loop_lag_max_ms = lag_ms
            if lag_ms >= LOOP_STALL_MS:
                self.stats.loop_stalls += 1
                n = self.stats.loop_stalls
                if n <= 10 or n % 100 == 0:
                    self._emit(FaultEvent(self._t(), FaultKind.LOOP_STALL,
                                          f"the event loop woke {lag_ms:.0f} ms late (stall {n}; longest setpoint gap "
                                          f"so far {self.stats.setpoint_gap_max_ms:.0f} ms); queued input is judged "
                                          "by its lag"))

    def status(self) -> dict[str, Any]:
        st = self.ap_state
        e = self.last_estimate
        return {
            "kind": "status", "t_s": round(self._t(), 4), "authority": self.authority.value,
            "control_state": self.driver.controller.state.value,
            "autopilot": self.autopilot_kind.value if self.autopilot_kind is not None else None,
            "mode": st.mode.value if st is not None else None, "armed": st.armed if st is not None else None,
            "force_ned": [round(x, 4) for x in e[1]] if e is not None else None,
            "torque_ned": [round(x, 5) for x in e[2]] if e is not None else None,
            # the supervisor's aerodynamic force estimate (drag with the online wind) and that wind (aero.py)
            "aero_force_ned": [round(x, 4) for x in self.pipeline.supervisor.aero_force_ned],
            "wind_ned": [round(x, 3) for x in self.pipeline.supervisor.wind_ned],
            "inhibited": self._inhibited, "streams_hz": self.measured_hz,
            "reflexes": self.driver.controller.reflexes, "stats": self.stats.as_dict(),
            "link": self.counters.drops(),
        }

    async def _status_task(self) -> None:
        last_log = time.monotonic()
        period = STATUS_PERIOD_S if self.status_stream is not None else STATUS_LOG_PERIOD_S
        while not await self._sleep(period):
            if self.status_stream is not None:
                self._write_status(self.status())
            now = time.monotonic()
            if now - last_log >= STATUS_LOG_PERIOD_S:
                last_log = now
                s = self.status()
                log.info("t=%.1f %s/%s mode %s, imu %d, setpoints %d(+%d resent), streams %s, lag max %.1f ms",
                         s["t_s"], s["authority"], s["control_state"], s["mode"], self.stats.imu_samples,
                         self.stats.setpoints_sent, self.stats.setpoints_resent, self.measured_hz,
                         self.stats.loop_lag_max_ms)

    # ================================================================ run
    def request_stop(self) -> None:
        if self._stop is not None:
            self._stop.set()

    def request_stop_threadsafe(self) -> None:
        loop = self._loop
        if loop is not None:
            loop.call_soon_threadsafe(self.request_stop)

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._stop = asyncio.Event()
        self._done = asyncio.Event()
        log.info("companion daemon: link %s, mode %s, reaction %s, vehicle %s", self.url, self.cl.mode.value,
                 self.params.reaction.value, self.vs.vehicle_id)
        try:
            with stop_on_signals(loop, self.request_stop):
                await self._run_tasks()
        finally:
            for t in list(self._tasks):
                t.cancel()
            if self.link is not None:
                self.link.close()
            if self.journal is not None:
                self.journal.close()
            if self._ts_store is not None:
                self._ts_store.close()
        log.info("companion daemon stopped: %s", self.stats.as_dict())
        return 0

    async def _run_tasks(self) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._link_task(), name="link")
            tg.create_task(self._heartbeat_task(), name="heartbeat")
            tg.create_task(self._setpoint_task(), name="setpoints")
            tg.create_task(self._watchdog_task(), name="watchdog")
            tg.create_task(self._loop_lag_task(), name="loop-lag")
            tg.create_task(self._status_task(), name="status")
            for coro, name in service_tasks(self, self._done):  # bus, systemd notify
                tg.create_task(coro, name=name)
            await self._stop.wait()
            try:
                await self._shutdown()
            finally:
                self._done.set()

    async def _shutdown(self) -> None:
        """Control handed back (bounded wait), then the tasks end."""
        if self.authority in (Authority.COMPANION, Authority.REQUESTING) and self.target is not None:
            self.authority = Authority.COMPANION
            self._release("shutdown")
            if self._mode_task is not None:
                with contextlib.suppress(TimeoutError, asyncio.CancelledError):
                    async with asyncio.timeout(RELEASE_ON_EXIT_TIMEOUT_S):
                        await asyncio.shield(self._mode_task)
        if self.status_stream is not None:
            self._write_status(self.status())


def settle_gc() -> None:
    """After start-up: collect once, then move every object alive now (modules, configuration, the daemon)
    out of the collector's reach (``gc.freeze``), so that a full collection in flight scans only what the
    flight allocates, not the start-up's hundreds of thousands of objects (a pause of tens of ms)."""
    gc.collect()
    gc.freeze()


def run_daemon(cfg: ServiceConfig, *, status_stream: TextIO | None = None) -> int:
    daemon = Daemon(cfg, status_stream=status_stream)
    settle_gc()
    return asyncio.run(daemon.run())

