"""The link layer's transports over loopback with real pymavlink frames: udpin <-> udpout,
tcpin <-> tcp (and the client noticing the server going away, and reconnecting), serial
through a pseudo-terminal pair; and the persisted signing timestamp."""

from __future__ import annotations

import asyncio
import os
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any, TypeVar

import pytest

from companion.link._mav import MAVLink, Message, mav
from companion.link.codec import LinkCounters, MavCodec
from companion.link.signing import TICKS_PER_S, SigningTimestampStore, signing_timestamp_at
from companion.link.transport import (
    Backoff,
    Link,
    LinkKeeper,
    Peer,
    SerialLink,
    TcpClientLink,
    TcpServerLink,
    UdpLink,
    open_link,
)
from companion.link.urls import LinkKind, parse_url

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

WAIT_S = 5.0  # generous for a shared 2-core machine; loopback round trips take microseconds
T = TypeVar("T")


def run(make: Callable[[], Coroutine[Any, Any, T]]) -> T:
    """Run a test coroutine and fail on tasks it leaves behind."""

    async def main() -> T:
        result = await make()
        me = asyncio.current_task()
        left = [t for t in asyncio.all_tasks() if t is not me and not t.done()]
        assert not left, f"tasks left running: {left}"
        return result

    return asyncio.run(main())


class Endpoint:
    """One side of a link: a codec, the messages it received (parsed per peer), the last peer heard."""

    def __init__(self, sysid: int, signing_key: bytes | None = None) -> None:
        self.counters = LinkCounters()
        self.codec = MavCodec(sysid, 1, self.counters, signing_key)
        self.messages: asyncio.Queue[Message] = asyncio.Queue()
        self.peers: list[Peer] = []
        self.lost_reasons: list[str] = []
        self.lost_event = asyncio.Event()

    def on_rx(self, peer: Peer, data: bytes) -> None:
        if peer not in self.peers:
            self.peers.append(peer)
        for m in self.codec.decode(peer.parser, data, peer.datagram):
            self.messages.put_nowait(m)

    def on_lost(self, _link: Link, reason: str) -> None:
        self.lost_reasons.append(reason)
        self.lost_event.set()

    async def open(self, url: str) -> Link:
        return await open_link(parse_url(url), self.counters, self.codec.new_parser, self.on_rx, self.on_lost)

    def frames(self, n: int = 1, seq0: int = 0) -> list[bytes]:
        """``n`` PINGs numbered from ``seq0`` (each its own frame) and one HEARTBEAT."""
        for i in range(n):
            self.codec.send(self.codec.mav.ping_encode(1000 + i, seq0 + i, 0, 0), 0)
        self.codec.send(self.codec.mav.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                        0, 0, mav.MAV_STATE_ACTIVE), 0)
        return self.codec.take()[0]

    async def expect(self, type_: str, pred: Callable[[Message], bool] = lambda m: True) -> Message:
        async with asyncio.timeout(WAIT_S):
            while True:
                m = await self.messages.get()
                if m.get_type() == type_ and pred(m):
                    return m

    async def expect_pings(self, n: int, src: int) -> list[int]:
        seqs: list[int] = []
        async with asyncio.timeout(WAIT_S):
            while len(seqs) < n:
                m = await self.messages.get()
                if m.get_type() == "PING":
                    assert m.get_srcSystem() == src
                    seqs.append(m.seq)
        return seqs


async def wait_for(event: asyncio.Event) -> None:
    async with asyncio.timeout(WAIT_S):
        await event.wait()


