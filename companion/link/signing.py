"""MAVLink 2 message signing: the key file, the signing clock and its persisted high-water mark."""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import string
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

# signing timestamps count 10 us units since 2015-01-01 00:00:00 UTC (MAVLink 2 signing spec)
_SIGNING_EPOCH_UNIX_S = 1420070400
TICKS_PER_S = 100_000
MAX_TIMESTAMP = (1 << 48) - 1  # the field is 48 bits wide
MAX_RX_STREAMS = 1024  # inbound streams persisted at most (each one needs the key to create)

RxStreamKey = tuple[int, int, int]  # (link id, system id, component id), as pymavlink keys its streams


def load_signing_key(path: Path) -> bytes:
    """The 32-byte secret key from a key file.

    Accepted: 32 raw bytes; 64 hex digits; otherwise the file's text (stripped) is a
    passphrase and the key is its SHA-256, as MAVProxy's ``signing setup PASSPHRASE``.
    """
    raw = path.read_bytes()
    if len(raw) == 32:
        return raw
    text = raw.decode("utf-8", errors="strict").strip()
    if len(text) == 64 and all(c in string.hexdigits for c in text):
        return bytes.fromhex(text)
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    return hashlib.sha256(text.encode("utf-8")).digest()


def signing_timestamp_at(t_unix_s: float) -> int:
    """The signing timestamp of a Unix time (0 before the signing epoch)."""
    return max(0, int((t_unix_s - _SIGNING_EPOCH_UNIX_S) * TICKS_PER_S))


def signing_timestamp_now() -> int:
    """Current signing timestamp (wall clock: a peer accepts a new stream only near its own time)."""
    return signing_timestamp_at(time.time())


def sign_outgoing(mav: Any, key: bytes, timestamp: int | None = None, link_id: int = 0) -> None:
    """Sign every frame the pymavlink ``MAVLink`` object ``mav`` packs from now on with ``key``, on ``link_id``,
    its timestamps starting at ``timestamp`` (default: the wall clock's, :func:`signing_timestamp_now`)."""
    s = mav.signing
    s.secret_key = key
    s.sign_outgoing = True
    s.link_id = link_id
    s.timestamp = signing_timestamp_now() if timestamp is None else timestamp


