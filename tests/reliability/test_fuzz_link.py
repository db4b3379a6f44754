"""MAVLink fuzz against the daemon's receive path (docs/RELIABILITY.md, "Link fuzz").

Most frames go straight into ``Daemon._on_rx`` (the path the UDP link's datagram callback takes),
as datagrams of the followed autopilot's own UDP peer and of a second, byte-stream peer (TCP /
serial framing: the parser keeps its state across reads). Interleaved: the autopilot's real
streams (a hover at 250 Hz), so the pipeline, the driver and the setpoint encoder run under fuzz.

Checked: nothing escapes ``_on_rx`` and no handler fails; the next valid datagram after any fuzzed
one is decoded (a byte stream resynchronises within a bounded number of frames); the followed
autopilot stays the one its real HEARTBEAT established, and with none followed, fuzz that holds no
well-formed autopilot HEARTBEAT never creates one; memory stays bounded; the per-datagram handling
time (p99 asserted, max recorded); every setpoint sent during the fuzz is finite and inside the
tilt envelope. A smaller share goes over a real UDP socket to a running daemon flying the simulator
(test_fuzz_over_udp_against_a_running_daemon).
"""

from __future__ import annotations

import asyncio
import gc
import heapq
import json
import logging
import math
import os
import time
import tracemalloc
from pathlib import Path
from typing import Any

import pytest

from companion.link._mav import MAVLink, mav
from tests.reliability.harness import Autopilot, attach, follow, make_daemon, shutdown, tilt_deg, udp_peer
from tests.reliability.mavfuzz import KNOWN_BAD, Fuzzer

pytestmark = pytest.mark.timeout(900)

P99_BOUND_MS = 1.0  # the 1 ms, asserted on the 99th percentile (a shared 2-core machine: max recorded)

RESULTS = Path(os.environ.get("COMPANION_RELIABILITY_OUT", "")) if os.environ.get("COMPANION_RELIABILITY_OUT") else None


class CountingHandler(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.n = 0

    def emit(self, record: logging.LogRecord) -> None:
        self.n += 1


def _pct(xs: list[int], q: float) -> float:
    return xs[min(len(xs) - 1, int(q * len(xs)))] / 1e6 if xs else 0.0


def _record(name: str, d: dict[str, Any]) -> None:
    """Measured figures: printed (pytest -s) and, with COMPANION_RELIABILITY_OUT=dir, written as JSON."""
    print(f"\n[{name}] " + json.dumps(d, sort_keys=True))
    if RESULTS is not None:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / f"{name}.json").write_text(json.dumps(d, indent=1, sort_keys=True) + "\n")


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _quiet() -> tuple[logging.Logger, int, CountingHandler]:
    """The companion's log lines under fuzz are counted, not formatted (pytest would keep them all)."""
    lg = logging.getLogger("companion")
    h = CountingHandler()
    lg.addHandler(h)
    level = lg.level
    lg.setLevel(logging.WARNING)
    lg.propagate = False
    return lg, level, h


def _unquiet(lg: logging.Logger, level: int, h: CountingHandler) -> None:
    lg.removeHandler(h)
    lg.setLevel(level)
    lg.propagate = True


def test_known_parser_crash_inputs_are_dropped_and_the_next_frame_decodes() -> None:
    """Each reported byte string, then valid frames, on a datagram peer (the next datagram decodes) and
    on a byte-stream peer (every valid frame after it decodes, none lost)."""

    async def body() -> None:
        d = make_daemon()
        ap = Autopilot()
        dg = udp_peer(d, 14550)
        st = udp_peer(d, 14551, datagram=False)
        await attach(d, ap, dg)
        await follow(d, ap, dg, warm_ticks=50)
        probes = ProbeCounter(d)
        pm = MAVLink(None, srcSystem=1, srcComponent=1)
        one = bytes(pm.ping_encode(PROBE_T_US, 0, 0, 0).pack(pm))
        for name, b in KNOWN_BAD:
            n0 = probes.of(dg)
            d._on_rx(dg, b)
            d._on_rx(dg, one)
            assert probes.of(dg) == n0 + 1, f"{name}: the next datagram was not decoded"
            n0 = probes.of(st)
            d._on_rx(st, b)
            for _ in range(24):  # 624 bytes: more than any false start can hold
                d._on_rx(st, one)
            # a valid frame with the signed flag owns the 13 bytes after it (its signature block): one frame lost
            lost_ok = 1 if name == "signed flag, no signature" else 0
            assert probes.of(st) == n0 + 24 - lost_ok, f"{name}: {n0 + 24 - probes.of(st)} frames lost on a stream"
        assert d.stats.handler_errors == 0
        assert d.target == (1, 1)
        await shutdown(d)

    asyncio.run(body())


