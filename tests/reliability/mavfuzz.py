"""A MAVLink fuzzer for the daemon's receive path: frames with valid CRCs and mutated payloads,
lengths and ids, raw noise, truncated and concatenated frames, bad flags, MAVLink 1 frames,
and the parser-crash byte strings reported against MAVLink parsers.

Deterministic for a seed. ``Fuzzer.datagram()`` returns one datagram (bytes) and how many
frame units it holds; ``KNOWN_BAD`` holds the reported inputs, each with where it comes from.
"""

from __future__ import annotations

import random
import struct
from collections.abc import Callable
from dataclasses import dataclass

from companion.link._mav import MAVLink, mav

STX2 = mav.PROTOCOL_MARKER_V2  # 0xFD
STX1 = mav.PROTOCOL_MARKER_V1  # 0xFE
KNOWN_IDS = sorted(mav.mavlink_map)
# float32 bit patterns that break naive decoders: NaN (quiet, signalling, negative), +-Inf, huge, tiny, -0
SPECIAL_F32 = [0x7FC00000, 0x7FA00000, 0xFFC00000, 0x7F800000, 0xFF800000, 0x7F7FFFFF, 0xFF7FFFFF, 0x00000001,
               0x80000000, 0x4E6E6B28]


def crc_extra(msgid: int) -> int:
    c = mav.mavlink_map.get(msgid)
    return c.crc_extra if c is not None else 0


def v2(msgid: int, payload: bytes, sysid: int = 1, compid: int = 1, seq: int = 0, *, incompat: int = 0,
       compat: int = 0, length: int | None = None, extra: int | None = None, good_crc: bool = True,
       tail: bytes = b"") -> bytes:
    """A MAVLink 2 frame; the CRC is valid for the bytes as framed (``length`` declared, ``payload`` sent)
    unless ``good_crc`` is False. ``tail``: bytes after the CRC (a signature block)."""
    n = len(payload) if length is None else length
    hdr = struct.pack("<BBBBBBBHB", STX2, n & 0xFF, incompat & 0xFF, compat & 0xFF, seq & 0xFF, sysid & 0xFF,
                      compid & 0xFF, msgid & 0xFFFF, (msgid >> 16) & 0xFF)
    body = hdr[1:] + payload
    crc = mav.x25crc(body + bytes([crc_extra(msgid) if extra is None else extra])).crc
    if not good_crc:
        crc ^= 0x5A5A
    return hdr + payload + struct.pack("<H", crc) + tail


def v1(msgid: int, payload: bytes, sysid: int = 1, compid: int = 1, seq: int = 0, *, good_crc: bool = True) -> bytes:
    hdr = struct.pack("<BBBBBB", STX1, len(payload) & 0xFF, seq & 0xFF, sysid & 0xFF, compid & 0xFF, msgid & 0xFF)
    crc = mav.x25crc(hdr[1:] + payload + bytes([crc_extra(msgid & 0xFF)])).crc
    if not good_crc:
        crc ^= 0x5A5A
    return hdr + payload + struct.pack("<H", crc)


def payload_of(msg: mav.MAVLink_message) -> tuple[int, bytes]:
    """(message id, the untrimmed MAVLink 2 payload) of an encoded message."""
    p = MAVLink(None, srcSystem=1, srcComponent=1)
    frame = msg.pack(p)
    size = mav.mavlink_map[msg.get_msgId()].unpacker.size
    payload = frame[10:-2]
    return msg.get_msgId(), bytes(payload) + bytes(size - len(payload))


