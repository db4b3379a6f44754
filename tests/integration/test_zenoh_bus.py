"""The daemon on Zenoh, with real sessions over loopback tcp (free ports, multicast scouting off):
a subscriber in this process hears every event of a wall flight with every documented field,
exactly what the journal holds; status and contacts answer queries; the liveliness token comes
and goes; an outage (nobody there at start, the subscriber dying mid-flight) loses no event and
delivers none twice; commands are off unless enabled, and Zenoh's access control can refuse them."""

from __future__ import annotations

import asyncio
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from companion.config.service import load_service_config
from companion.io.journal import read_journal
from companion.runtime.app import Daemon
from sim.harness import SimOptions
from tests.integration.daemon_support import Watcher, is_
from tests.integration.sim_mavlink_support import SimProcess
from tests.integration.zenoh_support import (
    LivelinessWatch,
    Recorder,
    endpoint,
    free_port,
    open_session,
    query,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "configs" / "companion" / "sim.toml"
VEHICLE = "paper-quad"
ROOT = f"companion/{VEHICLE}"


def documented_fields() -> dict[str, set[str]]:
    """Field names per event type from docs/EVENTS.md: the collision table and the daemon's own table."""
    text = (REPO / "docs" / "EVENTS.md").read_text()
    out: dict[str, set[str]] = {}
    coll = text.split("## `collision`", 1)[1].split("\n## ", 1)[0]
    out["collision"] = {m.group(1) for m in re.finditer(r"^\| `([a-z_0-9]+)` \|", coll, re.M)}
    own = text.split("## The daemon's own events", 1)[1].split("\n## ", 1)[0]
    for line in own.splitlines():
        m = re.match(r"^\| `([a-z_]+)` \| (.*?) \| .* \|$", line)
        if m and m.group(1) != "calibration":
            col = re.sub(r"\([^)]*\)", "", m.group(2))
            out[m.group(1)] = set(re.findall(r"`([a-z_]+)`", col))
    return out


def daemon_config(tmp_path: Path, *extra: str) -> Any:
    return load_service_config(CONFIG, ['link.url="udpin:127.0.0.1:0"', f'journal.path="{tmp_path / "j.jsonl"}"',
                                        'control.reaction="bounce"', "zenoh.enabled=true", *extra])


async def start(cfg: Any) -> tuple[Daemon, Watcher, asyncio.Task[int], int]:
    w = Watcher()
    d = Daemon(cfg, on_event=w.on_event)
    task = asyncio.create_task(d.run(), name="daemon-under-test")
    up = await w.wait(is_("link", what="link_up"), 10.0)
    return d, w, task, int(str(up["detail"]).rsplit(":", 1)[1])


async def stop(d: Daemon, task: asyncio.Task[int]) -> int:
    d.request_stop()
    async with asyncio.timeout(8.0):
        return await task


async def in_thread(fn: Any, *a: Any, **kw: Any) -> Any:
    return await asyncio.to_thread(fn, *a, **kw)


def test_wall_flight_on_zenoh(tmp_path: Path) -> None:
    port = free_port()
    peer = open_session(listen=[endpoint(port)])
    events = Recorder(peer, f"{ROOT}/event/**")
    wrench = Recorder(peer, f"{ROOT}/wrench")
    alive = LivelinessWatch(peer, "companion/*/alive")

    async def body() -> None:
        d, w, task, mav_port = await start(daemon_config(tmp_path, f'zenoh.connect=["{endpoint(port)}"]',
                                                         "zenoh.wrench_hz=50"))
        try:
            # GIVEN the daemon connected to this process's peer: its liveliness token appears
            await in_thread(alive.wait_for, (f"{ROOT}/alive", "put"), 10.0)
            sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{mav_port}", scenario="wall",
                             speed=2.0, extra=["--duration", "7"])
            async with sim:
                # WHEN the wall flight hits the wall (the collision event comes when the pulse has ended)
                await w.wait(is_("collision"), 40.0)
                await in_thread(events.wait, lambda it: any(p.get("type") == "collision" for _, p, _ in it), 5.0)
                # THEN status and contacts answer while it flies
                (ok, st), = await in_thread(query, peer, f"{ROOT}/status")
                assert ok and st["v"] == 1 and st["vehicle_id"] == VEHICLE
                for k in ("authority", "mode", "streams_hz", "link", "link_health", "stats", "versions", "zenoh",
                          "calibration", "journal", "inhibited_why"):
                    assert k in st, k
                assert st["link_health"]["link_up"] and st["link_health"]["autopilot_present"]
                assert st["streams_hz"]["HIGHRES_IMU"] > 100.0
                assert st["versions"]["zenoh"].startswith("1.")
                (ok, cm), = await in_thread(query, peer, f"{ROOT}/contacts")
                assert ok and cm["v"] == 1 and len(cm["surfaces"]) >= 1
                # the wall's normal points back at the vehicle (-x)
                assert cm["surfaces"][0]["normal_ned"][0] < -0.9
                # commands are not declared unless enabled
                assert await in_thread(query, peer, f"{ROOT}/cmd/mode", payload={"mode": "off"}, timeout_s=1.0) == []
                await sim.wait(30.0)
        finally:
            rc = await stop(d, task)
        assert rc == 0
        # the token goes with the daemon
        await in_thread(alive.wait_for, (f"{ROOT}/alive", "delete"), 5.0)

    try:
        asyncio.run(body())
        journal = read_journal(tmp_path / "j.jsonl")
        # THEN the journal equals what was published: same records, same order, each once
        got = events.payloads
        assert [r["seq"] for r in got] == [r["seq"] for r in journal] == list(range(1, len(journal) + 1))
        assert got == journal
        # the key is the event's type
        assert all(k == f"{ROOT}/event/{p['type']}" for k, p, _ in events.items)
        docs = documented_fields()
        seen = {p["type"] for p in got}
        # a reflex is not required here (a loaded machine can stall the stream into an inhibit): whatever
        # the flight produced must carry its documented fields
        assert {"collision", "mode_change", "link"} <= seen
        for p in got:
            assert p["v"] == 1 and isinstance(p["t_s"], float | int)
            missing = docs.get(p["type"], set()) - set(p)
            assert not missing, f"{p['type']} lacks {missing}"
        coll = next(p for p in got if p["type"] == "collision")
        assert set(coll["settings"]) >= {"f_c_n", "k_detect_rad_s", "k_baseline_rad_s", "f_contact_n",
                                         "isolation_window_s"}
        # the wrench stream at its configured rate (50 Hz, JSON)
        ws = wrench.payloads
        assert len(ws) > 100
        assert all(set(x) == {"v", "t_s", "force_ned", "torque_ned"} for x in ws)
    finally:
        peer.close()


