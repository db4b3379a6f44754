"""MAVLink 2 signing on the daemon's link (``link.signing_key_file``): what is refused, and the
outgoing timestamp across restarts (docs/RELIABILITY.md, "Signing").

Frames go straight into ``Daemon._on_rx`` (see harness.py); the autopilot signs with the same key.
"""

from __future__ import annotations

import asyncio
import logging
import random
import time
from pathlib import Path
from typing import Any

import pytest

import companion.link.signing as signing_mod
from companion.link._mav import MAVLink, mav
from companion.link.signing import SigningTimestampStore, load_signing_key, sign_outgoing, signing_timestamp_now
from tests.reliability.harness import Autopilot, attach, follow, make_daemon, shutdown, udp_peer

PASSPHRASE = "correct horse battery staple"


def _cfg(tmp_path: Path) -> tuple[str, str]:
    key = tmp_path / "key"
    key.write_text(PASSPHRASE + "\n")
    return f'link.signing_key_file="{key}"', f'link.signing_timestamp_file="{tmp_path / "signing.ts"}"'


def _signed_ts(frame: bytes) -> int:
    assert frame[0] == mav.PROTOCOL_MARKER_V2 and frame[2] & mav.MAVLINK_IFLAG_SIGNED
    return int.from_bytes(frame[-12:-6], "little")


def _packer(key: bytes | None, sysid: int = 1, compid: int = 1, link_id: int = 0, ts: int | None = None) -> MAVLink:
    m = MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        sign_outgoing(m, key, ts, link_id)
    return m


def _imu(m: MAVLink, t_us: int, force_mavlink1: bool = False) -> bytes:
    return bytes(m.highres_imu_encode(t_us, 0.0, 0.0, -9.8, 0, 0, 0, 0, 0, 0, 1000, 0, 0, 20, 0x3F, 0)
                 .pack(m, force_mavlink1=force_mavlink1))


def test_signed_link_refuses_unsigned_wrongly_signed_mavlink1_replayed_and_forged_frames(tmp_path: Path) -> None:
    async def body() -> None:
        d = make_daemon(*_cfg(tmp_path))
        key = load_signing_key(tmp_path / "key")
        ap = Autopilot(signing_key=key)
        peer = udp_peer(d, 14550)
        await attach(d, ap, peer)
        await follow(d, ap, peer, warm_ticks=100)  # signed both ways: found, streams acknowledged
        assert d.target == (1, 1) and d.encoder is not None
        c = d.counters
        imu0 = d.stats.imu_samples
        t_us = ap.t_us + 1_000_000  # later than anything sent: only the signature can make them fail

        def refused(data: bytes, counter: str, p: Any = peer) -> None:
            nonlocal t_us
            n0, i0, f0 = getattr(c, counter), d.stats.imu_samples, c.rx_frames
            d._on_rx(p, data)
            assert getattr(c, counter) == n0 + 1, counter
            assert d.stats.imu_samples == i0 and c.rx_frames == f0

        # unsigned MAVLink 2, and MAVLink 1 (which cannot be signed)
        t_us += 4000
        refused(_imu(_packer(None), t_us), "rx_unsigned")
        t_us += 4000
        refused(_imu(_packer(None), t_us, force_mavlink1=True), "rx_unsigned")
        hb1 = bytes(_packer(None).heartbeat_encode(2, 12, 0x81, 0, 4, 3).pack(_packer(None), force_mavlink1=True))
        refused(hb1, "rx_unsigned")
        # signed with another key
        t_us += 4000
        refused(_imu(_packer(load_signing_key_text("another key")), t_us), "rx_bad_signature")
        # a genuine signed frame is accepted once; the same bytes again (a replay) are refused, on the same
        # peer and from another address (a new UDP peer: its own parser, the same stream timestamps)
        t_us += 4000
        genuine = _imu(ap.mav, t_us)
        i0 = d.stats.imu_samples
        d._on_rx(peer, genuine)
        assert d.stats.imu_samples == i0 + 1
        refused(genuine, "rx_bad_signature")
        refused(genuine, "rx_bad_signature", udp_peer(d, 14999))
        # a replay of an older genuine frame (captured earlier in the flight)
        early = _imu(ap.mav, t_us + 4000)  # signed now, withheld, then the autopilot moves on
        for _ in range(3):
            d._on_rx(peer, ap.tick())
        refused(early, "rx_bad_signature")
        # a forged frame with the signed flag and a timestamp far in the future, no key: refused, and the
        # autopilot's genuine frames are still accepted after it (the stream is not poisoned)
        forged = bytearray(_imu(ap.mav, t_us + 8000))
        forged[-12:-6] = (2**48 - 1).to_bytes(6, "little")
        forged[-6:] = bytes(random.Random(1).getrandbits(8) for _ in range(6))
        refused(bytes(forged), "rx_bad_signature")
        i0 = d.stats.imu_samples
        for _ in range(5):
            d._on_rx(peer, ap.tick())
        assert d.stats.imu_samples == i0 + 5
        # a new stream (another link id) more than a minute behind our clock
        old = _packer(key, link_id=7, ts=signing_timestamp_now() - 70 * 100_000)
        refused(_imu(old, ap.t_us + 100_000), "rx_bad_signature")
        assert d.stats.handler_errors == 0 and d.stats.imu_samples > imu0
        await shutdown(d)

    logging.getLogger("companion").setLevel(logging.ERROR)
    try:
        asyncio.run(body())
    finally:
        logging.getLogger("companion").setLevel(logging.NOTSET)