PROBE_T_US = 0x5EED_0000_0000  # PING.time_usec of the resync probes (the fuzz corpus never uses it)


class ProbeCounter:
    """Wraps the daemon's codec.decode: counts the resync probes decoded, per peer."""

    def __init__(self, d: Any) -> None:
        self.n: dict[str, int] = {}
        self._decode = d.codec.decode
        d.codec.decode = self

    def __call__(self, parser: Any, data: bytes, datagram: bool) -> list[Any]:
        out = self._decode(parser, data, datagram)
        for m in out:
            if m.get_msgId() == mav.MAVLINK_MSG_ID_PING and m.time_usec == PROBE_T_US:
                self.n[str(id(parser))] = self.n.get(str(id(parser)), 0) + 1
        return out

    def of(self, peer: Any) -> int:
        return self.n.get(str(id(peer.parser)), 0)


def _fuzz_run(n_frames: int, seed: int) -> dict[str, Any]:
    async def body() -> dict[str, Any]:
        d = make_daemon()
        ap = Autopilot()
        ap_peer = udp_peer(d, 14550)  # the autopilot's UDP source (its datagrams, and fuzz from the same address)
        stream = udp_peer(d, 14560, datagram=False)  # a byte stream (TCP / serial framing)
        link = await attach(d, ap, ap_peer)
        await follow(d, ap, ap_peer)
        # the same receive path on clean data first: the machine's own figure to compare with
        lat_clean: list[int] = []
        pc = time.perf_counter_ns
        for _ in range(2000):
            t0 = pc()
            d._on_rx(ap_peer, ap.tick())
            lat_clean.append(pc() - t0)
        probes = ProbeCounter(d)
        pm = MAVLink(None, srcSystem=1, srcComponent=1)

        def probe(n: int) -> bytes:
            return b"".join(bytes(pm.ping_encode(PROBE_T_US, i, 0, 0).pack(pm)) for i in range(n))

        one_probe, stream_probes = probe(1), probe(12)  # 12 probes: 312 bytes, more than the longest frame
        found0 = sum(1 for e in d.events if e.get("what") == "autopilot_found")
        fz = Fuzzer(seed)
        lat_fuzz: list[int] = []
        lat_valid: list[int] = []
        dgram_resync_fail = 0
        stream_sent = 0
        stream_lag_max = 0
        frames = datagrams = 0
        slowest: list[tuple[int, int, bytes, bool]] = [(0, -i, b"", False) for i in range(5)]
        rss0 = _rss_mb()
        mem_samples: list[tuple[int, float]] = []
        t_start = time.perf_counter()
        gc.collect()
        while frames < n_frames:
            data, k = fz.datagram()
            frames += k
            datagrams += 1
            on_stream = datagrams % 5 == 0
            peer = stream if on_stream else ap_peer
            t0 = pc()
            d._on_rx(peer, data)
            dt_ns = pc() - t0
            lat_fuzz.append(dt_ns)
            if dt_ns > slowest[0][0]:
                heapq.heapreplace(slowest, (dt_ns, datagrams, data, on_stream))
            # resync: the next valid frame is decoded (a datagram at once; a byte stream: no probe ever lost,
            # some held while a false frame start waits for the bytes its length field announced)
            if on_stream:
                d._on_rx(stream, stream_probes)
                stream_sent += 12
                stream_lag_max = max(stream_lag_max, stream_sent - probes.of(stream))
            else:
                n0 = probes.of(ap_peer)
                d._on_rx(ap_peer, one_probe)
                if probes.of(ap_peer) != n0 + 1:
                    dgram_resync_fail += 1
            if datagrams % 10 == 0:  # the autopilot's streams keep flowing (250 Hz of vehicle time per 10)
                t0 = pc()
                d._on_rx(ap_peer, ap.tick())
                lat_valid.append(pc() - t0)
            if datagrams % 500 == 0:
                await asyncio.sleep(0)  # the daemon's tasks (stream configuration after a "reboot") run
            if datagrams % 20000 == 0:
                mem_samples.append((frames, round(_rss_mb(), 1)))
        wall_s = time.perf_counter() - t_start
        for _ in range(8):  # flush whatever false starts still hold (each waits for at most ~280 bytes)
            d._on_rx(stream, stream_probes)
            stream_sent += 12
        stream_lost = stream_sent - probes.of(stream)
        events_total = d.stats.events
        # memory: tracemalloc over three more windows of fuzz on the same daemon (the event history,
        # checked on its own below, is emptied at each snapshot); the last window must not add memory
        tracemalloc.start()
        snaps = []
        for _w in range(3):
            for i in range(4000):
                data, _k = fz.datagram()
                d._on_rx(stream if i % 5 == 0 else ap_peer, data)
                if i % 10 == 0:
                    d._on_rx(ap_peer, ap.tick())
            await asyncio.sleep(0)
            d.events.clear()
            gc.collect()
            snaps.append(tracemalloc.get_traced_memory()[0])
        tracemalloc.stop()
        # the slowest datagrams, sent again on their own (same peer kind, five times): is it the input or the machine?
        retimed = []
        for dt_ns, _i, data, on_st in sorted(slowest, reverse=True):
            if not data:
                continue
            again = []
            for _ in range(5):
                t0 = pc()
                d._on_rx(stream if on_st else ap_peer, data)
                again.append(pc() - t0)
            retimed.append({"ms": round(dt_ns / 1e6, 3), "again_max_ms": round(max(again) / 1e6, 3),
                            "bytes": len(data), "head": data[:10].hex()})
        # after the fuzz: clean data flows, setpoints are built and sent again
        sp0 = len(link.setpoint_frames)
        imu0 = d.stats.imu_samples
        for _ in range(500):
            d._on_rx(ap_peer, ap.tick())
        await asyncio.sleep(0)
        sps = link.setpoints()
        bad_sp = [m for m in sps if not all(math.isfinite(v) for v in (*m.q, m.thrust, m.body_roll_rate,
                                                                         m.body_pitch_rate, m.body_yaw_rate))]
        tilts = [tilt_deg(tuple(m.q)) for m in sps if m.type_mask == 0b0000_0111]
        lat_fuzz.sort()
        lat_valid.sort()
        lat_clean.sort()

        def stats(xs: list[int]) -> dict[str, float]:
            return {"p50": round(_pct(xs, 0.5), 4), "p99": round(_pct(xs, 0.99), 4),
                    "p999": round(_pct(xs, 0.999), 4), "max": round(xs[-1] / 1e6, 3)}

        res = {
            "frames": frames, "datagrams": datagrams, "wall_s": round(wall_s, 1),
            "fuzz_kinds": dict(sorted(fz.counts.items())),
            "fuzz_handling_ms": stats(lat_fuzz), "valid_tick_handling_ms": stats(lat_valid),
            "clean_tick_handling_ms": stats(lat_clean),
            "fuzz_over_1ms": sum(1 for x in lat_fuzz if x > 1_000_000), "slowest_datagrams": retimed,
            "datagram_resync_failures": dgram_resync_fail,
            "stream_probes_sent": stream_sent, "stream_probes_lost": stream_lost,
            "stream_probes_behind_max": stream_lag_max,
            "rss_mb_start": round(rss0, 1), "rss_mb_samples": mem_samples,
            "traced_bytes_after_windows": snaps, "events_during_fuzz": events_total,
            "reboots_declared": d.stats.reboots,
            "handler_errors": d.stats.handler_errors, "link_drops": d.counters.drops(),
            "rx_frames_valid": d.counters.rx_frames,
            "target": list(d.target) if d.target else None,
            "autopilot_found_events": found0 + sum(1 for e in d.events if e.get("what") == "autopilot_found"),
            "setpoints_during_fuzz": len(sps), "setpoints_after": len(link.setpoint_frames) - sp0,
            "imu_after": d.stats.imu_samples - imu0, "non_finite_setpoints": len(bad_sp),
            "max_tilt_deg": round(max(tilts), 3) if tilts else None,
            "tilt_limit_deg": d.params.envelope.tilt_max_deg,
            "parser_buffer_bytes": max(ap_peer.parser.buf_len(), stream.parser.buf_len()),
        }
        await shutdown(d)
        return res

    lg, level, h = _quiet()
    try:
        res = asyncio.run(body())
    finally:
        _unquiet(lg, level, h)
    res["log_warnings"] = h.n
    return res