def timed(fn: Any, calls_ms: list[float]) -> Any:
    def wrapper(*a: Any) -> None:
        t0 = time.perf_counter()
        fn(*a)
        calls_ms.append((time.perf_counter() - t0) * 1e3)
    return wrapper


def test_outage_loses_nothing_and_repeats_nothing(tmp_path: Path) -> None:
    port = free_port()
    calls_ms: list[float] = []  # every call the loop makes into the bus

    async def body() -> tuple[list[Any], list[Any], Daemon]:
        # GIVEN no Zenoh peer at the daemon's connect endpoint, the wrench at 250 Hz
        d, w, task, mav_port = await start(daemon_config(tmp_path, f'zenoh.connect=["{endpoint(port)}"]',
                                                         "zenoh.wrench_hz=250"))
        assert d.bus is not None
        d.bus.offer_wrench = timed(d.bus.offer_wrench, calls_ms)  # type: ignore[method-assign]
        d.bus.offer_event = timed(d.bus.offer_event, calls_ms)  # type: ignore[method-assign]
        first: list[Any] = []
        second: list[Any] = []
        try:
            sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{mav_port}", scenario="wall",
                             speed=2.0, extra=["--duration", "7"])
            async with sim:
                # WHEN it flies into the wall with nobody listening
                await w.wait(is_("collision"), 40.0)
                imu0 = d.stats.imu_samples
                assert d.bus is not None and not d.bus.health()["subscribed"]
                assert d.bus.outbox.cursor == 0 and d.bus.outbox.pending == len(w.events)
                # THEN a peer appearing gets everything so far, in seq order, then the rest live
                peer = await in_thread(open_session, listen=[endpoint(port)])
                rec = Recorder(peer, f"{ROOT}/event/**")
                n_held = len(w.events)
                await in_thread(rec.wait, lambda it: len(it) >= n_held, 15.0)
                await asyncio.sleep(1.0)  # live for a while
                # and the daemon kept flying meanwhile
                assert d.stats.imu_samples > imu0 + 100
                # WHEN that peer dies mid-flight
                first = rec.payloads
                await in_thread(peer.close)
                n_before = len(w.events)
                await sim.wait(30.0)
                await w.wait(lambda e: len(w.events) > n_before and e.get("what") == "autopilot_lost", 10.0)
                # THEN a new peer at the same endpoint gets what the first missed
                peer2 = await in_thread(open_session, listen=[endpoint(port)])
                rec2 = Recorder(peer2, f"{ROOT}/event/**")
                n = len(read_journal(tmp_path / "j.jsonl"))
                await in_thread(rec2.wait, lambda it: bool(it) and it[-1][1]["seq"] >= n, 15.0)
                second = rec2.payloads
                # a late joiner can also ask the journal directly
                (ok, hist), = await in_thread(query, peer2, f"{ROOT}/events", parameters="after=3")
                assert ok and [r["seq"] for r in hist["events"]] == list(range(4, n + 1))
                await in_thread(peer2.close)
        finally:
            rc = await stop(d, task)
        assert rc == 0
        return first, second, d

    first, second, d = asyncio.run(body())
    journal = read_journal(tmp_path / "j.jsonl")
    seqs = [r["seq"] for r in first + second]
    # none twice, none lost (up to the last event before the second peer's catch-up was checked)
    assert len(seqs) == len(set(seqs))
    assert seqs == list(range(1, len(seqs) + 1))
    assert len(first) >= 5 and len(second) >= 1
    assert first + second == journal[:len(seqs)]
    # the loop never waited on Zenoh: no call into the bus blocks (a put, an open or a close in the loop
    # would take tens to hundreds of ms with nobody there). Alone each call is ~1-70 us (bench_zenoh); the
    # bounds leave room for the GIL handoff to the bus's thread, which on a loaded 2-core machine can cost
    # ~2 ms now and then (docs/ZENOH.md, known limits)
    assert len(calls_ms) > 300
    calls_ms.sort()
    assert calls_ms[int(0.99 * len(calls_ms))] < 5.0 and calls_ms[-1] < 50.0, calls_ms[-10:]
    assert d.bus is not None and d.bus.stats.put_errors == 0 and d.bus.stats.wrench_published > 300
    # a gross check on the loop itself (its wake-up lag includes the machine's load)
    assert d.stats.as_dict()["loop_lag_p99_ms"] < 50.0


