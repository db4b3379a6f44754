"""The input-lag watchdog judges each IMU sample against the stream's pace (wall s per vehicle s): a daemon
started before its autopilot's stream, whose vehicle clock is already well past zero, measures that pace from
the samples and does not inhibit itself (it did: the pace was measured from the decoder's 0.0 before the first
sample, 0.1 instead of 1, and every later sample looked late)."""

from __future__ import annotations

import asyncio
import time

import pytest

from tests.reliability.harness import Autopilot, attach, follow, make_daemon, shutdown, udp_peer

pytestmark = pytest.mark.timeout(60)

STREAM_S = 3.0  # of real-time stream: the pace is measured over windows of >= 1 s of vehicle time
WATCHDOG_PERIOD_S = 0.5  # as the watchdog task calls _update_pace


def test_a_stream_that_starts_late_in_vehicle_time_is_not_judged_late() -> None:
    async def body() -> None:
        d = make_daemon()
        ap = Autopilot()  # its vehicle clock starts at 10 s
        peer = udp_peer(d, 14550)
        await attach(d, ap, peer)
        # GIVEN the daemon running for a while before the autopilot's stream begins (its watchdog included)
        d._update_pace()
        await asyncio.sleep(0.3)
        d._update_pace()
        # WHEN the stream arrives in real time for STREAM_S
        await follow(d, ap, peer, warm_ticks=0)
        t0 = time.monotonic()
        t_vehicle0 = ap.t_us
        next_watchdog = t0
        while (now := time.monotonic()) - t0 < STREAM_S:
            while (ap.t_us - t_vehicle0) * 1e-6 < now - t0:  # the samples due by now (a late wake-up catches up)
                d._on_rx(peer, ap.tick())
            if now >= next_watchdog:
                next_watchdog += WATCHDOG_PERIOD_S
                d._update_pace()
            await asyncio.sleep(0.004)
        await shutdown(d)
        # THEN the pace is real time, no sample was judged late, and the hold-here stream ran throughout
        faults = [e for e in d.events if e.get("type") == "fault"]
        assert d._pace == pytest.approx(1.0, rel=0.1), d._pace
        assert [e for e in faults if e["fault"] == "stale_input"] == [], faults
        assert d.stats.stale_inhibits == 0
        assert d.stats.setpoints_sent >= 0.8 * STREAM_S * 100

    asyncio.run(body())