def test_fuzz_the_receive_path(fuzz_frames: int) -> None:
    r = _fuzz_run(fuzz_frames, seed=12)
    _record("fuzz_direct", r)
    # no crash: nothing escaped _on_rx (the run finished) and no message handler failed
    assert r["frames"] >= fuzz_frames
    assert r["handler_errors"] == 0
    # resync: every datagram after a fuzzed one decoded; on a byte stream no valid frame is lost except
    # to a valid frame with the signed flag (its 13-byte signature block is, by the framing, the next bytes)
    assert r["datagram_resync_failures"] == 0
    assert r["stream_probes_lost"] <= r["fuzz_kinds"].get("signed_flag_valid", 0), r["stream_probes_lost"]
    # the followed autopilot is still the one its real HEARTBEAT established, found once
    assert r["target"] == [1, 1] and r["autopilot_found_events"] == 1
    # bounded memory: the parsers hold no backlog; the last window of fuzz adds no memory (allocator noise
    # and the decoder's per-reason counters aside: 256 kB)
    assert r["parser_buffer_bytes"] <= 280  # at most one pending frame (10 + 255 + 2 + 13 bytes)
    s = r["traced_bytes_after_windows"]
    assert s[2] - s[1] < 256_000, s
    # handling time per datagram (the loop is stalled for as long): p99 under 1 ms; on a machine so loaded
    # that the autopilot's clean stream on the same path is itself slower than that, no slower than it
    p99 = r["fuzz_handling_ms"]["p99"]
    machine = max(r["clean_tick_handling_ms"]["p99"], r["valid_tick_handling_ms"]["p99"])
    assert p99 < P99_BOUND_MS or (machine >= P99_BOUND_MS and p99 <= machine), (r["fuzz_handling_ms"], machine)
    # nothing unsafe was sent, and after the fuzz the daemon flies on clean data
    assert r["non_finite_setpoints"] == 0
    assert r["max_tilt_deg"] is None or r["max_tilt_deg"] <= r["tilt_limit_deg"] + 1e-3
    assert r["imu_after"] == 500 and r["setpoints_after"] > 0