class SigningTimestampStore:
    """The outgoing signing timestamp, persisted so that it never goes backwards across restarts.

    A peer rejects a signed stream whose timestamp is not newer than the last one it saw from
    us, and a companion computer without a battery-backed clock may boot with its wall clock
    hours in the past. So the timestamp starts at ``max(stored + 1, wall clock)`` and only
    ever grows.

    It also keeps the last signing timestamp accepted on each inbound stream (``rx_streams``,
    the dict the codec's parsers share): persisted with the outgoing mark, so a frame captured
    before a restart and replayed after it is as old as it was, and refused. The saved values are
    those of the last save (exact after ``close()``; after a crash, up to ``save_period_s`` behind).

    The file holds one decimal integer (the outgoing mark), then one line
    ``rx LINK SYSID COMPID TIMESTAMP`` per inbound stream. It is written ahead of use: each save stores the
    current timestamp plus ``reserve_s`` worth of ticks, and a new save is due well before
    that reserve runs out (every ``save_period_s`` wall seconds), so a power cut between two
    saves still leaves a value above every timestamp already sent. Saves go through a writer
    thread (temp file, fsync, ``os.replace``: the file is always a complete old or new value),
    so the event loop never waits for the disk. ``close()`` writes the exact final value itself.
    """

    def __init__(self, path: Path, *, save_period_s: float = 10.0, reserve_s: float = 60.0,
                 wall_clock_s: Callable[[], float] = time.time,
                 monotonic_s: Callable[[], float] = time.monotonic) -> None:
        if not 0 < save_period_s < reserve_s:
            raise ValueError(f"need 0 < save_period_s < reserve_s, got {save_period_s} and {reserve_s}")
        self.path = path
        self.save_period_s = save_period_s
        self.reserve_ticks = int(reserve_s * TICKS_PER_S)
        self._wall_clock_s = wall_clock_s
        self._monotonic_s = monotonic_s
        self.rx_streams: dict[RxStreamKey, int] = {}  # filled by _load, then updated in place by the parsers
        self.stored = self._load()  # what the file said at start (0: no file)
        self.latest = self.stored  # highest timestamp handed out (or the stored mark before any)
        self.saved = self.stored  # the value last written
        self.saves = 0
        self.save_errors = 0
        self._last_save_mono_s = -float("inf")
        self._requested = self.stored
        self._pending: tuple[int, dict[RxStreamKey, int]] | None = None
        self._cond = threading.Condition()
        self._stop = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="signing-timestamp-writer", daemon=True)
        self._thread.start()

    def _load(self) -> int:
        try:
            lines = self.path.read_text(encoding="ascii").strip().splitlines() or [""]
        except FileNotFoundError:
            log.info("signing timestamp file %s does not exist yet: starting from the wall clock", self.path)
            return 0
        text = lines[0].strip()
        self._load_rx(lines[1:])
        try:
            value = int(text)
        except ValueError:
            # writes are atomic, so this is not a torn write: someone edited the file; do not refuse to fly
            log.warning("signing timestamp file %s does not hold an integer (%r): starting from the wall clock",
                        self.path, text[:40])
            return 0
        if not 0 <= value <= MAX_TIMESTAMP:
            log.warning("signing timestamp file %s holds %d, outside 0..2^48-1: ignored", self.path, value)
            return 0
        return value

    def _load_rx(self, lines: list[str]) -> None:
        bad = 0
        for line in lines:
            f = line.split()
            try:
                if len(f) != 5 or f[0] != "rx":
                    raise ValueError(line)
                link, sysid, compid, ts = (int(x) for x in f[1:])
                if not (0 <= link <= 255 and 0 <= sysid <= 255 and 0 <= compid <= 255 and 0 <= ts <= MAX_TIMESTAMP):
                    raise ValueError(line)
            except ValueError:
                bad += 1
                continue
            if len(self.rx_streams) < MAX_RX_STREAMS:
                self.rx_streams[(link, sysid, compid)] = ts
        if bad:
            log.warning("signing timestamp file %s: %d inbound stream lines not understood, ignored", self.path, bad)

    def wall_timestamp(self) -> int:
        return signing_timestamp_at(self._wall_clock_s())

    def start(self) -> int:
        """The first outgoing timestamp: ``max(stored + 1, wall clock)``; also saves the new mark."""
        self.latest = max(self.stored + 1, self.latest, self.wall_timestamp())
        self._request_save(force=True)
        return self.latest

    def advance(self, current: int) -> int:
        """The outgoing timestamp to use from now: never below ``current``, the wall clock or any
        value handed out before. Schedules a save when one is due (never blocks)."""
        self.latest = min(MAX_TIMESTAMP, max(current, self.latest, self.stored + 1, self.wall_timestamp()))
        self._request_save(force=False)
        return self.latest

    def _request_save(self, force: bool) -> None:
        now = self._monotonic_s()
        # due by time, or because the timestamp is eating into the reserve faster than the wall clock
        near = self.latest > self._requested - self.reserve_ticks // 2
        if not (force or near or now - self._last_save_mono_s >= self.save_period_s):
            return
        self._last_save_mono_s = now
        self._requested = min(MAX_TIMESTAMP, self.latest + self.reserve_ticks)
        rx = dict(self.rx_streams)  # a snapshot here: the parsers update the dict on this thread
        with self._cond:
            self._pending = (self._requested, rx)
            self._cond.notify()

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait (blocking, for tests and shutdown) until pending saves are written; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._pending is not None:
                left = deadline - time.monotonic()
                if left <= 0 or not self._thread.is_alive():
                    return False
                self._cond.wait(left)
        return True

    def close(self) -> None:
        """Stop the writer and save the exact mark (latest + 1: nothing after it was sent); safe to call
        more than once."""
        if self._closed:
            return
        self._closed = True
        with self._cond:
            self._stop = True
            self._pending = None
            self._cond.notify()
        self._thread.join(timeout=5.0)
        if self.latest > 0:
            self._write(min(MAX_TIMESTAMP, self.latest + 1), dict(self.rx_streams))

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._stop:
                    self._cond.wait()
                if self._pending is None:
                    return
                value = self._pending
            self._write(*value)
            with self._cond:
                if self._pending == value:
                    self._pending = None
                self._cond.notify_all()

    def _write(self, value: int, rx: dict[RxStreamKey, int]) -> None:
        directory = self.path.parent
        try:
            directory.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=directory)
            try:
                with os.fdopen(fd, "w", encoding="ascii") as f:
                    f.write(f"{value}\n")
                    for (link, sysid, compid), ts in list(rx.items())[:MAX_RX_STREAMS]:
                        f.write(f"rx {link} {sysid} {compid} {ts}\n")
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, self.path)
            except BaseException:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
                raise
        except OSError as e:
            self.save_errors += 1
            if self.save_errors == 1:
                log.warning("cannot save the signing timestamp to %s: %s", self.path, e)
            return
        self.saved = value
        self.saves += 1

