"""Framing: pack outgoing messages (sequence numbers, signing) and parse incoming bytes
with pymavlink's parser in robust mode, counting everything that is dropped and why.
"""

from __future__ import annotations

import hashlib
import logging
import types
from dataclasses import dataclass, fields
from typing import ClassVar

from companion.link._mav import MAVLink, Message, mav
from companion.link.signing import SigningTimestampStore, sign_outgoing, signing_timestamp_now

log = logging.getLogger(__name__)

MAX_DATAGRAM_BYTES = 1400  # frames are bundled into UDP datagrams up to this size, as PX4 does


@dataclass(slots=True)
class LinkCounters:
    """Traffic and drop counters (docs/MAVLINK_SIM.md, "Counters")."""

    rx_bytes: int = 0
    rx_datagrams: int = 0  # datagrams (UDP) or reads (TCP) accepted for parsing
    rx_frames: int = 0  # valid frames decoded
    rx_bad_crc: int = 0  # frames failing the checksum
    rx_junk: int = 0  # runs of bytes with no frame start ("bad prefix")
    rx_truncated: int = 0  # a datagram ended inside a frame
    rx_malformed: int = 0  # bad length, bad flags, undecodable payload
    rx_unknown_id: int = 0  # message ids the dialect does not know
    rx_bad_signature: int = 0  # signed frames whose signature or timestamp is wrong
    rx_unsigned: int = 0  # unsigned frames while signing is required
    rx_flood: int = 0  # datagrams dropped by the per-peer rate limit
    rx_overflow: int = 0  # datagrams dropped because the receive queue was full
    rx_rejected_setpoints: int = 0  # setpoints with non-finite / out-of-range fields
    rx_not_for_us: int = 0  # addressed to another system or component
    rx_own_echo: int = 0  # our own frames coming back (sysid 1, compid 1)
    rx_handler_errors: int = 0  # valid frames whose handling raised (logged; the link keeps running)
    tx_frames: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0  # frames not sent: TCP client not reading (back-pressure)
    tx_errors: int = 0  # socket errors on send (e.g. ICMP port unreachable)

    # short names used in STATUSTEXT and log lines
    DROP_KEYS: ClassVar[dict[str, str]] = {
        "rx_bad_crc": "crc", "rx_junk": "junk", "rx_truncated": "trunc", "rx_malformed": "bad",
        "rx_unknown_id": "unk", "rx_bad_signature": "sig", "rx_unsigned": "unsig", "rx_flood": "flood",
        "rx_overflow": "ovf", "rx_rejected_setpoints": "sp", "rx_handler_errors": "err",
    }

    def drops(self) -> dict[str, int]:
        return {short: getattr(self, name) for name, short in self.DROP_KEYS.items()}

    def total_drops(self) -> int:
        return sum(getattr(self, name) for name in self.DROP_KEYS)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class MavCodec:
    """One packer for everything we send; one parser per peer for what we receive.

    With a ``signing_key`` everything sent is signed and unsigned input is refused. The outgoing
    signing timestamp follows the wall clock and never goes backwards; with ``signing_timestamps``
    (a :class:`SigningTimestampStore`, owned and closed by the caller) it also never goes
    backwards across restarts, whatever the wall clock says at boot.
    """

    def __init__(self, sysid: int, compid: int, counters: LinkCounters, signing_key: bytes | None = None,
                 signing_timestamps: SigningTimestampStore | None = None) -> None:
        if signing_timestamps is not None and signing_key is None:
            raise ValueError("a signing timestamp store needs a signing key")
        self.sysid = sysid
        self.compid = compid
        self.counters = counters
        self.signing_key = signing_key
        self.signing_timestamps = signing_timestamps
        self._tx = MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if signing_key is not None:
            sign_outgoing(self._tx, signing_key, signing_timestamps.start() if signing_timestamps is not None else None)
        self._frames: list[bytes] = []
        self._stamps: list[int] = []
        # the last signing timestamp accepted per (link id, system, component), shared by every peer's
        # parser: a signed frame replayed from another address (a new UDP peer, a new TCP connection) is
        # as old as it was on the first; with a timestamp store, persisted (a replay after a restart too)
        self._rx_streams: dict[tuple[int, int, int], int] = (
            signing_timestamps.rx_streams if signing_timestamps is not None else {})

    # --------------------------------------------------------------------- tx
    @property
    def mav(self) -> MAVLink:
        """The packer; use its ``*_encode`` methods to build messages."""
        return self._tx

    def send(self, msg: Message, t_unix_us: int) -> None:
        """Pack ``msg`` into the pending batch (stamped ``t_unix_us`` for the tlog)."""
        buf = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) & 0xFF
        self._frames.append(buf)
        self._stamps.append(t_unix_us)

    def take(self) -> tuple[list[bytes], list[int]]:
        """The pending frames and their stamps; empties the batch."""
        frames, stamps = self._frames, self._stamps
        self._frames, self._stamps = [], []
        if self.signing_key is not None:
            # never behind the wall clock (peers reject streams far behind their own time); pymavlink
            # adds 1 per signed frame, so s.timestamp is already above every frame in this batch
            s = self._tx.signing
            if self.signing_timestamps is not None:
                s.timestamp = self.signing_timestamps.advance(s.timestamp)
            else:
                s.timestamp = max(s.timestamp, signing_timestamp_now())
        return frames, stamps

    # --------------------------------------------------------------------- rx
    def new_parser(self) -> MAVLink:
        p = MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        p.robust_parsing = True
        if self.signing_key is not None:
            s = p.signing
            s.secret_key = self.signing_key
            s.sign_outgoing = False
            s.timestamp = signing_timestamp_now()
            s.allow_unsigned_callback = _reject_unsigned
            s.stream_timestamps = self._rx_streams
            p.check_signature = types.MethodType(_check_signature, p)  # type: ignore[method-assign]
        return p

    def decode(self, parser: MAVLink, data: bytes, datagram: bool) -> list[Message]:
        """Valid messages in ``data``; everything else is counted and dropped.

        ``datagram``: a UDP datagram holds whole frames, so a partial frame left at its end
        is truncated (counted, discarded) instead of swallowing the next datagram's bytes; the
        bytes after its start marker are searched for frames first (the start was false).
        """
        c = self.counters
        c.rx_bytes += len(data)
        c.rx_datagrams += 1
        if self.signing_key is not None:
            parser.signing.timestamp = max(parser.signing.timestamp, signing_timestamp_now())
        truncated = 0
        budget = _Budget()
        try:
            msgs = _parse(parser, data, budget)
            while datagram and parser.buf_len() > 0 and budget.left > 0:
                # a frame start with too few bytes left in the datagram: false (or cut); look behind it
                truncated += 1
                budget.left -= 1
                parser.buf_index += 1
                parser.expected_length = mav.HEADER_LEN_V1 + 2
                msgs += _parse(parser, b"", budget)
        except Exception:  # robust mode should never raise; if it does, drop this input, keep serving
            log.exception("parser failed on %d bytes", len(data))
            c.rx_malformed += 1
            msgs = []
            datagram = True  # reset the parser state below
        out: list[Message] = []
        for m in msgs:
            mid = m.get_msgId()
            if mid == mav.MAVLINK_MSG_ID_BAD_DATA:
                self._count_bad(m)
            elif mid == mav.MAVLINK_MSG_ID_UNKNOWN:
                c.rx_unknown_id += 1
            else:
                c.rx_frames += 1
                out.append(m)
        if truncated:
            c.rx_truncated += 1
        if datagram and parser.buf_len() > 0:
            c.rx_truncated += 1
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mav.HEADER_LEN_V1 + 2
        return out

    def _count_bad(self, m: Message) -> None:
        c = self.counters
        reason = str(getattr(m, "reason", ""))
        if reason.startswith("Bad prefix"):
            c.rx_junk += 1
        elif reason.startswith("invalid MAVLink CRC"):
            c.rx_bad_crc += 1
        elif reason.startswith("Invalid signature"):
            data = getattr(m, "data", b"")
            signed = len(data) > 2 and data[0] == mav.PROTOCOL_MARKER_V2 and bool(data[2] & mav.MAVLINK_IFLAG_SIGNED)
            if signed:
                c.rx_bad_signature += 1
            else:
                c.rx_unsigned += 1
        else:
            c.rx_malformed += 1
        log.debug("rx dropped: %s", reason)