EVENT_HISTORY_BOUND = 10_000


def test_the_event_history_is_bounded_under_fuzz() -> None:
    async def body() -> int:
        d = make_daemon()
        ap = Autopilot()
        peer = udp_peer(d, 14550)
        await attach(d, ap, peer)
        await follow(d, ap, peer, warm_ticks=20)
        base = ap.heartbeat()
        other = Autopilot().heartbeat(armed=False)
        for i in range(EVENT_HISTORY_BOUND + 2000):  # a mode change per frame: valid HEARTBEATs, armed / not
            d._on_rx(peer, base if i % 2 else other)
        n = len(d.events)
        await shutdown(d)
        return n

    lg, level, h = _quiet()
    try:
        n = asyncio.run(body())
    finally:
        _unquiet(lg, level, h)
    assert n <= EVENT_HISTORY_BOUND, n


def test_fuzz_alone_never_creates_an_autopilot() -> None:
    """With no autopilot followed, fuzz holding no well-formed autopilot HEARTBEAT (checked frame by
    frame with a reference parser) leaves the daemon without one: no target, no sample decoded,
    no setpoint, no event but its own."""

    async def body() -> dict[str, Any]:
        d = make_daemon()
        ap = Autopilot()
        peer = udp_peer(d, 14550)
        link = await attach(d, ap, peer)
        ref = MAVLink(None, srcSystem=255, srcComponent=0)
        ref.robust_parsing = True
        fz = Fuzzer(99, allow_autopilot_heartbeats=False)
        dropped = sent = 0
        while sent < 30_000:
            data, _ = fz.datagram()
            ref.buf, ref.buf_index = bytearray(), 0
            ref.expected_length = mav.HEADER_LEN_V1 + 2
            msgs = ref.parse_buffer(data) or []
            # what the decoder would follow: compid 1, autopilot PX4 or ArduPilot, not a GCS / onboard computer
            if any(m.get_msgId() == 0 and m.get_srcComponent() == 1 and m.autopilot in (3, 12)
                   and m.type not in (6, 18) for m in msgs):
                dropped += 1
                continue
            d._on_rx(peer, data)
            sent += 1
            if sent % 500 == 0:
                await asyncio.sleep(0)
        res = {"sent": sent, "dropped_as_autopilot_heartbeats": dropped, "target": d.target,
               "source": d.decoder.source, "imu": d.stats.imu_samples, "sent_by_daemon": dict(link.sent),
               "events": [e.get("type") for e in d.events], "awaiting": d.decoder.counters.awaiting_autopilot,
               "handler_errors": d.stats.handler_errors}
        await shutdown(d)
        return res

    lg, level, h = _quiet()
    try:
        r = asyncio.run(body())
    finally:
        _unquiet(lg, level, h)
    _record("fuzz_no_phantom", r)
    assert r["target"] is None and r["source"] is None
    assert r["imu"] == 0 and r["sent_by_daemon"] == {} and r["events"] == []
    assert r["awaiting"] > 0  # valid frames did arrive, and waited for an autopilot
    assert r["handler_errors"] == 0