def test_commands_when_enabled_and_refused_by_access_control(tmp_path: Path) -> None:
    port = free_port()
    acl = tmp_path / "zenoh-acl.json5"
    # deny every query on cmd/** arriving over loopback; status stays open
    acl.write_text(json.dumps({"access_control": {
        "enabled": True, "default_permission": "allow",
        "rules": [{"id": "no-commands", "permission": "deny", "flows": ["ingress"], "messages": ["query"],
                   "key_exprs": ["companion/*/cmd/**"]}],
        "subjects": [{"id": "loopback", "interfaces": ["lo"]}],
        "policies": [{"rules": ["no-commands"], "subjects": ["loopback"]}]}}))
    # the realistic set-up: peers authenticate (user/password); only the viewer's queries on cmd/** are refused
    creds = tmp_path / "zenoh-users.txt"
    creds.write_text("gcs:gcs-secret\nviewer:viewer-secret\n")
    acl_users = tmp_path / "zenoh-acl-users.json5"
    acl_users.write_text(json.dumps({
        "transport": {"auth": {"usrpwd": {"user": "companion", "password": "companion-secret",
                                          "dictionary_file": str(creds)}}},
        "access_control": {
            "enabled": True, "default_permission": "allow",
            "rules": [{"id": "no-commands", "permission": "deny", "flows": ["ingress"], "messages": ["query"],
                       "key_exprs": ["companion/*/cmd/**"]}],
            "subjects": [{"id": "viewer", "usernames": ["viewer"]}],
            "policies": [{"rules": ["no-commands"], "subjects": ["viewer"]}]}}))

    async def one(extra: list[str], user: str | None = None) -> tuple[list[Any], list[Any], list[Any]]:
        if user is None:
            peer = await in_thread(open_session, listen=[endpoint(port)])
            d, w, task, _ = await start(daemon_config(tmp_path, f'zenoh.connect=["{endpoint(port)}"]',
                                                      "zenoh.commands=true", *extra))
        else:
            # user/password: the side holding the dictionary (the vehicle) accepts, the user connects to it
            ep = endpoint(free_port())
            d, w, task, _ = await start(daemon_config(tmp_path, f'zenoh.listen=["{ep}"]', "zenoh.commands=true",
                                                      *extra))
            auth = {"transport/auth/usrpwd": {"user": user, "password": f"{user}-secret"}}
            peer = await in_thread(open_session, connect=[ep], extra=auth)
        try:
            alive = LivelinessWatch(peer, f"{ROOT}/alive")
            await in_thread(alive.wait_for, (f"{ROOT}/alive", "put"), 10.0)
            mode = await in_thread(query, peer, f"{ROOT}/cmd/mode", payload={"mode": "admittance"}, timeout_s=2.0)
            ref = await in_thread(query, peer, f"{ROOT}/cmd/reference", payload={}, timeout_s=2.0)
            st = await in_thread(query, peer, f"{ROOT}/status", timeout_s=2.0)
        finally:
            await stop(d, task)
            await in_thread(peer.close)
        return mode, ref, st

    async def body() -> None:
        # GIVEN commands enabled, no access control: answered with a result (no autopilot yet: refused, and why)
        mode, ref, st = await one([])
        assert len(mode) == 1 and mode[0][0]
        assert mode[0][1]["command"] == "mode" and mode[0][1]["ok"] is False and "autopilot" in mode[0][1]["error"]
        assert ref[0][1]["command"] == "reference" and ref[0][1]["ok"] is False and ref[0][1]["error"]
        # WHEN the session's access control denies queries on cmd/**
        mode, ref, st = await one([f'zenoh.config_file="{acl}"'])
        # THEN commands get no answer at all, status still does
        assert mode == [] and ref == []
        assert len(st) == 1 and st[0][0]
        # WHEN peers authenticate: the ground station's user is answered, the viewer's is not
        mode, ref, st = await one([f'zenoh.config_file="{acl_users}"'], user="gcs")
        assert len(mode) == 1 and mode[0][1]["command"] == "mode" and len(st) == 1
        mode, ref, st = await one([f'zenoh.config_file="{acl_users}"'], user="viewer")
        assert mode == [] and ref == [] and len(st) == 1 and st[0][0]

    asyncio.run(body())


