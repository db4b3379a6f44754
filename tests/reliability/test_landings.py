"""Take-offs and landings with the reflexes armed: no collision reflex fires (docs/RELIABILITY.md,
"Landings and take-offs").

In process (``ClosedLoop``: the simulator, the pipeline and the daemon's Driver with a stop reaction in
monitor mode): a CI set of 7 flights, one per landing speed from soft (0.3 m/s) to hard (2 m/s), every
airframe and IMU; ``--long``: 60 flights (60 take-offs and 60 landings). Over MAVLink: two flights (soft
and hard) flown by the simulator's PX4 against a live daemon.
"""

from __future__ import annotations

import asyncio
import json
import os
from pathlib import Path
from typing import Any

import pytest

from companion.core.supervision.detection import CollisionDetector
from tests.integration.daemon_support import is_, start_daemon, stop_daemon
from tests.integration.sim_mavlink_support import SimProcess
from tests.reliability.landings import HARD_M_S, LAND_SPEEDS_M_S, FlightSpec, fly, scenario_toml, specs

CI_FLIGHTS = len(LAND_SPEEDS_M_S)
LONG_FLIGHTS = 60
SOFT_M_S = 0.6  # touchdowns at most this fast are soft (HARD_M_S and faster: hard)
TOUCHDOWN_SPEED_TOL = 0.25  # the simulated autopilot descends at its land speed to touchdown (+ what gravity adds)


def _record(name: str, data: Any) -> None:
    out_dir = os.environ.get("COMPANION_RELIABILITY_OUT")
    if out_dir:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / f"{name}.json").write_text(json.dumps(data, indent=1) + "\n")


def test_a_touchdown_bounce_is_no_fresh_impact_until_the_detector_rearms() -> None:
    """F7: the baseline follows the ground's force during a touchdown; after the bounce the per-sample force
    less the baseline stood above 3 f_c and crossed it again and again (noise): each crossing a collision."""
    rearm_s = 0.1
    det = CollisionDetector(rearm_s)
    assert not det.update(0.0, 0.1, False, 0.2)
    det.on_ground_reaction()  # touchdown samples (not passed to update)
    # the bounce: the band-passed and the per-sample force stand above the thresholds, crossing 3 f_c repeatedly
    t = 0.01
    for fresh in (3.8, 2.4, 3.3, 2.9, 3.6, 2.0, 3.1):
        assert not det.update(t, 2.9, False, fresh), t
        t += 0.002
    # quiet for rearm_s: armed again; an impact is found by (18), and a second one right after it on the
    # per-sample force (the fresh crossing works again once re-armed)
    for _ in range(60):
        assert not det.update(t, 0.1, False, 0.2)
        t += 0.002
    assert det.armed and det.update(t, 1.5, False, 40.0)
    assert not det.update(t + 0.002, 2.0, False, 1.0)
    assert det.update(t + 0.004, 2.0, False, 40.0)


def test_landings_and_takeoffs_with_reflexes_armed_fire_no_reflex(long_mode: bool) -> None:
    flights = specs(LONG_FLIGHTS if long_mode else CI_FLIGHTS)
    results = [fly(f) for f in flights]
    _record("landings", results)
    summary = {"flights": len(results), "takeoffs": sum(r["takeoffs"] for r in results),
               "landings": sum(r["landings"] for r in results),
               "hard": sum(r["touchdown_speed_m_s"] >= HARD_M_S for r in results),
               "soft": sum(r["touchdown_speed_m_s"] <= SOFT_M_S for r in results),
               "touchdown_max_m_s": max(r["touchdown_speed_m_s"] for r in results),
               "tilt_max_deg": max(r["landing_tilt_max_deg"] for r in results),
               "reflexes": sum(len(r["reflexes"]) for r in results),
               "collisions": sum(len(r["collisions"]) for r in results)}
    print(json.dumps(summary))
    # THEN no collision reflex fired, no collision was reported, the companion never took control
    bad = [r for r in results if r["reflexes"] or r["collisions"] or r["offboard"]]
    assert bad == [], f"{len(bad)} of {len(results)} flights: " + "; ".join(
        f"{r['name']}: reflexes at {r['reflexes']}, collisions at {r['collisions']}" for r in bad)
    # AND the flights are what they claim: soft and hard touchdowns at the commanded speed
    for f, r in zip(flights, results, strict=True):
        assert abs(r["touchdown_speed_m_s"] - f.land_speed_m_s) <= TOUCHDOWN_SPEED_TOL * f.land_speed_m_s + 0.05, r
    assert summary["hard"] >= (3 if not long_mode else 20) and summary["soft"] >= (2 if not long_mode else 15)
    # AND each take-off and landing was seen as one
    assert [(r["takeoffs"], r["landings"]) for r in results] == [(1, 1)] * len(results)


LIVE = [FlightSpec(seed=901, vehicle="paper-quad", imu="icm42688", imu_rate_hz=250.0, land_speed_m_s=0.3,
                   takeoff_speed_m_s=1.0, altitude_m=1.0, wind_m_s=2.0, gust_sigma_m_s=0.3),
        FlightSpec(seed=902, vehicle="paper-quad", imu="icm42688", imu_rate_hz=250.0, land_speed_m_s=2.0,
                   takeoff_speed_m_s=2.0, altitude_m=1.2, wind_m_s=3.0, gust_sigma_m_s=0.5)]


@pytest.mark.integration
@pytest.mark.timeout(180)
@pytest.mark.xdist_group("live-daemon")
@pytest.mark.parametrize("flight", LIVE, ids=["soft", "hard"])
def test_takeoff_and_landing_over_mavlink_fire_no_reflex(tmp_path: Path, flight: FlightSpec) -> None:
    path = tmp_path / "flight.toml"
    path.write_text(scenario_toml(flight))

    async def body() -> None:
        d, w, task, port = await start_daemon(tmp_path)  # stop reaction, monitor mode: the reflexes armed
        sim = SimProcess(tmp_path / "sim.log", mavlink=f"udpout:127.0.0.1:{port}", scenario=str(path))
        try:
            async with sim:
                await w.wait(is_("takeoff"), 60.0)
                assert await sim.wait(60.0) == 0
        finally:
            rc = await stop_daemon(d, task)
        assert rc == 0
        assert w.of("collision") == [] and w.of("reflex") == [], (w.of("collision"), w.of("reflex"))
        assert len(w.of("takeoff")) == 1 and len(w.of("landing")) == 1
        assert d.stats.mode_requests == 0 and "offboard" not in (tmp_path / "sim.log").read_text().lower()
        assert d.stats.handler_errors == 0 and d.stats.unsafe_setpoints == 0

    asyncio.run(body())