UDP_DATAGRAMS = 10_000
UDP_SOAK_DATAGRAMS = 100_000
UDP_P99_BOUND_MS = 10.0


@pytest.mark.integration
def test_fuzz_over_udp_against_a_running_daemon(tmp_path: Path, request: pytest.FixtureRequest) -> None:
    """The same fuzz over a real loopback socket, from a second UDP peer, to a running daemon that follows
    the simulator (its own process, hovering): the daemon keeps flying it. Valid-CRC frames in the fuzz
    claim the simulator's system id too (an unsigned link cannot tell): the daemon may take them for a
    reboot, and must recover on the simulator's next samples."""
    from companion.config.service import load_service_config
    from companion.runtime.app import Daemon
    from tests.integration.sim_mavlink_support import SimProcess
    from tests.reliability.conftest import soak
    from tests.reliability.harness import CONFIG

    n = UDP_SOAK_DATAGRAMS if soak(request.config) else UDP_DATAGRAMS

    async def body() -> dict[str, Any]:
        cfg = load_service_config(CONFIG, ['link.url="udpin:127.0.0.1:0"', 'control.reaction="stop"',
                                           "link.autopilot_timeout_s=1.5"])
        events: list[dict[str, Any]] = []
        up: asyncio.Future[str] = asyncio.get_running_loop().create_future()

        def on_event(e: dict[str, Any]) -> None:
            events.append(e)
            if e.get("what") == "link_up" and not up.done():
                up.set_result(str(e["detail"]))

        d = Daemon(cfg, on_event=on_event)
        lat: list[int] = []  # the fuzzing peer's datagrams
        lat_sim: list[int] = []  # the simulator's
        real_rx = d._on_rx
        fuzz_name: list[str] = []

        def timed_rx(peer: Any, data: bytes) -> None:  # the link's datagram callback, timed
            t0 = time.perf_counter_ns()
            real_rx(peer, data)
            (lat if peer.name in fuzz_name else lat_sim).append(time.perf_counter_ns() - t0)

        d._on_rx = timed_rx  # type: ignore[method-assign]
        task = asyncio.create_task(d.run(), name="daemon-under-test")
        port = int((await asyncio.wait_for(up, 10.0)).rsplit(":", 1)[1])
        sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{port}", scenario="hover",
                         extra=["--duration", "120"])
        loop = asyncio.get_running_loop()
        tr, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=("127.0.0.1", port))
        host, fport = tr.get_extra_info("sockname")[:2]
        fuzz_name.append(f"udp:{host}:{fport}")
        try:
            async with sim:
                for _ in range(600):
                    if d.target is not None and d.encoder is not None:
                        break
                    await asyncio.sleep(0.1)
                assert d.target == (1, 1)
                await asyncio.sleep(1.0)
                lat.clear()
                lat_sim.clear()
                lag0 = d.stats.loop_lag_max_ms
                d.stats.loop_lag_max_ms = 0.0
                imu0, reb0 = d.stats.imu_samples, d.stats.reboots
                fz = Fuzzer(2026)
                t0 = time.perf_counter()
                sent = bytes_sent = 0
                while sent < n:
                    for _ in range(50):
                        data, _k = fz.datagram()
                        tr.sendto(data)
                        bytes_sent += len(data)
                        sent += 1
                    await asyncio.sleep(0.004)  # ~12 500 datagrams/s, below the per-peer flood limit
                fuzz_s = time.perf_counter() - t0
                imu_fuzz = d.stats.imu_samples - imu0
                lag_fuzz = d.stats.loop_lag_max_ms
                lag_p99 = d.stats.as_dict()["loop_lag_p99_ms"]
                # after the fuzz: the simulator's streams decoded at their rate, the autopilot still followed
                imu1 = d.stats.imu_samples
                await asyncio.sleep(1.5)
                imu_after = d.stats.imu_samples - imu1
                res = {"datagrams": sent, "bytes": bytes_sent, "fuzz_s": round(fuzz_s, 2),
                       "imu_during_fuzz": imu_fuzz, "imu_in_1.5s_after": imu_after,
                       "reboots_declared": d.stats.reboots - reb0, "loop_lag_max_ms": round(lag_fuzz, 2),
                       "loop_lag_p99_ms": lag_p99, "loop_lag_max_before_ms": round(lag0, 2),
                       "target": list(d.target) if d.target else None, "handler_errors": d.stats.handler_errors,
                       "flood_drops": d.counters.rx_flood, "overflow": d.counters.rx_overflow,
                       "rx_datagrams": d.counters.rx_datagrams,
                       "autopilot_found": sum(1 for e in events if e.get("what") == "autopilot_found"),
                       "autopilot_lost": sum(1 for e in events if e.get("what") == "autopilot_lost"),
                       "task_done": task.done()}
        finally:
            tr.close()
            d.request_stop()
            async with asyncio.timeout(10.0):
                rc = await task
        for key, xs in (("fuzz_handling_ms", lat), ("sim_handling_ms", lat_sim)):
            xs.sort()
            res[key] = {"p50": round(_pct(xs, 0.5), 4), "p99": round(_pct(xs, 0.99), 4),
                        "max": round(xs[-1] / 1e6, 3) if xs else None, "n": len(xs)}
        res["rc"] = rc
        return res

    lg, level, h = _quiet()
    try:
        r = asyncio.run(body())
    finally:
        _unquiet(lg, level, h)
    r["log_warnings"] = h.n
    _record("fuzz_udp", r)
    assert r["rc"] == 0 and not r["task_done"]
    assert r["handler_errors"] == 0
    assert r["target"] == [1, 1] and r["autopilot_found"] == 1 and r["autopilot_lost"] == 0
    assert r["imu_in_1.5s_after"] > 300  # 250 Hz requested: the stream flows again at its rate
    # the simulator shares the two cores with this process: a generous bound here (the 1 ms one is asserted
    # on the direct feed, where nothing else runs); both recorded
    assert r["fuzz_handling_ms"]["n"] > 0.25 * n  # a loop behind loses datagrams in the socket buffer
    assert r["fuzz_handling_ms"]["p99"] < max(UDP_P99_BOUND_MS, r["sim_handling_ms"]["p99"]), r["fuzz_handling_ms"]
