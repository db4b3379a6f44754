"""Bad link input against the daemon (in this process, a real Daemon on a real UDP socket) with the
simulator in its own process: garbage, a second system, the link dropping and coming back, the
autopilot rebooting (its clock going back). The daemon keeps running, says what happened, and no
setpoint leaves that was built from stale data."""

from __future__ import annotations

import asyncio
import random
import time
from pathlib import Path
from typing import Any

import pytest

from companion.config.service import load_service_config
from companion.runtime.app import Daemon
from tests.integration.daemon_support import CONFIG, Watcher, is_, start_daemon, stop_daemon
from tests.integration.sim_mavlink_support import SimProcess, mav

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180),
              # one live flight at a time: sim + daemon in real time are timing-sensitive on a 2-core machine
              pytest.mark.xdist_group("live-daemon")]

class Injector(asyncio.DatagramProtocol):
    """A hostile peer on the daemon's UDP port."""

    def __init__(self, sysid: int, compid: int = 1) -> None:
        self.mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.transport: asyncio.DatagramTransport | None = None

    async def open(self, port: int) -> Injector:
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, remote_addr=("127.0.0.1", port))
        return self

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def send(self, data: bytes) -> None:
        assert self.transport is not None
        self.transport.sendto(data)

    def frame(self, msg: Any) -> bytes:
        return bytes(msg.pack(self.mav))

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


def test_garbage_and_a_second_system_are_counted_and_ignored(tmp_path: Path) -> None:
    async def body() -> None:
        d, w, task, port = await start_daemon(tmp_path)
        sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{port}", scenario="hover",
                         extra=["--duration", "30"])
        inj = await Injector(sysid=2).open(port)
        try:
            async with sim:
                await w.wait(is_("link", what="autopilot_found"), 60.0)
                await asyncio.sleep(0.5)  # streams configured and flowing (the rate check needs a window)
                imu0 = d.stats.imu_samples
                rng = random.Random(7)
                m = inj.mav
                good = inj.frame(m.highres_imu_encode(10_000_000, float("nan"), 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                                      20.0, 0x3F, 0))
                hb2 = inj.frame(m.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0x81, 0, 4, 3))
                for i in range(2000):
                    kind = i % 5
                    if kind == 0:
                        inj.send(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))
                    elif kind == 1:
                        b = bytearray(good)
                        b[rng.randrange(10, len(b))] ^= 0xFF  # a CRC failure
                        inj.send(bytes(b))
                    elif kind == 2:
                        inj.send(good[: rng.randint(1, len(good) - 1)])  # truncated
                    elif kind == 3:
                        inj.send(hb2 + good)  # another autopilot, with a NaN IMU
                    else:
                        inj.send(good + bytes(rng.getrandbits(8) for _ in range(20)) + hb2)
                    if i % 100 == 0:
                        await asyncio.sleep(0.01)
                await asyncio.sleep(1.0)
                # THEN the followed autopilot is still system 1, its IMU keeps flowing at the requested rate
                assert d.target == (1, 1)
                assert d.stats.imu_samples - imu0 > 300
                assert d.measured_hz.get("HIGHRES_IMU", 0.0) > 200.0
                c = d.counters
                assert c.rx_bad_crc > 0 and c.rx_junk + c.rx_truncated + c.rx_malformed > 0
                assert d.decoder.counters.other_system > 0
                rejected = {k: v for k, v in d.decoder.counters.as_dict().items() if k.startswith("rejected.")}
                assert "rejected.HIGHRES_IMU.non_finite" not in rejected, rejected  # system 2's NaN was never decoded
                assert d.stats.handler_errors == 0 and d.stats.unsafe_setpoints == 0
                assert w.of("fault", fault="autopilot_reboot") == []
                assert len(w.setpoints) > 50 and w.stale_sends == 0, w.of("fault")
        finally:
            inj.close()
            rc = await stop_daemon(d, task)
        assert rc == 0

    asyncio.run(body())


def test_link_drop_reboot_and_return(tmp_path: Path) -> None:
    async def body() -> None:
        d, w, task, port = await start_daemon(tmp_path)
        try:
            # GIVEN an autopilot that flies for 3 s and goes away (the link drops: nothing arrives any more)
            sim_a = SimProcess(tmp_path / "sim_a.log", mavlink=f"udpout:127.0.0.1:{port}", scenario="hover",
                               extra=["--duration", "3"])
            async with sim_a:
                await w.wait(is_("link", what="autopilot_found"), 60.0)
                assert await sim_a.wait(30.0) == 0
            n_sp = len(w.setpoints)
            # THEN the daemon says so: stale input within the timeout, then the autopilot is lost
            await w.wait(is_("fault", fault="stale_input"), 2.0)
            await w.wait(is_("link", what="autopilot_lost"), 5.0)
            assert len(w.setpoints) == n_sp  # nothing sent on stale data
            # WHEN it comes back rebooted (a new process: its clock starts again at zero)
            sim_b = SimProcess(tmp_path / "sim_b.log", mavlink=f"udpout:127.0.0.1:{port}", scenario="hover",
                               extra=["--duration", "4"])
            async with sim_b:
                await w.wait(is_("fault", fault="autopilot_reboot"), 60.0)
                found = [e for e in w.events if e.get("what") == "autopilot_found"]
                await w.wait(lambda e: e.get("what") == "autopilot_found" and e not in found[:1], 10.0)
                imu0 = d.stats.imu_samples
                assert await sim_b.wait(30.0) == 0
            # THEN data flowed again after the reboot, setpoints resumed, every one built on fresh data
            assert d.stats.imu_samples - imu0 > 200
            assert len(w.setpoints) > n_sp
            assert w.stale_sends == 0
            assert d.stats.reboots >= 1 and d.pipeline.resets >= 1
            assert d.stats.handler_errors == 0
            assert not task.done()  # still running
        finally:
            rc = await stop_daemon(d, task)
        assert rc == 0

    asyncio.run(body())