_BACKTRACK_REASONS = ("invalid MAVLink CRC", "invalid MAVLink message length", "invalid incompat_flags",
                      "Unable to unpack MAVLink header", "Unable to unpack MAVLink CRC")
# false frame starts searched behind, per received datagram / read: each costs a decode attempt (~5 us), so
# input made of start markers would otherwise cost ~30 times more than plain garbage; beyond the budget the
# rest of that input is parsed as pymavlink does (the span skipped)
MAX_BACKTRACKS = 32


class _Budget:
    __slots__ = ("left",)

    def __init__(self) -> None:
        self.left = MAX_BACKTRACKS


def _parse(parser: MAVLink, data: bytes, budget: _Budget) -> list[Message]:
    """``parser.parse_buffer(data)``, resynchronising after a false frame start.

    pymavlink consumes a whole frame's worth of bytes (the length its first bytes declare) before it
    finds the frame invalid, and goes on after them: the valid frames inside that span were lost
    (up to ~280 bytes each time; in noise, one false start leads into the next). Here, a span whose
    frame failed its CRC or framing checks, or whose id is unknown (its CRC cannot be checked), is
    parsed again from the byte after its start marker (up to ``MAX_BACKTRACKS`` times per input). A span
    that passed its CRC (a real frame, e.g. with a bad signature) is never searched for frames inside it.
    """
    out: list[Message] = []
    m = parser.parse_char(data)
    while m is not None:
        out.append(m)
        mid = m.get_msgId()
        if budget.left > 0 and mid in (mav.MAVLINK_MSG_ID_BAD_DATA, mav.MAVLINK_MSG_ID_UNKNOWN):
            span = getattr(m, "data", None)
            reason = str(getattr(m, "reason", "")) if mid == mav.MAVLINK_MSG_ID_BAD_DATA else "unknown"
            n = len(span) if span is not None else 0
            if n > 1 and (reason == "unknown" or reason.startswith(_BACKTRACK_REASONS)):
                budget.left -= 1
                if parser.buf_index >= n:
                    parser.buf_index -= n - 1  # the span is still in the buffer, just behind the read position
                else:  # the parser emptied its buffer after the span: put the span back
                    parser.buf = bytearray(span[1:]) + parser.buf[parser.buf_index:]
                    parser.buf_index = 0
                parser.expected_length = mav.HEADER_LEN_V1 + 2
        m = parser.parse_char(b"")
    return out