def _corpus() -> list[tuple[int, bytes]]:
    m = MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [
        m.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0x81 | 0x40, 6 << 16, 4, 3),
        m.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0x81, 4, 4, 3),
        m.highres_imu_encode(1_000_000, 0.1, -0.2, -9.8, 0.01, 0.02, 0.03, 0, 0, 0, 1000, 0, 0, 20, 0x3F, 0),
        m.scaled_imu_encode(1000, 10, -20, -1000, 1, 2, 3, 0, 0, 0, 0),
        m.raw_imu_encode(1_000_000, 10, -20, -1000, 1, 2, 3, 0, 0, 0, 0, 0),
        m.attitude_quaternion_encode(1000, 1.0, 0.0, 0.0, 0.0, 0.01, 0.02, 0.03, [0.0] * 4),
        m.attitude_encode(1000, 0.01, 0.02, 0.03, 0.0, 0.0, 0.0),
        m.local_position_ned_encode(1000, 0.5, -0.5, -1.0, 0.1, 0.0, 0.0),
        m.actuator_output_status_encode(1_000_000, 4, [0.5] * 4 + [0.0] * 28),
        m.servo_output_raw_encode(1_000_000, 0, 1500, 1500, 1500, 1500, 0, 0, 0, 0),
        m.extended_sys_state_encode(0, 2),
        m.command_ack_encode(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_RESULT_ACCEPTED, 0, 0, 191, 1),
        m.command_ack_encode(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_ACCEPTED, 0, 0, 191, 1),
        m.param_value_encode(b"GUID_OPTIONS", 8.0, mav.MAV_PARAM_TYPE_INT32, 900, 1),
        m.statustext_encode(mav.MAV_SEVERITY_INFO, b"fuzz"),
        m.sys_status_encode(0, 0, 0, 500, 12000, 100, 90, 0, 0, 0, 0, 0, 0),
        m.serial_control_encode(0, 0, 0, 0, 10, [0x41] * 70),
        m.encapsulated_data_encode(1, [7] * 253),
        m.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        m.set_attitude_target_encode(1000, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5),
        m.ping_encode(1, 2, 0, 0),
    ]
    return [payload_of(x) for x in msgs]


def _hex(s: str) -> bytes:
    return bytes.fromhex(s.replace(" ", ""))


def _known_bad() -> list[tuple[str, bytes]]:
    """The reported parser-crash inputs (facts from the reports; the frames are rebuilt here)."""
    out: list[tuple[str, bytes]] = []
    # mavlink/mavlink#2555: length 0 with a large message's id (131, ENCAPSULATED_DATA, max length 255):
    # the C parser's zero-fill wrote past a reduced payload buffer. The reported 11 bytes, and the same
    # frame with both CRC bytes and a valid CRC
    out.append(("mavlink#2555 reported", _hex("FD 00 00 00 00 01 01 83 00 00 00")))
    out.append(("mavlink#2555 valid crc", v2(131, b"", 1, 1)))
    # pymavlink#881 (and #387 for MAVLink 1): a frame failing its CRC whose second CRC byte is the start
    # marker put the C parser out of step with the frame that followed
    for stx in (STX2, STX1):
        base = v2(0, payload_of(MAVLink(None).heartbeat_encode(6, 8, 0, 0, 0, 3))[1], 1, 1)
        bad = base[:-1] + bytes([stx])
        out.append((f"pymavlink#881 bad crc ending in 0x{stx:02X}", bad))
    # pymavlink#1019: a lost byte makes a frame start at a byte of the previous one that looks like the
    # signed flag; the reported buffer
    out.append(("pymavlink#1019", bytes([0xFD, 0x1C, 0x00, 0x00, 0xFD, 0x01, 0x01, 0x1E, 0x00, 0x00, 0xE5, 0x87,
                                          0x10, 0x00, 0x7C, 0xDD, 0x8C, 0xBA, 0xFB, 0xA6, 0xA6, 0xBA, 0x74, 0x5A,
                                          0xDC, 0xBC, 0x98, 0x97, 0x99, 0xB9])))
    # ArduPilot#32120: valid-CRC frames whose length field disagrees with the bytes sent kept ArduPilot's
    # receive loop spinning: SYS_STATUS (1) declared 139 with 11 bytes, LOCAL_POSITION_NED (32) declared 0
    # with 75 bytes, SERIAL_CONTROL (126) declared 0
    rng = random.Random(32120)
    for msgid, declared, real in ((1, 139, 11), (32, 0, 75), (126, 0, 79), (126, 0, 0)):
        body = bytes(rng.getrandbits(8) for _ in range(real))
        out.append((f"ArduPilot#32120 id {msgid} length {declared} with {real} bytes",
                    v2(msgid, body, 1, 1, length=declared)))
        out.append((f"ArduPilot#32120 id {msgid} length {declared}, crc over the bytes sent",
                    v2(msgid, body[:declared], 1, 1) + body[declared:]))
    # PX4-Autopilot#18369: ODOMETRY-range id 332 (TRAJECTORY_REPRESENTATION_BEZIER) with an out-of-range
    # count field; the id is not in the common dialect here: it must come back as an unknown id
    out.append(("PX4#18369 id 332", v2(332, bytes([0xFF]) + bytes(rng.getrandbits(8) for _ in range(200)), 1, 1)))
    # a char[] field that is not UTF-8 (PARAM_VALUE param_id) and a STATUSTEXT of 0xFF bytes
    out.append(("PARAM_VALUE invalid utf-8", v2(22, struct.pack("<fHH", 1.0, 900, 1) + b"\xff\xfe\xfd" * 5 + b"\x80"
                                                + bytes([6]), 1, 1)))
    out.append(("STATUSTEXT invalid utf-8", v2(253, bytes([6]) + b"\xff" * 50 + bytes(3), 1, 1)))
    # every length from 0 to 255 for HEARTBEAT with a valid CRC, concatenated
    out.append(("HEARTBEAT lengths 0..255", b"".join(v2(0, bytes(range(n)) if n <= 255 else b"", 1, 1)
                                                     for n in range(0, 256, 17))))
    # incompatible flags other than signing, the signed flag without a signature block
    out.append(("incompat flag 0x02", v2(0, bytes(9), 1, 1, incompat=0x02)))
    out.append(("signed flag, no signature", v2(0, bytes(9), 1, 1, incompat=0x01)))
    out.append(("start markers only", bytes([STX2] * 300)))
    out.append(("MAVLink 1 markers only", bytes([STX1] * 300)))
    return out