def load_signing_key_text(text: str) -> bytes:
    import hashlib

    return hashlib.sha256(text.encode()).digest()


def test_outgoing_signing_timestamp_never_goes_back_across_daemon_restarts(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """Four daemon runs on one timestamp file, the wall clock stepping back an hour before each restart
    (a companion computer without a battery-backed clock); the third run dies without closing (SIGKILL:
    only the periodic save is on disk). Every outgoing frame's timestamp is above every earlier one, and
    the autopilot (its parser kept across the restarts, as a running autopilot keeps its streams) accepts
    them all."""
    key = None
    real = time.time
    offsets = [0.0, -3600.0, -7200.0, -10800.0]
    rx = None
    last = -1
    total = 0

    async def one_run(i: int) -> tuple[list[int], Any]:
        d = make_daemon(*_cfg(tmp_path))
        ap = Autopilot(signing_key=key)
        # the autopilot's own signing clock does not follow the companion's: it keeps the real time (its
        # inbound stream is persisted by the daemon (D3), so a stream an hour behind would be a replay)
        ap.mav.signing.timestamp = signing_mod.signing_timestamp_at(real()) + i
        peer = udp_peer(d, 14550)
        link = await attach(d, ap, peer)
        frames: list[bytes] = []
        orig = link.send_frames

        def capture(fs: list[bytes]) -> None:
            frames.extend(fs)
            orig(fs)

        link.send_frames = capture  # type: ignore[method-assign]
        await follow(d, ap, peer, warm_ticks=200)
        d._send(d._heartbeat())
        return [_signed_ts(f) for f in frames], (d, frames)

    for i, off in enumerate(offsets):
        fake = (lambda o: (lambda: real() + o))(off)
        monkeypatch.setattr(signing_mod.time, "time", fake)
        monkeypatch.setitem(SigningTimestampStore.__init__.__kwdefaults__, "wall_clock_s", fake)
        if key is None:
            (tmp_path / "key").write_text(PASSPHRASE + "\n")
            key = load_signing_key(tmp_path / "key")
            rx = _packer(key, sysid=1, compid=1)  # the autopilot's receiving side
            rx.signing.sign_outgoing = False
            rx.signing.allow_unsigned_callback = lambda _m, _i: False
            rx.robust_parsing = True

        async def run(i: int = i) -> tuple[list[int], Any]:
            ts, (d, frames) = await one_run(i)
            if i == 2:  # killed: the writer's last periodic save is what is on disk
                assert d._ts_store is not None and d._ts_store.flush()
                st = d._ts_store
                with st._cond:
                    st._stop = True
                    st._pending = None
                    st._cond.notify()
                d._ts_store = None
            await shutdown(d)
            return ts, frames

        ts, frames = asyncio.run(run())
        assert ts, "no signed frame sent"
        assert ts == sorted(ts) and len(set(ts)) == len(ts), f"run {i}: timestamps not strictly increasing"
        assert ts[0] > last, f"run {i} started at {ts[0]}, at or below the previous run's {last}"
        last = ts[-1]
        assert rx is not None
        for f in frames:
            rx.parse_buffer(f)
        total += len(frames)
    # the autopilot accepted every frame of every run: none looked replayed or stale
    assert rx is not None and rx.signing.goodsig_count == total
    assert rx.signing.badsig_count == 0 and rx.signing.reject_count == 0
    stored = int((tmp_path / "signing.ts").read_text().split()[0])
    assert stored > last