def _check_signature(self: MAVLink, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's check, with the signature verified *before* the stream's timestamp is advanced:
    pymavlink records the timestamp of any frame with the signed flag, so one forged frame (no key
    needed) with a timestamp in the future made every genuine frame of that stream "old" afterwards."""
    s = self.signing
    h = hashlib.new("sha256")
    h.update(s.secret_key)
    h.update(msgbuf[:-6])
    if h.digest()[:6] != msgbuf[-6:]:
        return False
    tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
    timestamp = tlow + (thigh << 32)
    key = (msgbuf[-13], src_system, src_component)
    last = s.stream_timestamps.get(key)
    if last is not None:
        if timestamp <= last:
            return False  # a replay, or older than what this stream already sent
    elif timestamp + 6000 * 1000 < s.timestamp:
        return False  # a new stream more than a minute behind our clock
    s.stream_timestamps[key] = timestamp
    s.timestamp = max(s.timestamp, timestamp)
    return True


def _reject_unsigned(_mav: MAVLink, _msg_id: int) -> bool:
    """With signing on, every unsigned (or badly signed) frame is refused."""
    return False


def bundle(frames: list[bytes], limit: int = MAX_DATAGRAM_BYTES) -> list[bytes]:
    """Concatenate frames into datagrams of at most ``limit`` bytes (a frame is never split)."""
    out: list[bytes] = []
    cur = bytearray()
    for f in frames:
        if cur and len(cur) + len(f) > limit:
            out.append(bytes(cur))
            cur = bytearray()
        cur += f
    if cur:
        out.append(bytes(cur))
    return out