KNOWN_BAD = _known_bad()
CORPUS = _corpus()


@dataclass
class FuzzCounts:
    datagrams: int = 0
    frames: int = 0
    by_kind: dict[str, int] | None = None


class Fuzzer:
    """Hostile datagrams; ``ids`` picks (sysid, compid) for valid-CRC frames."""

    def __init__(self, seed: int, *, followed: tuple[int, int] = (1, 1), allow_autopilot_heartbeats: bool = True
                 ) -> None:
        self.rng = random.Random(seed)
        self.followed = followed
        self.allow_hb = allow_autopilot_heartbeats
        self.seq = 0
        self.counts: dict[str, int] = {}
        self._kinds: list[tuple[str, Callable[[], bytes], float]] = [
            ("payload", self._mut_payload, 25), ("length", self._mut_length, 8), ("length_field", self._len_field, 5),
            ("msgid", self._mut_id, 10), ("noise", self._noise, 8), ("noise_stx", self._noise_stx, 6),
            ("truncated", self._truncated, 10), ("bad_crc", self._bad_crc, 6), ("flags", self._flags, 5),
            ("v1", self._v1, 5), ("known", self._known, 2),
        ]
        self._names = [k for k, _, _ in self._kinds]
        self._fns = [f for _, f, _ in self._kinds]
        self._weights = [w for _, _, w in self._kinds]
        self._known_i = 0

    # ---------------------------------------------------------------- helpers
    def _ids(self) -> tuple[int, int]:
        r = self.rng.random()
        if r < 0.4:
            return self.followed
        if r < 0.6:
            return self.followed[0], self.rng.randrange(256)
        if r < 0.8:
            return self.rng.randrange(256), self.followed[1]
        return self.rng.randrange(256), self.rng.randrange(256)

    def _seq(self) -> int:
        self.seq = (self.seq + 1) & 0xFF
        return self.seq

    def _base(self) -> tuple[int, bytearray]:
        msgid, payload = self.rng.choice(CORPUS)
        return msgid, bytearray(payload)

    def _mutate(self, b: bytearray) -> bytearray:
        rng = self.rng
        if not b:
            return b
        r = rng.random()
        if r < 0.4:
            for _ in range(rng.randint(1, 4)):
                b[rng.randrange(len(b))] = rng.getrandbits(8)
        elif r < 0.75 and len(b) >= 4:
            i = rng.randrange(0, len(b) - 3, 1)
            b[i:i + 4] = struct.pack("<I", rng.choice(SPECIAL_F32))
        elif r < 0.9:
            for i in range(len(b)):
                b[i] = rng.getrandbits(8)
        else:
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        return b

    def _frame(self, msgid: int, payload: bytes, **kw: object) -> bytes:
        s, c = self._ids()
        if not self.allow_hb and msgid == 0:
            c = self.rng.choice([0, 2, 191, 250])  # never a HEARTBEAT the decoder could follow
        return v2(msgid, payload, s, c, self._seq(), **kw)  # type: ignore[arg-type]

    # ---------------------------------------------------------------- kinds
    def _mut_payload(self) -> bytes:
        msgid, p = self._base()
        return self._frame(msgid, bytes(self._mutate(p)))

    def _mut_length(self) -> bytes:
        msgid, p = self._base()
        n = self.rng.choice([0, 1, self.rng.randrange(len(p) + 1), len(p) + self.rng.randint(1, 40), 255])
        p = (p + bytes(self.rng.getrandbits(8) for _ in range(max(0, n - len(p)))))[:n]
        return self._frame(msgid, bytes(p))

    def _len_field(self) -> bytes:
        msgid, p = self._base()
        return self._frame(msgid, bytes(self._mutate(p)), length=self.rng.randrange(256))

    def _mut_id(self) -> bytes:
        _, p = self._base()
        r = self.rng.random()
        if r < 0.6:
            msgid = self.rng.choice(KNOWN_IDS)  # a known id: the CRC is valid with its crc_extra
            size = mav.mavlink_map[msgid].unpacker.size
            p = bytearray(self.rng.getrandbits(8) for _ in range(self.rng.randint(0, size)))
        elif r < 0.9:
            msgid = self.rng.randrange(1 << 24)  # mostly unknown
        else:
            msgid = self.rng.choice([0xFFFFFF, 0x010000, 0x00FF00, 12921, 256])
        return self._frame(msgid, bytes(p))

    def _noise(self) -> bytes:
        return self.rng.randbytes(self.rng.randint(1, 600))

    def _noise_stx(self) -> bytes:
        b = bytearray(self.rng.randbytes(self.rng.randint(1, 300)))
        for _ in range(self.rng.randint(1, 10)):
            b[self.rng.randrange(len(b))] = self.rng.choice((STX1, STX2))
        return bytes(b)

    def _truncated(self) -> bytes:
        msgid, p = self._base()
        f = self._frame(msgid, bytes(p))
        return f[: self.rng.randrange(1, len(f))]

    def _bad_crc(self) -> bytes:
        msgid, p = self._base()
        f = bytearray(self._frame(msgid, bytes(p)))
        if self.rng.random() < 0.5:
            f[-1] = self.rng.choice((STX1, STX2))  # the second CRC byte a start marker (pymavlink#881)
        f[-2] ^= 0xA5
        return bytes(f)

    def _flags(self) -> bytes:
        msgid, p = self._base()
        inc = self.rng.choice([0x01, 0x02, 0x80, 0xFF, self.rng.getrandbits(8)])
        if inc == 0x01:  # a valid frame that claims a signature block: on a byte stream it takes 13 more bytes
            self.counts["signed_flag_valid"] = self.counts.get("signed_flag_valid", 0) + 1
        tail = self.rng.randbytes(self.rng.choice([0, 13, 5]))
        return self._frame(msgid, bytes(self._mutate(p)), incompat=inc, compat=self.rng.getrandbits(8), tail=tail)

    def _v1(self) -> bytes:
        msgid, p = self._base()
        if msgid > 255:
            msgid = 0
        s, c = self._ids()
        if not self.allow_hb and msgid == 0:
            c = 2
        return v1(msgid, bytes(self._mutate(p)), s, c, self._seq(), good_crc=self.rng.random() < 0.8)

    def _known(self) -> bytes:
        _, b = KNOWN_BAD[self._known_i % len(KNOWN_BAD)]
        self._known_i += 1
        return b

    # ---------------------------------------------------------------- public
    def one(self) -> tuple[str, bytes]:
        i = self.rng.choices(range(len(self._fns)), self._weights)[0]
        name = self._names[i]
        self.counts[name] = self.counts.get(name, 0) + 1
        return name, self._fns[i]()

    def datagram(self) -> tuple[bytes, int]:
        """One hostile datagram and how many frame units it holds (1, or 2..5 concatenated)."""
        if self.rng.random() < 0.1:
            k = self.rng.randint(2, 5)
            parts = [self.one()[1] for _ in range(k)]
            self.counts["concatenated"] = self.counts.get("concatenated", 0) + 1
            return b"".join(parts), k
        return self.one()[1], 1