def test_through_a_router_as_ros2_bridges_run(tmp_path: Path) -> None:
    # GIVEN a router-mode session (what zenoh-bridge-ros2dds and rmw_zenohd are) and a client behind it
    port = free_port()
    router = open_session(listen=[endpoint(port)], extra={"mode": "router"})
    client = open_session(connect=[endpoint(port)], extra={"mode": "client"})
    events = Recorder(client, "companion/*/event/**")
    alive = LivelinessWatch(client, "companion/*/alive")

    async def body() -> None:
        # WHEN the daemon connects to the router (no autopilot: its link event is the first record)
        d, w, task, _ = await start(daemon_config(tmp_path, f'zenoh.connect=["{endpoint(port)}"]',
                                                  "zenoh.wrench_encoding=\"compact\""))
        try:
            await in_thread(alive.wait_for, (f"{ROOT}/alive", "put"), 10.0)
            await in_thread(events.wait, lambda it: len(it) >= 1, 10.0)
            (ok, st), = await in_thread(query, client, f"{ROOT}/status")
            assert ok and st["zenoh"]["subscribed"] and st["zenoh"]["cursor_seq"] >= 1
            # and `companion fleet --once` (a client of the same router) lists the vehicle as up
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "companion.cli", "fleet", "--once", "--zenoh-connect", endpoint(port),
                "--settle", "0.5", stdout=asyncio.subprocess.PIPE)
            try:
                async with asyncio.timeout(20.0):
                    out, _ = await proc.communicate()
            finally:
                if proc.returncode is None:
                    proc.kill()
            snap = json.loads(out)
            assert snap["vehicles"][VEHICLE]["alive"] and snap["vehicles"][VEHICLE]["status"]["vehicle_id"] == VEHICLE
        finally:
            await stop(d, task)

    try:
        asyncio.run(body())
        # THEN the client got the link_up record through the router, as journaled
        first = events.payloads[0]
        assert first["type"] == "link" and first["what"] == "link_up" and first["seq"] == 1
        assert first == read_journal(tmp_path / "j.jsonl")[0]
    finally:
        client.close()
        router.close()


