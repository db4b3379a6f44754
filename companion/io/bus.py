"""The Zenoh bus: one session per daemon, the key space of docs/ZENOH.md.

Threads and who owns what:

- the asyncio loop (the daemon) only *offers*: :meth:`Bus.offer_event` hands the journaled
  record to a bounded in-memory outbox (about a microsecond, no lock shared with the thread), and
  :meth:`Bus.offer_wrench` puts the estimate into a keep-latest slot, decimated to ``wrench_hz``
  on the vehicle's clock (exact rates, no timer);
- one publisher thread (``zenoh-bus``) does every ``put``: events on reliable publishers with
  ``CongestionControl.BLOCK`` (a put may wait for the network, so never in the loop), the wrench
  best-effort with ``CongestionControl.DROP`` and ``express``;
- Zenoh's own threads run the queryable callbacks; anything that reads the daemon's state is
  bridged into the loop with ``loop.call_soon_threadsafe``, and the reply is sent from a small
  executor, again off the loop.

Event delivery: records go out strictly in ``seq`` order, one message per event, and only while
some subscriber matches the event publishers (Zenoh's matching status). With nobody listening
(Zenoh down, the router or the ground station not there yet) the cursor stays where it is; when a
subscriber appears the missed records are published from the outbox or, if it overflowed, from
the journal on disk: none lost, none twice. A subscriber that was away can also ask
``companion/<vehicle>/events?after=SEQ`` for the journal's records since ``SEQ``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import logging
import math
import queue
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import zenoh

from companion.config.service import WrenchEncoding, ZenohSettings
from companion.core.supervision.events import EventType
from companion.io.journal import read_journal

log = logging.getLogger(__name__)

PAYLOAD_VERSION = 1  # "v" of every payload the bus sends that is not an event record
COMPACT_WRENCH = struct.Struct("<Bd6f")  # version, t_s, force_ned (N), torque_ned (N m)
COMPACT_WRENCH_VERSION = 1
JSON = zenoh.Encoding.APPLICATION_JSON
COMPACT_ENCODING = zenoh.Encoding("zenoh/bytes;companion.wrench.v1")
OPEN_BACKOFF_INITIAL_S = 0.5  # zenoh.open failing (a bad endpoint, a port taken): retried, capped
OPEN_BACKOFF_MAX_S = 10.0
CONNECT_RETRY_INITIAL_MS = 250  # Zenoh retries absent connect endpoints in the background: quick at first
CONNECT_RETRY_MAX_MS = 2000
PUBLISHER_IDLE_S = 0.25  # the publisher thread re-checks the matching status at least this often
FLUSH_ON_CLOSE_S = 1.0  # at shutdown, pending events get this long to leave (they stay in the journal)
COMMAND_TIMEOUT_S = 2.0  # a command the loop does not answer in time is answered with an error


@dataclass(frozen=True, slots=True)
class Keys:
    """The key space of one vehicle (docs/ZENOH.md)."""

    vehicle: str

    @property
    def root(self) -> str:
        return f"companion/{self.vehicle}"

    def event(self, etype: str) -> str:
        return f"{self.root}/event/{etype}"

    @property
    def events(self) -> str:
        return f"{self.root}/events"  # queryable: the journal since a seq

    @property
    def wrench(self) -> str:
        return f"{self.root}/wrench"

    @property
    def status(self) -> str:
        return f"{self.root}/status"

    @property
    def contacts(self) -> str:
        return f"{self.root}/contacts"

    @property
    def alive(self) -> str:
        return f"{self.root}/alive"  # liveliness token

    def cmd(self, name: str) -> str:
        return f"{self.root}/cmd/{name}"


COMMANDS = ("mode", "reference")


def session_config(zs: ZenohSettings) -> zenoh.Config:
    """The session's configuration: ``zs.config_file`` (if any) for what the project does not set
    itself (access control, TLS, authentication), then mode, explicit endpoints and multicast
    scouting off, always."""
    c = zenoh.Config.from_file(str(zs.config_file)) if zs.config_file is not None else zenoh.Config()
    c.insert_json5("mode", json.dumps(zs.mode.value))
    c.insert_json5("listen/endpoints", json.dumps(list(zs.listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(zs.connect)))
    # never discover peers by multicast, whatever a config file says (docs/ZENOH.md, network rules)
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/retry", json.dumps({"period_init_ms": CONNECT_RETRY_INITIAL_MS,
                                                "period_max_ms": CONNECT_RETRY_MAX_MS,
                                                "period_increase_factor": 2}))
    return c


def _dumps(d: Any) -> bytes:
    # the journal's own serialisation: the published bytes of an event equal its journal line
    return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()


def _clean(d: Any) -> Any:
    """Non-finite floats as null (JSON has none), recursively: status and contacts are built from live state."""
    if isinstance(d, float):
        return d if math.isfinite(d) else None
    if isinstance(d, dict):
        return {k: _clean(v) for k, v in d.items()}
    if isinstance(d, list | tuple):
        return [_clean(v) for v in d]
    return d


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def encode_wrench(t_s: float, force_ned: tuple[float, float, float], torque_ned: tuple[float, float, float],
                  encoding: WrenchEncoding) -> bytes:
    if encoding is WrenchEncoding.COMPACT:
        return COMPACT_WRENCH.pack(COMPACT_WRENCH_VERSION, t_s, *force_ned, *torque_ned)
    return _dumps({"v": PAYLOAD_VERSION, "t_s": round(t_s, 6),
                   "force_ned": [_finite(round(x, 4)) for x in force_ned],
                   "torque_ned": [_finite(round(x, 5)) for x in torque_ned]})


def decode_wrench(payload: bytes) -> dict[str, Any]:
    """Either encoding back to the JSON form (a compact payload is exactly 33 bytes, a JSON one starts with '{')."""
    if payload[:1] == b"{":
        d: dict[str, Any] = json.loads(payload)
        return d
    if len(payload) != COMPACT_WRENCH.size:
        raise ValueError(f"wrench payload of {len(payload)} bytes is neither JSON nor compact")
    v, t, fx, fy, fz, mx, my, mz = COMPACT_WRENCH.unpack(payload)
    if v != COMPACT_WRENCH_VERSION:
        raise ValueError(f"unsupported compact wrench version {v}")
    return {"v": v, "t_s": t, "force_ned": [fx, fy, fz], "torque_ned": [mx, my, mz]}


def _matching(st: Any) -> bool:
    # Publisher.matching_status and the listener give a MatchingStatus; its stub says bool
    return bool(getattr(st, "matching", st))


def versions() -> dict[str, str]:
    out = {}
    for name, dist in (("companion", "companion-touch"), ("zenoh", "eclipse-zenoh")):
        try:
            out[name] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[name] = "unknown"
    return out


@dataclass(slots=True)
class BusStats:
    events_offered: int = 0
    events_published: int = 0
    events_from_journal: int = 0  # published after the outbox overflowed: re-read from disk
    events_spilled: int = 0  # not kept in memory (outbox full); still in the journal
    events_lost: int = 0  # neither in memory nor in a journal (no journal configured): counted, never silent
    wrench_published: int = 0
    wrench_replaced: int = 0  # keep-latest: a wrench overwritten before the thread sent it
    queries: int = 0
    commands: int = 0
    put_errors: int = 0
    session_opens: int = 0
    open_failures: int = 0

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__slots__}


class Outbox:
    """Events from the loop to the publisher thread: bounded, in ``seq`` order.

    Policy: an event is never dropped. The outbox holds at most ``capacity`` records in memory;
    beyond that a record is not kept (``spilled``) because it is already in the journal, from which
    the publisher thread re-reads it by ``seq`` when its turn comes. Without a journal a spilled
    record is lost and counted (``events_lost``).

    The loop side shares no Python lock with the publisher thread: records and wake-ups go through a
    ``queue.SimpleQueue`` (C, ``put`` never blocks), the wrench is one attribute (an atomic store).
    A lock shared with a thread that the OS can preempt while holding it would stall the loop.
    """

    def __init__(self, capacity: int, journal_path: Path | None, start_seq: int, stats: BusStats) -> None:
        self.capacity = capacity
        self.journal_path = journal_path
        self.cursor = start_seq  # the last seq published (or given up on without a journal); publisher thread
        self.last_offered = start_seq  # loop side
        self.stats = stats
        self._in: queue.SimpleQueue[dict[str, Any] | None] = queue.SimpleQueue()  # None: a wake-up
        self._held = 0  # records in memory: incremented by the loop ...
        self._released = 0  # ... and by the publisher thread when it lets one go (each int has one writer)
        self._q: deque[dict[str, Any]] = deque()  # publisher thread only
        self._backlog: deque[dict[str, Any]] = deque()  # re-read from the journal, publisher thread only
        self._local_seq = start_seq
        self.wrench: tuple[float, Any, Any] | None = None  # keep-latest slot: (t_s, force_ned, torque_ned)

    # ---------------------------------------------------------------- loop side
    def offer(self, rec: dict[str, Any]) -> None:
        """O(1), no lock shared with the publisher thread, never waits for Zenoh."""
        if "seq" not in rec:  # no journal: the bus numbers the events itself
            self._local_seq += 1
            rec = {**rec, "seq": self._local_seq}
        self.stats.events_offered += 1
        if self._held - self._released >= self.capacity:
            self.stats.events_spilled += 1
        else:
            self._held += 1
            self._in.put(rec)
        # after the put: a publisher that sees the new seq finds the record in memory, not only on disk
        self.last_offered = int(rec["seq"])
        self._in.put(None)

    def offer_wrench(self, w: tuple[float, Any, Any]) -> None:
        if self.wrench is not None:
            self.stats.wrench_replaced += 1
        self.wrench = w
        self._in.put(None)

    def wake(self) -> None:
        """Any thread: the publisher thread looks again (a subscriber appeared, stopping)."""
        self._in.put(None)

    @property
    def pending(self) -> int:
        return self.last_offered - self.cursor

    # ---------------------------------------------------------------- publisher side
    def wait(self, timeout_s: float) -> None:
        """Until something was offered or ``timeout_s``; what arrived is moved to the private deque."""
        try:
            item = self._in.get(timeout=timeout_s)
        except queue.Empty:
            return
        while True:
            if item is not None:
                self._q.append(item)
            try:
                item = self._in.get_nowait()
            except queue.Empty:
                return

    def take_wrench(self) -> tuple[float, Any, Any] | None:
        w, self.wrench = self.wrench, None
        return w

    def _pop(self) -> None:
        self._q.popleft()
        self._released += 1

    def peek(self) -> dict[str, Any] | None:
        """The record with seq ``cursor + 1``, from memory or the journal."""
        self.wait(0.0)
        want = self.cursor + 1
        while self._q and int(self._q[0]["seq"]) < want:
            self._pop()
        if self._q and int(self._q[0]["seq"]) == want:
            return self._q[0]
        if want > self.last_offered:
            return None
        upto = int(self._q[0]["seq"]) if self._q else self.last_offered + 1
        while self._backlog and int(self._backlog[0]["seq"]) < want:
            self._backlog.popleft()
        if not self._backlog and self.journal_path is not None:
            # the journal is append-only and flushed before the offer: the records are there
            self._backlog.extend(r for r in read_journal(self.journal_path)
                                 if isinstance(r.get("seq"), int) and want <= r["seq"] < upto)
        if self._backlog and int(self._backlog[0]["seq"]) == want:
            rec = self._backlog[0]
            rec["_from_journal"] = True
            return rec
        # not in memory and not on disk: give up on it, say so, go on with the next one
        nxt = int(self._backlog[0]["seq"]) if self._backlog else upto
        self.stats.events_lost += nxt - want
        self.cursor = nxt - 1
        log.warning("events %d..%d are in neither the outbox nor a journal: not published", want, nxt - 1)
        return self.peek()

    def done(self, rec: dict[str, Any]) -> None:
        self.cursor = int(rec["seq"])
        if rec.pop("_from_journal", False):
            self.stats.events_from_journal += 1
        elif self._q and self._q[0] is rec:
            self._pop()
        self.stats.events_published += 1


class Bus:
    """The daemon's Zenoh side. Create in the loop's thread, ``await run(done)`` in a task.

    ``status_fn``, ``contacts_fn`` and ``command_fn`` run in the loop (the daemon's state is the
    loop's).
    """

    def __init__(self, zs: ZenohSettings, vehicle_id: str, *, journal_path: Path | None, start_seq: int,
                 status_fn: Callable[[], dict[str, Any]], contacts_fn: Callable[[], dict[str, Any]],
                 command_fn: Callable[[str, dict[str, Any]], dict[str, Any]] | None = None) -> None:
        self.zs = zs
        self.keys = Keys(vehicle_id)
        self.stats = BusStats()
        self.outbox = Outbox(zs.event_queue, journal_path, start_seq, self.stats)
        self.journal_path = journal_path
        self._status_fn = status_fn
        self._contacts_fn = contacts_fn
        self._wrench_period_s = 1.0 / zs.wrench_hz if zs.wrench_hz > 0 else math.inf
        self._wrench_next_t = -math.inf
        self._command_fn = command_fn
        self._loop: asyncio.AbstractEventLoop | None = None
        self.session: zenoh.Session | None = None
        self._decl: list[Any] = []  # queryables, token, listeners: kept alive by reference
        self._event_pubs: dict[str, zenoh.Publisher] = {}
        self._matched: set[str] = set()  # event types with a matching subscriber
        self._wrench_pub: zenoh.Publisher | None = None
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._replies = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="zenoh-reply")
        self.up = False

    # ------------------------------------------------------------------ loop side
    def offer_event(self, rec: dict[str, Any]) -> None:
        self.outbox.offer(rec)

    def offer_wrench(self, t_s: float, force_ned: Any, torque_ned: Any) -> None:
        """Loop side, every estimate: kept one in ``1/wrench_hz`` of vehicle time (anchored, so
        250 Hz from a 250 Hz IMU is every sample); encoded and put by the publisher thread."""
        if t_s + 1e-6 < self._wrench_next_t:
            return
        nxt = self._wrench_next_t + self._wrench_period_s
        self._wrench_next_t = nxt if nxt > t_s else t_s + self._wrench_period_s  # a gap or a reboot: re-anchor
        if self.session is not None:
            self.outbox.offer_wrench((t_s, force_ned, torque_ned))

    def health(self) -> dict[str, Any]:
        return {"up": self.up, "subscribed": self._matching(), "pending_events": self.outbox.pending,
                "cursor_seq": self.outbox.cursor, **self.stats.as_dict()}

    async def run(self, done: asyncio.Event) -> None:
        """Open the session (retried off the loop), serve until ``done``, then flush and close."""
        self._loop = asyncio.get_running_loop()
        backoff = OPEN_BACKOFF_INITIAL_S
        try:
            while self.session is None and not done.is_set():
                try:
                    await asyncio.to_thread(self._open)
                except Exception as e:  # a bad endpoint or a port in use: the daemon flies on without Zenoh
                    self.stats.open_failures += 1
                    log.warning("zenoh session failed to open (%s); retrying in %.1f s", e, backoff)
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(backoff):
                            await done.wait()
                    backoff = min(OPEN_BACKOFF_MAX_S, backoff * 2)
            await done.wait()
        finally:
            await asyncio.to_thread(self._close)

    # ------------------------------------------------------------------ session
    def _open(self) -> None:
        s = zenoh.open(session_config(self.zs))
        try:
            k = self.keys
            for et in EventType:
                self._event_pub(s, et.value)
            self._wrench_pub = s.declare_publisher(k.wrench, encoding=JSON if self.zs.wrench_encoding is
                                                   WrenchEncoding.JSON else COMPACT_ENCODING,
                                                   reliability=zenoh.Reliability.BEST_EFFORT,
                                                   congestion_control=zenoh.CongestionControl.DROP, express=True)
            self._decl.append(s.declare_queryable(k.status, lambda q: self._on_loop_query(q, k.status, "status")))
            self._decl.append(s.declare_queryable(k.contacts,
                                                  lambda q: self._on_loop_query(q, k.contacts, "contacts")))
            self._decl.append(s.declare_queryable(k.events, self._on_events_query))
            if self._command_fn is not None and self.zs.commands:
                for name in COMMANDS:
                    key = k.cmd(name)
                    self._decl.append(s.declare_queryable(key, lambda q, n=name, kk=key: self._on_command(q, kk, n)))
            self._decl.append(s.liveliness().declare_token(k.alive))
        except Exception:
            s.close()
            raise
        self.session = s
        self.stats.session_opens += 1
        self.up = True
        self._thread = threading.Thread(target=self._publisher, name="zenoh-bus", daemon=True)
        self._thread.start()
        log.info("zenoh session %s (%s): listen %s, connect %s, key space %s/**", s.zid(), self.zs.mode.value,
                 list(self.zs.listen), list(self.zs.connect), k.root)

    def _event_pub(self, s: zenoh.Session, etype: str) -> zenoh.Publisher:
        pub = self._event_pubs.get(etype)
        if pub is None:
            pub = s.declare_publisher(self.keys.event(etype), encoding=JSON, reliability=zenoh.Reliability.RELIABLE,
                                      congestion_control=zenoh.CongestionControl.BLOCK)
            # the listener keeps a set of matched types; the publisher thread reads it without calling
            # into Zenoh while it holds the outbox lock (a listener callback takes that lock to wake it)
            self._decl.append(pub.declare_matching_listener(lambda st, et=etype: self._on_match(et, _matching(st))))
            self._event_pubs[etype] = pub
            self._on_match(etype, _matching(pub.matching_status))
        return pub

    def _on_match(self, etype: str, matching: bool) -> None:
        if matching:
            self._matched.add(etype)
        else:
            self._matched.discard(etype)
        self._wake()

    def _wake(self) -> None:
        self.outbox.wake()

    def _matching(self) -> bool:
        # Zenoh's routing tables are shared by the session's publishers: once one event publisher
        # matches a subscriber (companion/<vehicle>/event/**), a put on any event key is routed to it
        return bool(self._matched)

    def _close(self) -> None:
        deadline = time.monotonic() + FLUSH_ON_CLOSE_S
        while self.session is not None and self.outbox.pending > 0 and self._matching() \
                and time.monotonic() < deadline:
            time.sleep(0.01)
        self._stopping = True
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._replies.shutdown(wait=True, cancel_futures=True)
        s, self.session = self.session, None
        self.up = False
        self._decl.clear()
        self._event_pubs.clear()
        self._matched.clear()
        if s is not None:
            s.close()
            log.info("zenoh session closed: %s", self.stats.as_dict())

    # ------------------------------------------------------------------ publisher thread
    def _publisher(self) -> None:
        ob = self.outbox
        while True:
            if ob.wrench is None and not (ob.pending > 0 and self._matching()):
                ob.wait(PUBLISHER_IDLE_S)
            if self._stopping:
                return
            wrench = ob.take_wrench()
            if wrench is not None and self._wrench_pub is not None:
                try:
                    self._wrench_pub.put(encode_wrench(wrench[0], wrench[1], wrench[2], self.zs.wrench_encoding))
                    self.stats.wrench_published += 1
                except zenoh.ZError:
                    self.stats.put_errors += 1
            # events in seq order while somebody listens; the cursor moves only past what was put
            while not self._stopping and self._matching():
                rec = ob.peek()
                if rec is None:
                    break
                etype = str(rec.get("type", "unknown"))
                try:
                    assert self.session is not None
                    pub = self._event_pub(self.session, etype)
                    pub.put(_dumps({k: v for k, v in rec.items() if k != "_from_journal"}))
                except (zenoh.ZError, ValueError) as e:
                    self.stats.put_errors += 1
                    log.warning("event seq %s not published (%s): retried", rec.get("seq"), e)
                    time.sleep(PUBLISHER_IDLE_S)
                    break
                ob.done(rec)
                if ob.wrench is not None:
                    break  # the wrench stream is not starved by a backlog of events

    # ------------------------------------------------------------------ queries (Zenoh threads)
    def _reply(self, query: zenoh.Query, key: str, payload: bytes | None, error: str | None = None) -> None:
        try:
            if error is not None:
                query.reply_err(_dumps({"v": PAYLOAD_VERSION, "ok": False, "error": error}), encoding=JSON)
            else:
                assert payload is not None
                query.reply(key, payload, encoding=JSON)
        except zenoh.ZError as e:
            log.debug("reply on %s failed: %s", key, e)
        finally:
            query.drop()  # the final reply: the querier does not wait for its timeout

    def _submit_reply(self, query: zenoh.Query, key: str, payload: bytes | None, error: str | None = None) -> None:
        try:
            self._replies.submit(self._reply, query, key, payload, error)
        except RuntimeError:  # closing: no more replies
            query.drop()

    def _on_loop_query(self, query: zenoh.Query, key: str, what: str) -> None:
        self.stats.queries += 1
        loop = self._loop
        fn = self._status_fn if what == "status" else self._contacts_fn

        def on_loop() -> None:
            try:
                d = fn()
                if what == "status":
                    d = {**d, "versions": versions(), "zenoh": self.health()}
                self._submit_reply(query, key, _dumps(_clean(d)))
            except Exception as e:  # a reply, never a crash in the loop
                log.exception("%s query failed", what)
                self._submit_reply(query, key, None, f"{type(e).__name__}: {e}")

        try:
            assert loop is not None
            loop.call_soon_threadsafe(on_loop)
        except (RuntimeError, AssertionError):  # the loop is gone: the daemon is stopping
            self._submit_reply(query, key, None, "the daemon is stopping")

    def _on_events_query(self, query: zenoh.Query) -> None:
        self.stats.queries += 1
        try:
            after = int(query.parameters.get("after", "0") or 0)
        except ValueError:
            self._submit_reply(query, self.keys.events, None, "after: an integer seq")
            return
        path = self.journal_path

        def read() -> None:
            if path is None:
                self._reply(query, self.keys.events, None, "this daemon keeps no journal")
                return
            recs = [r for r in read_journal(path) if isinstance(r.get("seq"), int) and r["seq"] > after]
            self._reply(query, self.keys.events, _dumps({"v": PAYLOAD_VERSION, "events": recs}))

        try:
            self._replies.submit(read)
        except RuntimeError:
            query.drop()

    def _on_command(self, query: zenoh.Query, key: str, name: str) -> None:
        self.stats.commands += 1
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b"{}"
            args = json.loads(raw or b"{}")
            if not isinstance(args, dict):
                raise ValueError("the payload must be a JSON object")
        except ValueError as e:
            self._submit_reply(query, key, None, f"bad payload: {e}")
            return
        loop = self._loop
        fn = self._command_fn
        assert fn is not None

        def on_loop() -> None:
            try:
                res = fn(name, args)
            except Exception as e:
                log.exception("command %s failed", name)
                res = {"ok": False, "error": f"{type(e).__name__}: {e}"}
            self._submit_reply(query, key, _dumps({"v": PAYLOAD_VERSION, "command": name, **res}))

        try:
            assert loop is not None
            loop.call_soon_threadsafe(on_loop)
        except (RuntimeError, AssertionError):
            self._submit_reply(query, key, None, "the daemon is stopping")