def port_of(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def test_udpin_udpout_round_trip() -> None:
    async def body() -> None:
        server, client = Endpoint(sysid=1), Endpoint(sysid=42)
        a = await server.open("udpin:127.0.0.1:0")
        try:
            assert isinstance(a, UdpLink) and a.url.kind is LinkKind.UDP_IN
            port = port_of(a.bound_url)
            assert port != 0 and a.bound_url == f"udpin:127.0.0.1:{port}"
            # GIVEN udpin has heard nobody yet THEN it has nowhere to send
            assert not a.has_destination
            b = await client.open(f"udpout:127.0.0.1:{port}")
            try:
                assert b.has_destination and b.bound_url == f"udpout:127.0.0.1:{port}"
                # WHEN the udpout side sends 50 PINGs and a HEARTBEAT (bundled into datagrams)
                b.send_frames(client.frames(50))
                # THEN udpin decodes all of them, in order, from the right system, and can answer
                assert await server.expect_pings(50, src=42) == list(range(50))
                hb = await server.expect("HEARTBEAT")
                assert hb.get_srcSystem() == 42 and hb.type == mav.MAV_TYPE_ONBOARD_CONTROLLER
                assert a.has_destination
                a.send_frames(server.frames(3, seq0=7))
                assert await client.expect_pings(3, src=1) == [7, 8, 9]
                assert server.counters.total_drops() == 0 and client.counters.total_drops() == 0
            finally:
                b.close()
        finally:
            a.close()
        # close() is idempotent and is not a loss
        a.close()
        b.close()
        assert not a.lost.is_set() and not b.lost.is_set() and not a.is_open and not b.is_open
        assert server.lost_reasons == [] and client.lost_reasons == []

    run(body)


def test_tcpin_tcp_round_trip_and_the_client_notices_the_server_going_away() -> None:
    async def body() -> None:
        server, client = Endpoint(sysid=1), Endpoint(sysid=42)
        s = await server.open("tcpin:127.0.0.1:0")
        try:
            assert isinstance(s, TcpServerLink)
            port = port_of(s.bound_url)
            c = await client.open(f"tcp:127.0.0.1:{port}")
            assert isinstance(c, TcpClientLink) and c.has_destination and c.is_open
            assert c.bound_url == f"tcp:127.0.0.1:{port}"
            # WHEN the client sends a stream of frames THEN the server reassembles every one
            c.send_frames(client.frames(200))
            assert await server.expect_pings(200, src=42) == list(range(200))
            assert s.has_destination
            s.send_frames(server.frames(5, seq0=100))
            assert await client.expect_pings(5, src=1) == [100, 101, 102, 103, 104]
            assert not c.lost.is_set()
        finally:
            # WHEN the server goes away
            s.close()
        # THEN the client's link reports the loss: event, reason, callback (once)
        await wait_for(c.lost)
        assert c.lost_reason is not None and "closed" in c.lost_reason
        assert client.lost_reasons == [c.lost_reason]
        assert not c.is_open and not c.has_destination
        c.send_frames(client.frames(1))  # sending on a lost link is a no-op, not an error
        c.close()
        c.close()
        assert client.lost_reasons == [c.lost_reason]
        assert server.lost_reasons == []  # the server was closed, not lost

    run(body)


def test_tcp_client_to_a_closed_port_fails_to_open() -> None:
    async def body() -> None:
        probe = Endpoint(sysid=1)
        s = await probe.open("tcpin:127.0.0.1:0")
        port = port_of(s.bound_url)
        s.close()  # nothing listens there now
        with pytest.raises(OSError, match=f"tcp:127.0.0.1:{port}"):
            await Endpoint(sysid=2).open(f"tcp:127.0.0.1:{port}")

    run(body)


def test_link_keeper_reconnects_with_backoff_when_the_server_comes_back() -> None:
    async def body() -> None:
        server, client = Endpoint(sysid=1), Endpoint(sysid=42)
        s = await server.open("tcpin:127.0.0.1:0")
        port = port_of(s.bound_url)
        s.close()
        ups: list[Link] = []
        downs: list[str] = []
        up_event, down_event = asyncio.Event(), asyncio.Event()

        def on_up(link: Link) -> None:
            ups.append(link)
            up_event.set()

        def on_down(reason: str) -> None:
            downs.append(reason)
            down_event.set()

        keeper = LinkKeeper(parse_url(f"tcp:127.0.0.1:{port}"), client.counters, client.codec.new_parser,
                            client.on_rx, backoff=Backoff(initial_s=0.01, max_s=0.05), on_up=on_up, on_down=on_down)
        task = asyncio.create_task(keeper.run(), name="link-keeper")
        try:
            # GIVEN no server: the keeper keeps retrying (refused), nothing is sent
            assert not keeper.send_frames(client.frames(1))
            # WHEN the server appears THEN the keeper connects
            s = await server.open(f"tcpin:127.0.0.1:{port}")
            await wait_for(up_event)
            assert keeper.up.is_set() and keeper.opens == 1 and keeper.failures >= 1
            assert keeper.send_frames(client.frames(1, seq0=1))
            assert await server.expect_pings(1, src=42) == [1]
            # WHEN the server restarts THEN the keeper notices the loss and reconnects
            up_event.clear()
            s.close()
            await wait_for(down_event)
            s = await server.open(f"tcpin:127.0.0.1:{port}")
            await wait_for(up_event)
            assert keeper.opens == 2 and len(ups) == 2 and ups[0] is not ups[1] and len(downs) == 1
            assert keeper.send_frames(client.frames(1, seq0=2))
            assert await server.expect_pings(1, src=42) == [2]
        finally:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            s.close()
        assert keeper.link is None and not keeper.up.is_set() and not ups[1].is_open

    run(body)


def test_backoff_is_capped_and_resets() -> None:
    b = Backoff(initial_s=0.5, max_s=4.0, factor=2.0)
    assert [b.next_delay_s() for _ in range(6)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    b.reset()
    assert b.next_delay_s() == 0.5
    with pytest.raises(ValueError):
        Backoff(initial_s=5.0, max_s=1.0)


class PtyMaster:
    """The far end of a pseudo-terminal: what a flight controller's UART would be."""

    def __init__(self) -> None:
        self.fd, slave_fd = os.openpty()
        self.slave_path = os.ttyname(slave_fd)
        self._slave_fd: int | None = slave_fd
        os.set_blocking(self.fd, False)
        self.parser = MAVLink(None, srcSystem=200, srcComponent=1)
        self.parser.robust_parsing = True
        self.messages: asyncio.Queue[Message] = asyncio.Queue()
        self._reading = False

    def release_slave(self) -> None:
        """Our own slave fd is only there so the pty exists until the link has opened it."""
        if self._slave_fd is not None:
            os.close(self._slave_fd)
            self._slave_fd = None

    def start_reading(self) -> None:
        asyncio.get_running_loop().add_reader(self.fd, self._readable)
        self._reading = True

    def _readable(self) -> None:
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        for m in self.parser.parse_buffer(data) or []:
            self.messages.put_nowait(m)

    async def write(self, data: bytes) -> None:
        """Write all of ``data``, waiting for room when the pty buffer is full (the link drains it)."""
        loop = asyncio.get_running_loop()
        view = memoryview(data)
        while view:
            try:
                view = view[os.write(self.fd, view):]
            except BlockingIOError:
                room = loop.create_future()
                loop.add_writer(self.fd, room.set_result, None)
                try:
                    async with asyncio.timeout(WAIT_S):
                        await room
                finally:
                    loop.remove_writer(self.fd)

    def close(self) -> None:
        if self._reading:
            asyncio.get_running_loop().remove_reader(self.fd)
            self._reading = False
        self.release_slave()
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def test_serial_round_trip_through_a_pty_and_loss_when_the_far_end_closes() -> None:
    async def body() -> None:
        pty = PtyMaster()
        comp = Endpoint(sysid=42)
        try:
            link = await comp.open(f"serial:{pty.slave_path}:57600")
            pty.release_slave()
            pty.start_reading()
            assert isinstance(link, SerialLink) and link.has_destination and link.is_open
            assert link.bound_url == f"serial:{pty.slave_path}:57600"
            # WHEN the companion sends THEN the far end parses every frame (nothing translated by the tty)
            link.send_frames(comp.frames(20))
            seqs: list[int] = []
            async with asyncio.timeout(WAIT_S):
                while len(seqs) < 20:
                    m = await pty.messages.get()
                    assert m.get_type() != "BAD_DATA", m
                    if m.get_type() == "PING":
                        assert m.get_srcSystem() == 42
                        seqs.append(m.seq)
            assert seqs == list(range(20))
            # WHEN the far end writes frames, including bytes a cooked tty would eat (XON/XOFF, CR, ^C)
            # THEN the link hands them over intact
            fc = MAVLink(None, srcSystem=1, srcComponent=1)
            data = b"".join(fc.ping_encode(0x0D0A1113, i, 0x03, 0x11).pack(fc) for i in range(100))
            await pty.write(data)
            assert await comp.expect_pings(100, src=1) == list(range(100))
            assert comp.counters.total_drops() == 0
            # WHEN the far end goes away THEN the link reports the loss
            pty.close()
            await wait_for(link.lost)
            assert comp.lost_reasons == [link.lost_reason] and not link.has_destination
            link.close()
            link.close()
        finally:
            pty.close()

    run(body)


def test_serial_backlog_drops_whole_frames_when_the_far_end_stops_reading() -> None:
    async def body() -> None:
        pty = PtyMaster()
        comp = Endpoint(sysid=42)
        try:
            link = await comp.open(f"serial:{pty.slave_path}:57600")
            assert isinstance(link, SerialLink)
            pty.release_slave()
            # GIVEN a far end that reads nothing WHEN far more is sent than the tty and the backlog hold
            batches = 8000  # a PING and a HEARTBEAT each: ~350 kB, far beyond the pty buffer and the backlog
            for i in range(batches):
                link.send_frames(comp.frames(1, seq0=i))
            dropped = comp.counters.tx_dropped
            assert dropped > 0 and dropped % 2 == 0  # whole batches of whole frames
            # WHEN the far end reads again THEN it gets every frame not counted as dropped, none corrupted
            pty.start_reading()
            expected = batches - dropped // 2
            got: list[int] = []
            async with asyncio.timeout(WAIT_S):
                while len(got) < expected:
                    m = await pty.messages.get()
                    assert m.get_type() != "BAD_DATA", m
                    if m.get_type() == "PING":
                        got.append(m.seq)
            assert got == sorted(got) and len(set(got)) == expected and got[0] == 0
            link.close()
        finally:
            pty.close()

    run(body)


def test_serial_open_of_a_missing_device_names_it() -> None:
    async def body() -> None:
        with pytest.raises(OSError, match="/dev/does-not-exist-ttyX"):
            await Endpoint(sysid=1).open("serial:/dev/does-not-exist-ttyX:57600")

    run(body)


# ------------------------------------------------------------------ signing timestamps

KEY = bytes(range(32))
T_NOW_UNIX_S = 1_797_000_000.0  # a fixed wall clock (2026), so the test does not depend on the machine's


def signed_timestamp(frame: bytes) -> int:
    """The 48-bit timestamp of a signed MAVLink 2 frame (link id, 6 bytes timestamp, 6 bytes signature)."""
    assert frame[0] == mav.PROTOCOL_MARKER_V2 and frame[2] & mav.MAVLINK_IFLAG_SIGNED
    return int.from_bytes(frame[-12:-6], "little")


class FakeClock:
    def __init__(self, t_s: float) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


def test_signing_timestamp_survives_a_restart_even_when_the_wall_clock_goes_back(tmp_path: Path) -> None:
    path = tmp_path / "state" / "signing_timestamp"
    wall = FakeClock(T_NOW_UNIX_S)
    # GIVEN a first run that signs 300 frames in 3 batches
    store = SigningTimestampStore(path, wall_clock_s=wall)
    codec = MavCodec(1, 191, LinkCounters(), KEY, store)
    first_run: list[int] = []
    for _ in range(3):
        for i in range(100):
            codec.send(codec.mav.ping_encode(i, i, 0, 0), 0)
        first_run += [signed_timestamp(f) for f in codec.take()[0]]
    assert first_run == sorted(set(first_run))  # strictly increasing within the run
    assert first_run[0] >= signing_timestamp_at(T_NOW_UNIX_S)
    store.close()
    store.close()
    assert int(path.read_text()) > first_run[-1]
    assert list(path.parent.iterdir()) == [path]  # the temp file was renamed, not left behind

    # WHEN the computer reboots with its wall clock a day behind
    wall.t_s = T_NOW_UNIX_S - 86_400.0
    store2 = SigningTimestampStore(path, wall_clock_s=wall)
    codec2 = MavCodec(1, 191, LinkCounters(), KEY, store2)
    codec2.send(codec2.mav.ping_encode(0, 0, 0, 0), 0)
    frames, _ = codec2.take()
    # THEN the second run's first timestamp is above the first run's last: nothing goes back
    assert signed_timestamp(frames[0]) > first_run[-1]
    # ... and its frames are validly signed (a peer with the key accepts them)
    rx = MAVLink(None, srcSystem=2, srcComponent=1)
    rx.signing.secret_key = KEY
    rx.signing.timestamp = signed_timestamp(frames[0]) - 1
    rx.signing.allow_unsigned_callback = lambda _mav, _id: False
    (m,) = rx.parse_buffer(frames[0]) or []
    assert m.get_type() == "PING" and m._signed
    store2.close()


def test_signing_timestamp_never_goes_back_within_a_run(tmp_path: Path) -> None:
    wall = FakeClock(T_NOW_UNIX_S)
    store = SigningTimestampStore(tmp_path / "ts", wall_clock_s=wall)
    try:
        t0 = store.start()
        assert t0 == signing_timestamp_at(T_NOW_UNIX_S)  # no file: the wall clock
        seen = [t0]
        # the wall clock jumps back an hour (NTP correction), forward, and back again
        for t_wall, current in ((T_NOW_UNIX_S - 3600.0, t0 + 10), (T_NOW_UNIX_S + 5.0, t0 + 11),
                                (T_NOW_UNIX_S - 7200.0, t0 + 12)):
            wall.t_s = t_wall
            seen.append(store.advance(current))
        assert seen == sorted(seen)
        assert seen[2] == signing_timestamp_at(T_NOW_UNIX_S + 5.0)  # follows the clock forward ...
        assert seen[3] == seen[2]  # ... never back
        assert store.advance(0) == seen[-1]
    finally:
        store.close()


def test_signing_timestamp_after_a_power_cut_is_above_everything_sent(tmp_path: Path) -> None:
    path = tmp_path / "ts"
    wall = FakeClock(T_NOW_UNIX_S)
    crashed = SigningTimestampStore(path, wall_clock_s=wall, save_period_s=1.0, reserve_s=10.0)
    try:
        crashed.start()
        # frames signed faster than the clock moves (the clock is stuck): the reserve runs down, saves follow
        used = [crashed.advance(crashed.latest + 3 * TICKS_PER_S) for _ in range(5)]
        assert crashed.flush()
        # WHEN the process dies here, without close(), and restarts with the clock still stuck
        restarted = SigningTimestampStore(path, wall_clock_s=wall)
        try:
            # THEN the stored mark is above every timestamp handed out
            assert restarted.stored > used[-1] and restarted.start() > used[-1]
        finally:
            restarted.close()
    finally:
        crashed.close()


def test_a_corrupt_signing_timestamp_file_falls_back_to_the_wall_clock(tmp_path: Path) -> None:
    path = tmp_path / "ts"
    path.write_text("not a number\n")
    store = SigningTimestampStore(path, wall_clock_s=FakeClock(T_NOW_UNIX_S))
    try:
        assert store.stored == 0 and store.start() == signing_timestamp_at(T_NOW_UNIX_S)
    finally:
        store.close()
    assert int(path.read_text()) == store.latest + 1
    other = SigningTimestampStore(tmp_path / "other")
    try:
        with pytest.raises(ValueError, match="needs a signing key"):
            MavCodec(1, 1, LinkCounters(), None, other)
    finally:
        other.close()

