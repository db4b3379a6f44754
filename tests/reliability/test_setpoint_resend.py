"""The setpoint timer re-sends the last setpoint only when no fresh one is due soon: no copy 0-2 ms before each
fresh setpoint of a 250 Hz IMU (whose ticks are 8 or 12 ms apart at a 100 Hz control rate), but a slow IMU's
stream is still filled in by the timer (companion/runtime/app.py, RESEND_SLACK_IMU_PERIODS)."""

from __future__ import annotations

import asyncio
import time

import pytest

from tests.reliability.harness import Autopilot, attach, follow, make_daemon, shutdown, udp_peer

pytestmark = pytest.mark.timeout(60)

STREAM_S = 2.0


async def _fly(imu_every: int) -> tuple[int, int]:
    """A hover stream in real time with the HIGHRES_IMU of every ``imu_every``-th 4 ms frame; the daemon's
    setpoint timer running. Returns (fresh setpoints, re-sent copies) over the stream."""
    d = make_daemon(f"streams.imu_hz={250 / imu_every:g}")
    ap = Autopilot()
    peer = udp_peer(d, 14550)
    await attach(d, ap, peer)
    await follow(d, ap, peer, warm_ticks=0)
    timer = asyncio.create_task(d._setpoint_task())
    t0, v0 = time.monotonic(), ap.t_us
    sent0, resent0 = d.stats.setpoints_sent, d.stats.setpoints_resent
    k = 0
    while (now := time.monotonic()) - t0 < STREAM_S:
        while (ap.t_us - v0) * 1e-6 < now - t0:
            frame = ap.tick()
            k += 1
            if k % imu_every == 0:
                d._on_rx(peer, frame)
            else:  # the datagram without its first frame, the HIGHRES_IMU (MAVLink 2: 12 + payload + 2 bytes)
                d._on_rx(peer, frame[12 + frame[1]:])
        await asyncio.sleep(0.002)
    timer.cancel()
    await shutdown(d)
    return d.stats.setpoints_sent - sent0, d.stats.setpoints_resent - resent0


def test_no_copies_just_before_fresh_setpoints_at_250_hz() -> None:
    sent, resent = asyncio.run(_fly(1))
    assert sent >= 0.8 * STREAM_S * 100
    assert resent <= 0.06 * sent, (sent, resent)  # 13-22 % of them before (this feed: 2-4 %)


def test_a_slow_imu_stream_is_still_filled_to_the_timer_rate() -> None:
    # GIVEN a 50 Hz IMU: a tick every 20 ms, the timer at 100 Hz
    sent, resent = asyncio.run(_fly(5))
    # THEN the timer fills in between them (a copy unless the fresh one is due within 5 ms: 75-100 Hz in all)
    assert sent >= 0.8 * STREAM_S * 50
    assert resent >= 0.3 * sent, (sent, resent)
