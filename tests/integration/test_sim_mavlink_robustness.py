"""Bad input never stops the simulator: MAVLink 2 signing (unsigned and badly signed frames
refused and counted), >= 10^4 random and mutated frames over UDP, garbage over TCP."""

from __future__ import annotations

import asyncio
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from tests.integration.sim_mavlink_support import MavClient, SimProcess, mav, url_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

KEY = bytes(range(32))


def write_key(path: Path, key: bytes) -> Path:
    path.write_text(key.hex() + "\n")
    return path


def test_signing_required_when_on_and_unsigned_accepted_when_off(tmp_path: Path) -> None:
    async def run() -> None:
        keyfile = write_key(tmp_path / "key.hex", KEY)
        sim = SimProcess(tmp_path / "signed.log", mavlink="udpin:127.0.0.1:0", speed=1.0,
                         extra=["--signing-key", str(keyfile), "--duration", "60"])
        async with sim:
            assert sim.url is not None
            port = url_port(sim.url)
            unsigned = await MavClient(sysid=250).connect(port)
            signed = await MavClient(sysid=251, signing_key=KEY).connect(port)
            wrong = await MavClient(sysid=252, signing_key=bytes(32)).connect(port)
            try:
                # GIVEN signing on: the simulator's own frames are signed with the key
                hb = await signed.hello()
                assert hb._signed
                # WHEN an unsigned and a wrongly signed peer send a command THEN nobody answers them
                for c in (unsigned, wrong):
                    c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                    with pytest.raises(TimeoutError):
                        await c.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                        timeout_s=1.0)
                # ... while the signed peer is served
                assert await signed.command(mav.MAV_CMD_REQUEST_MESSAGE,
                                            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED
                await signed.wait_type("AUTOPILOT_VERSION", 2.0, since=0)
                counters = await signed.status_counters()
                assert counters["unsig"] >= 2 and counters["sig"] >= 2
            finally:
                for c in (unsigned, signed, wrong):
                    c.close()
            assert await sim.stop() == 0, sim.log_tail()

        # signing off: the same unsigned command is answered
        sim = SimProcess(tmp_path / "unsigned.log", mavlink="udpin:127.0.0.1:0", speed=4.0,
                         extra=["--duration", "60"])
        async with sim:
            assert sim.url is not None
            c = await MavClient().connect(url_port(sim.url))
            try:
                hb = await c.hello()
                assert not hb.get_header().incompat_flags & mav.MAVLINK_IFLAG_SIGNED
                assert await c.command(mav.MAV_CMD_REQUEST_MESSAGE,
                                       mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED
            finally:
                c.close()
            assert await sim.stop() == 0, sim.log_tail()

    asyncio.run(run())


# ---------------------------------------------------------------------------- garbage
def _valid_frames() -> list[bytes]:
    p = mav.MAVLink(None, srcSystem=200, srcComponent=1)
    msgs = [
        p.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0),
        p.ping_encode(123, 1, 0, 0),
        p.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1),
        p.timesync_encode(0, 42),
        p.command_long_encode(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0),
        p.attitude_encode(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0),
        p.system_time_encode(1, 2),
    ]
    out = []
    for m in msgs:
        out.append(m.pack(p))
        p.seq = (p.seq + 1) & 0xFF
    return out


def _unknown_id_frame(rng: np.random.Generator) -> bytes:
    msgid = int(rng.integers(20000, 60000))
    while msgid in mav.mavlink_map:
        msgid += 1
    payload = rng.integers(0, 256, int(rng.integers(1, 60)), dtype=np.uint8).tobytes()
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 200, 1, msgid & 0xFFFF, msgid >> 16)
    return hdr + payload + rng.integers(0, 256, 2, dtype=np.uint8).tobytes()


def garbage_datagrams(rng: np.random.Generator, n: int) -> list[bytes]:
    """Random bytes, fake frame starts, bit-flipped / truncated / relabelled valid frames, unknown ids."""
    valid = _valid_frames()
    out: list[bytes] = []
    for i in range(n):
        kind = i % 7
        if kind == 0:
            out.append(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
        elif kind == 1:  # a plausible header, random rest
            body = rng.integers(0, 256, int(rng.integers(2, 280)), dtype=np.uint8).tobytes()
            out.append(bytes([0xFD if rng.random() < 0.7 else 0xFE]) + body)
        elif kind == 2:  # bit flips in a valid frame (checksum or header broken)
            f = bytearray(valid[int(rng.integers(len(valid)))])
            for _ in range(int(rng.integers(1, 4))):
                j = int(rng.integers(1, len(f)))
                f[j] ^= 1 << int(rng.integers(8))
            out.append(bytes(f))
        elif kind == 3:  # truncated
            f = valid[int(rng.integers(len(valid)))]
            out.append(f[: int(rng.integers(1, len(f) - 1))])
        elif kind == 4:
            out.append(_unknown_id_frame(rng))
        elif kind == 5:  # wrong length field
            f = bytearray(valid[int(rng.integers(len(valid)))])
            f[1] = (f[1] + int(rng.integers(1, 40))) & 0xFF
            out.append(bytes(f))
        else:  # valid frames with junk in between, in one datagram
            parts = []
            for _ in range(3):
                parts.append(valid[int(rng.integers(len(valid)))])
                parts.append(rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8).tobytes())
            out.append(b"".join(parts))
    return out


