"""D2 and D3 of docs/RELIABILITY.md: the per-reboot log line is rate-limited (all reboots counted), and the
last accepted inbound signing timestamp per stream is persisted with the outgoing one, so a frame captured
before a daemon restart and replayed after it is refused."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

import pytest

from companion.config.vehicle import load_vehicle
from companion.io.decode import REBOOT_LOG_EVERY, REBOOT_LOG_FIRST, DecoderConfig, MavlinkDecoder
from companion.link._mav import MAVLink
from companion.link.signing import SigningTimestampStore, load_signing_key, signing_timestamp_now
from tests.reliability.harness import Autopilot, attach, follow, make_daemon, shutdown, udp_peer
from tests.reliability.test_signing import PASSPHRASE, _cfg, _imu


# ------------------------------------------------------------------------------------------------- D2
def test_reboot_log_lines_are_rate_limited_and_every_reboot_is_counted(caplog: pytest.LogCaptureFixture) -> None:
    ap = Autopilot()
    rx = MAVLink(None)
    dec = MavlinkDecoder(DecoderConfig(load_vehicle("paper-quad")))
    dec.decode(rx.decode(bytearray(ap.heartbeat())))
    assert dec.source == (1, 1)
    m = ap.mav
    n_reboots = 2 * REBOOT_LOG_EVERY + 5

    def att(t_ms: int) -> None:
        dec.decode(rx.decode(bytearray(ap.frame(m.attitude_quaternion_encode(t_ms, 1.0, 0, 0, 0, 0, 0, 0)))))

    with caplog.at_level(logging.WARNING, logger="companion.io.decode"):
        for _ in range(n_reboots):
            att(100_000)  # the clock far ahead ...
            for k in range(3):  # ... then three samples on a restarted clock: a declared reboot
                att(1_000 + k)
    assert dec.counters.reboots == n_reboots
    lines = [r for r in caplog.records if "reboot" in r.getMessage()]
    assert len(lines) == REBOOT_LOG_FIRST + n_reboots // REBOOT_LOG_EVERY, len(lines)
    assert f"{2 * REBOOT_LOG_EVERY} so far" in lines[-1].getMessage()


# ------------------------------------------------------------------------------------------------- D3
def test_inbound_stream_timestamps_are_saved_and_loaded(tmp_path: Path) -> None:
    path = tmp_path / "ts"
    store = SigningTimestampStore(path)
    store.start()
    store.rx_streams[(0, 1, 1)] = 123_456
    store.rx_streams[(3, 42, 190)] = 789
    store.close()
    lines = path.read_text().splitlines()
    assert int(lines[0]) == store.latest + 1 and sorted(lines[1:]) == ["rx 0 1 1 123456", "rx 3 42 190 789"]
    # a line that is not understood is skipped (warned), the rest kept; the outgoing mark still read
    path.write_text("\n".join([lines[0], "rx 0 1 1 123456", "rx 1 2", "rx 0 999 1 5", "junk", ""]))
    again = SigningTimestampStore(path)
    try:
        assert again.stored == int(lines[0]) and again.rx_streams == {(0, 1, 1): 123_456}
    finally:
        again.close()


def test_a_frame_captured_before_a_daemon_restart_is_refused_after_it(tmp_path: Path) -> None:
    (tmp_path / "key").write_text(PASSPHRASE + "\n")
    key = load_signing_key(tmp_path / "key")
    ap = Autopilot(signing_key=key)
    captured: list[bytes] = []

    async def first_run() -> None:
        d = make_daemon(*_cfg(tmp_path))
        peer = udp_peer(d, 14550)
        await attach(d, ap, peer)
        await follow(d, ap, peer, warm_ticks=50)
        # GIVEN genuine frames the daemon accepted (and an eavesdropper captured)
        for _ in range(3):
            ap.t_us += 4000
            f = _imu(ap.mav, ap.t_us)
            i0 = d.stats.imu_samples
            d._on_rx(peer, f)
            assert d.stats.imu_samples == i0 + 1
            captured.append(f)
        await shutdown(d)  # a clean stop: the store's close() writes the exact marks

    async def second_run() -> None:
        d = make_daemon(*_cfg(tmp_path))
        assert d._ts_store is not None and d._ts_store.rx_streams.get((0, 1, 1), 0) >= max(
            int.from_bytes(f[-12:-6], "little") for f in captured)
        peer = udp_peer(d, 14551)  # the replay comes from anywhere
        await attach(d, ap, peer)
        # WHEN the captured frames are replayed to the restarted daemon (each well within a minute of its clock)
        assert int.from_bytes(captured[0][-12:-6], "little") > signing_timestamp_now() - 60 * 100_000
        bad0 = d.counters.rx_bad_signature
        for f in captured:
            d._on_rx(peer, f)
        # THEN each is refused as a replay; the autopilot's own new frames are accepted
        assert d.counters.rx_bad_signature == bad0 + len(captured)
        assert d.counters.rx_frames == 0
        await follow(d, ap, peer, warm_ticks=20)
        assert d.stats.imu_samples == 20
        await shutdown(d)

    logging.getLogger("companion").setLevel(logging.ERROR)
    try:
        asyncio.run(first_run())
        asyncio.run(second_run())
    finally:
        logging.getLogger("companion").setLevel(logging.NOTSET)