def test_fleet_two_vehicles_one_subscriber(tmp_path: Path) -> None:
    from companion.runtime.fleet import FleetView

    # GIVEN a router, and two daemons with their simulators, vehicles quad-a and quad-b, connected to it
    port = free_port()
    router = open_session(listen=[endpoint(port)], extra={"mode": "router"})
    events = Recorder(router, "companion/*/event/**")

    async def body() -> dict[str, Any]:
        daemons = []
        for name in ("quad-a", "quad-b"):
            (tmp_path / name).mkdir()
            daemons.append(await start(daemon_config(tmp_path / name, f'zenoh.connect=["{endpoint(port)}"]',
                                                     f'vehicle.vehicle_id="{name}"', "zenoh.wrench_hz=0")))
        view = await in_thread(FleetView, connect=[endpoint(port)])
        try:
            sims = [SimProcess(tmp_path / f"sim-{i}.log", mavlink=f"udpout:127.0.0.1:{mp}", scenario="wall",
                               speed=2.0, extra=["--duration", "6"]) for i, (_, _, _, mp) in enumerate(daemons)]
            async with sims[0], sims[1]:
                # WHEN both fly into their walls
                for _, w, _, _ in daemons:
                    await w.wait(is_("collision"), 40.0)
                await in_thread(view.refresh)
                snap = view.snapshot()
                await sims[0].wait(30.0)
                await sims[1].wait(30.0)
        finally:
            for d, _, task, _ in daemons:
                await stop(d, task)
        # THEN the view saw both come up (liveliness) and go
        await asyncio.sleep(0.5)
        gone = view.snapshot()
        await in_thread(view.close)
        return {"snap": snap, "gone": gone}

    try:
        r = asyncio.run(body())
        snap = r["snap"]
        assert set(snap["vehicles"]) == {"quad-a", "quad-b"}
        for name, v in snap["vehicles"].items():
            # (not the autopilot's presence: on a loaded machine one simulator may already have finished)
            assert v["alive"] and v["status"]["vehicle_id"] == name and v["surfaces"] >= 1
        # the merged contact map holds both walls, each labelled with its vehicle
        assert {c["vehicle"] for c in snap["contacts"]} == {"quad-a", "quad-b"}
        assert not any(v["alive"] for v in r["gone"]["vehicles"].values())
        # one subscriber heard both vehicles' events, each vehicle's numbered from 1 without a gap
        for name in ("quad-a", "quad-b"):
            seqs = [p["seq"] for k, p, _ in events.items if k.startswith(f"companion/{name}/")]
            assert seqs == list(range(1, len(seqs) + 1)) and len(seqs) >= 4
            assert [p for k, p, _ in events.items if k.startswith(f"companion/{name}/")] == \
                read_journal(tmp_path / name / "j.jsonl")
    finally:
        router.close()


def test_companion_demo_wall_publishes_over_zenoh(tmp_path: Path) -> None:
    from companion.demo.orchestrate import DemoRun, DemoSpec

    # GIVEN `companion demo`'s two processes, the daemon started with --zenoh-connect to this process
    port = free_port()
    peer = open_session(listen=[endpoint(port)])
    events = Recorder(peer, f"{ROOT}/event/**")
    alive = LivelinessWatch(peer, f"{ROOT}/alive")
    spec = DemoSpec(scenario="wall", reaction="stop", speed=2.0, duration_s=6.0,
                    daemon_args=("--zenoh-connect", endpoint(port)))
    try:
        res = asyncio.run(DemoRun(spec, tmp_path, verbose=False).run())
        assert res.ok, res
        # THEN the journal of the `companion run` process is exactly what this subscriber heard
        got = events.payloads
        assert got == res.events and [p["seq"] for p in got] == list(range(1, len(got) + 1))
        assert {"collision", "mode_change", "link"} <= {p["type"] for p in got}
        coll = next(p for p in got if p["type"] == "collision")
        assert not documented_fields()["collision"] - set(coll)
        # and its token came and went with the process (SIGINT: the bus flushed and closed)
        alive.wait_for((f"{ROOT}/alive", "put"), 1.0)
        alive.wait_for((f"{ROOT}/alive", "delete"), 5.0)
    finally:
        peer.close()