async def timesync_round_trip(c: MavClient, token: int, attempts: int = 10) -> None:
    """Send a TIMESYNC request and wait for its answer (retry: the kernel may drop datagrams in a flood)."""
    for _ in range(attempts):
        mark = c.mark()
        c.mav.timesync_send(0, token)
        try:
            await c.wait_type("TIMESYNC", 0.5, lambda m: m.ts1 == token and m.tc1 != 0, since=mark)
            return
        except TimeoutError:
            continue
    raise AssertionError("the simulator stopped answering TIMESYNC")


def test_garbage_and_floods_are_dropped_and_counted(tmp_path: Path) -> None:
    async def run() -> None:
        sim = SimProcess(tmp_path / "sim.log", mavlink="udpin:127.0.0.1:0", speed=1.0, extra=["--duration", "60"])
        async with sim:
            assert sim.url is not None
            client = await MavClient().connect(url_port(sim.url))
            junk = await MavClient(sysid=200).connect(url_port(sim.url))
            try:
                await client.hello()
                rng = np.random.default_rng(20261213)
                # GIVEN >= 10^4 random and mutated frames, in chunks, each chunk followed by a round trip
                data = garbage_datagrams(rng, 10_500)
                for k in range(0, len(data), 250):
                    for d in data[k : k + 250]:
                        junk.send_raw(d)
                    await timesync_round_trip(client, 1_000_000 + k)
                # ... and a flood: 3 MB back to back
                big = rng.integers(0, 256, 1000, dtype=np.uint8).tobytes()
                for _ in range(3000):
                    junk.send_raw(big)
                # THEN it still answers and streams on its clock
                await timesync_round_trip(client, 42_000_000)
                mark = client.mark()
                att = [await client.wait_type("ATTITUDE", 2.0, since=mark) for _ in range(1)]
                later = await client.wait_type("ATTITUDE", 2.0, lambda m: m.time_boot_ms > att[0].time_boot_ms + 100)
                assert later.time_boot_ms > att[0].time_boot_ms
                assert await client.command(mav.MAV_CMD_REQUEST_MESSAGE,
                                            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED
                # AND every kind of bad input was counted
                counters = await client.status_counters()
                for key in ("crc", "junk", "trunc", "unk", "flood"):
                    assert counters[key] > 0, counters
                sys_status = await client.wait_type("SYS_STATUS", 2.0)
                assert sys_status.errors_comm > 0 and sys_status.drop_rate_comm > 0
                assert sim.proc is not None and sim.proc.returncode is None
            finally:
                client.close()
                junk.close()
            assert await sim.stop() == 0, sim.log_tail()

    asyncio.run(run())


def test_tcp_link_survives_garbage(tmp_path: Path) -> None:
    async def run() -> None:
        sim = SimProcess(tmp_path / "sim.log", mavlink="tcpin:127.0.0.1:0", speed=2.0, extra=["--duration", "60"])
        async with sim:
            assert sim.url is not None
            reader, writer = await asyncio.open_connection("127.0.0.1", url_port(sim.url))
            p = mav.MAVLink(None, srcSystem=255, srcComponent=190)
            p.robust_parsing = True
            seen: set[str] = set()
            try:
                rng = np.random.default_rng(5)
                writer.write(rng.integers(0, 256, 20_000, dtype=np.uint8).tobytes())
                writer.write(bytes(300))  # zeros end any half-read fake frame
                cmd = p.command_long_encode(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0).pack(p)
                writer.write(cmd)
                await writer.drain()
                async with asyncio.timeout(10.0):
                    while not {"HEARTBEAT", "COMMAND_ACK", "AUTOPILOT_VERSION"} <= seen:
                        chunk = await reader.read(65536)
                        assert chunk, "connection closed"
                        seen |= {m.get_type() for m in p.parse_buffer(chunk) or []}
            finally:
                writer.close()
            assert await sim.stop() == 0, sim.log_tail()

    os.environ["MAVLINK20"] = "1"
    asyncio.run(run())