def free_tcp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_tcp_link_reconnects_after_the_autopilot_restarts(tmp_path: Path) -> None:
    async def body() -> None:
        port = free_tcp_port()
        # GIVEN an autopilot serving TCP (as a flight controller on Ethernet or mavlink-router does)
        sim_a = SimProcess(tmp_path / "sim_a.log", mavlink=f"tcpin:127.0.0.1:{port}", scenario="hover",
                           extra=["--duration", "30"])
        async with sim_a:
            cfg = load_service_config(CONFIG, [f"link.url=\"tcp:127.0.0.1:{port}\"", "control.reaction=\"stop\"",
                                               "link.reconnect_backoff_initial_s=0.2",
                                               "link.reconnect_backoff_max_s=1.0"])
            w = Watcher()
            d = Daemon(cfg, on_setpoint=w.on_setpoint, on_event=w.on_event)
            w.daemon = d
            task = asyncio.create_task(d.run(), name="daemon-under-test")
            try:
                await w.wait(is_("link", what="autopilot_found"), 30.0)
                # WHEN the autopilot goes away: the TCP connection closes
                assert await sim_a.stop() == 0
                await w.wait(is_("link", what="link_lost"), 15.0)
                # AND comes back on the same port
                sim_b = SimProcess(tmp_path / "sim_b.log", mavlink=f"tcpin:127.0.0.1:{port}", scenario="hover",
                                   extra=["--duration", "30"])
                async with sim_b:
                    # THEN the daemon reconnects by itself and follows the autopilot again
                    await w.wait(lambda e: len(w.of("link", what="link_up")) >= 2, 60.0)
                    # found again (its clock may or may not be behind the first one's: a reboot is not asserted)
                    await w.wait(lambda e: len(w.of("link", what="autopilot_found")) >= 2, 60.0)
                    imu0 = d.stats.imu_samples
                    await asyncio.sleep(2.0)  # data keeps flowing on the new connection
                    assert d.stats.imu_samples - imu0 >= 250
                    assert d.stats.link_opens >= 2 and d.stats.link_losses >= 1
                    assert w.stale_sends == 0
            finally:
                rc = await stop_daemon(d, task)
            assert rc == 0

    asyncio.run(body())


def test_shutdown_during_a_reflex_hands_control_back_within_2_s(tmp_path: Path) -> None:
    async def body() -> None:
        d, w, task, port = await start_daemon(tmp_path, "control.after_reflex=\"hold\"",
                                              "control.settle_time_s=30.0")  # the reflex never ends by itself
        sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{port}", scenario="wall",
                         extra=["--duration", "12"])
        async with sim:
            await w.wait(is_("reflex"), 60.0)
            await w.wait(lambda e: e.get("type") == "mode_change" and e.get("new_mode") == "offboard", 5.0)
            # WHEN the daemon is asked to stop while it flies the reflex
            t0 = time.monotonic()
            d.request_stop()
            async with asyncio.timeout(5.0):
                rc = await task
            stop_s = time.monotonic() - t0
            # THEN it exits 0 within 2 s, having handed control back to the autopilot's hold
            assert rc == 0 and stop_s < 2.0, stop_s
            assert d.authority.value == "autopilot"
            assert await sim.stop() == 0
        log = (tmp_path / "sim.log").read_text()
        assert "mode offboard -> hold" in log

    asyncio.run(body())


@pytest.mark.parametrize("same_key", [True, False])
def test_signed_link(tmp_path: Path, same_key: bool) -> None:
    async def body() -> None:
        (tmp_path / "sim.key").write_text("correct horse battery staple\n")
        (tmp_path / "daemon.key").write_text("correct horse battery staple\n" if same_key else "another key\n")
        ts = tmp_path / "signing.ts"
        d, w, task, port = await start_daemon(tmp_path, f"link.signing_key_file=\"{tmp_path / 'daemon.key'}\"",
                                              f"link.signing_timestamp_file=\"{ts}\"")
        sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{port}", scenario="hover",
                         extra=["--duration", "30", "--signing-key", str(tmp_path / "sim.key")])
        try:
            async with sim:
                if same_key:
                    # THEN signed both ways: the autopilot is found and acknowledges the signed stream requests
                    await w.wait(is_("link", what="autopilot_found"), 60.0)
                    await asyncio.sleep(1.0)
                    assert d.encoder is not None and d.stats.command_failures == 0
                    assert d.measured_hz.get("HIGHRES_IMU", 0.0) > 200.0 or d.stats.imu_samples > 200
                else:
                    # THEN nothing of the autopilot's is accepted: no autopilot, every frame counted as badly signed
                    await asyncio.sleep(3.0)
                    assert d.target is None and d.stats.imu_samples == 0
                    assert d.counters.rx_bad_signature > 100
        finally:
            rc = await stop_daemon(d, task)
        assert rc == 0
        if same_key:
            assert ts.exists() and int(ts.read_text().split()[0]) > 0

    asyncio.run(body())