def offboard_entries(w: Watcher) -> int:
    """OFFBOARD entered after the command (the daemon asked: nothing else flies this scenario offboard)."""
    return sum(1 for e in w.events if e.get("type") == "mode_change" and e.get("new_mode") == "offboard")


def test_cmd_mode_switches_interaction_in_flight(tmp_path: Path) -> None:
    # GIVEN commands enabled, the vehicle flying (the wall scenario, monitor mode, no reflex)
    port = free_port()
    peer = open_session(listen=[endpoint(port)])

    async def body() -> tuple[list[Any], list[Any], Watcher]:
        d, w, task, mav_port = await start(daemon_config(tmp_path, f'zenoh.connect=["{endpoint(port)}"]',
                                                         "zenoh.commands=true", 'control.reaction="none"'))
        try:
            sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{mav_port}", scenario="wall",
                             speed=1.0, extra=["--duration", "5"])
            async with sim:
                await w.wait(is_("mode_change"), 40.0)
                # WHEN the ground station asks for admittance (retried until the daemon has a vehicle state)
                on: list[Any] = []
                for _ in range(20):
                    on = await in_thread(query, peer, f"{ROOT}/cmd/mode", payload={"mode": "admittance"})
                    if on and on[0][1]["ok"]:
                        break
                    await asyncio.sleep(0.1)
                # THEN the companion takes control for interaction: OFFBOARD asked for and granted
                await w.wait(lambda e: e.get("type") == "mode_change" and e.get("new_mode") == "offboard", 5.0)
                # WHEN it asks for off: the controller holds, and (monitor mode) control goes back
                off = await in_thread(query, peer, f"{ROOT}/cmd/mode", payload={"mode": "off"})
                bad = await in_thread(query, peer, f"{ROOT}/cmd/mode", payload={"mode": "warp"})
                await w.wait(lambda e: e.get("type") == "mode_change" and e.get("old_mode") == "offboard", 5.0)
                await sim.stop()
        finally:
            await stop(d, task)
        return on, off + bad, w

    try:
        on, rest, w = asyncio.run(body())
        (ok_on, r_on), = on
        assert ok_on and r_on["ok"] and r_on["old_mode"] == "off" and r_on["new_mode"] == "admittance"
        assert r_on["control_state"] == "interaction"
        (ok_off, r_off), (ok_bad, r_bad) = rest
        assert r_off["ok"] and r_off["new_mode"] == "off" and r_off["control_state"] == "hold"
        assert ok_bad and r_bad["ok"] is False and "mode" in r_bad["error"]
        assert offboard_entries(w) >= 1
    finally:
        peer.close()


def test_cmd_reference_moves_the_admittance_reference_in_flight(tmp_path: Path) -> None:
    # GIVEN commands enabled, the vehicle hovering at 1 m (the autopilot flies; no reflex), the truth recorded
    port = free_port()
    peer = open_session(listen=[endpoint(port)])
    truth = tmp_path / "truth"

    async def ask(payload: dict[str, Any], key: str = "reference") -> dict[str, Any]:
        (ok, r), = await in_thread(query, peer, f"{ROOT}/cmd/{key}", payload=payload)
        assert ok
        return dict(r)

    async def status() -> dict[str, Any]:
        (ok, st), = await in_thread(query, peer, f"{ROOT}/status")
        assert ok
        return dict(st)

    async def body() -> dict[str, Any]:
        d, w, task, mav_port = await start(daemon_config(tmp_path, f'zenoh.connect=["{endpoint(port)}"]',
                                                         "zenoh.commands=true", 'control.reaction="none"'))
        out: dict[str, Any] = {}
        try:
            sim = SimProcess(tmp_path / "sim.log", options=SimOptions(
                mavlink=f"udpout:127.0.0.1:{mav_port}", scenario="hover", duration_s=14.0, truth_dir=truth))
            async with sim:
                await w.wait(is_("mode_change"), 40.0)
                # WHEN a reference is asked for outside interaction mode THEN it is refused, and why
                for _ in range(20):
                    out["before"] = await ask({"pos_ned": [0.5, 0.0, -1.0]})
                    if "interaction" in out["before"]["error"]:
                        break
                    await asyncio.sleep(0.1)  # (no vehicle state yet)
                for _ in range(20):
                    on = await ask({"mode": "admittance"}, "mode")
                    if on["ok"]:
                        break
                    await asyncio.sleep(0.1)
                assert on["ok"], on
                await w.wait(lambda e: e.get("type") == "mode_change" and e.get("new_mode") == "offboard", 5.0)
                await asyncio.sleep(1.0)
                st = await status()
                p0 = st["pos_ned"]
                out["p0"] = p0
                assert st["interaction"]["mode"] == "admittance" and st["interaction"]["target_ned"] is None
                # refused: too far, too low, not finite, not three numbers
                out["far"] = await ask({"pos_ned": [p0[0] + 3.0, p0[1], p0[2]]})
                out["low"] = await ask({"pos_ned": [p0[0], p0[1], -0.1]})
                out["nan"] = await ask({"pos_ned": [float("nan"), p0[1], p0[2]]})
                out["shape"] = await ask({"pos_ned": [1.0, 2.0]})
                # WHEN a reference 0.9 m away is asked for
                target = [round(p0[0] + 0.6, 3), round(p0[1] - 0.5, 3), round(p0[2] - 0.4, 3)]
                out["target"] = target
                out["ok"] = await ask({"pos_ned": target})
                # THEN the vehicle flies there (0.5 m/s glide) and stays, still in admittance
                deadline = time.monotonic() + 10.0
                while time.monotonic() < deadline:
                    st = await status()
                    if st["interaction"]["target_ned"] is None and \
                            math.dist(st["pos_ned"], target) < 0.1:
                        break
                    await asyncio.sleep(0.2)
                out["reached_s"] = 10.0 - (deadline - time.monotonic())
                await asyncio.sleep(1.0)
                out["status"] = await status()
                await sim.stop()
        finally:
            await stop(d, task)
        out["handler_errors"] = d.stats.handler_errors
        return out

    try:
        r = asyncio.run(body())
        assert r["before"]["ok"] is False and "not in interaction mode" in r["before"]["error"]
        assert r["far"]["ok"] is False and "more than the limit of 2 m" in r["far"]["error"]
        assert r["low"]["ok"] is False and "above the ground" in r["low"]["error"]
        assert r["nan"]["ok"] is False and "finite" in r["nan"]["error"]
        assert r["shape"]["ok"] is False and "three numbers" in r["shape"]["error"]
        ok = r["ok"]
        assert ok["ok"] and ok["command"] == "reference" and ok["pos_ned"] == r["target"], ok
        assert ok["control_state"] == "interaction" and ok["distance_m"] == pytest.approx(0.88, abs=0.1)
        st = r["status"]
        assert st["control_state"] == "interaction" and st["authority"] == "companion"
        assert st["interaction"]["anchor_ned"] == pytest.approx(r["target"], abs=1e-6)
        assert math.dist(st["pos_ned"], r["target"]) < 0.1, (st["pos_ned"], r["target"], r["reached_s"])
        assert r["handler_errors"] == 0
        # and the simulator's truth agrees: the vehicle ended near the reference (the last 0.5 s)
        import numpy as np

        from sim.runner import load_truth_csv

        cols, data = load_truth_csv(truth / "truth.csv")
        t = data[:, cols.index("t_s")]
        pos = data[:, [cols.index(f"pos_ned_{a}") for a in "xyz"]]
        end = pos[t >= t[-1] - 0.5]
        assert float(np.max(np.linalg.norm(end - np.array(r["target"]), axis=1))) < 0.15, end[-1]
    finally:
        peer.close()
