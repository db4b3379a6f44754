"""The daemon on a live link: ``companion sim`` in one process, ``companion run`` in another, over UDP
loopback (companion.demo.orchestrate, the main job's own orchestration). Scored against the
simulator's truth and against the same scenario flown by the driver in one process."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.core.control.controller import ReactionKind
from companion.demo.orchestrate import DemoResult, DemoRun, DemoSpec
from companion.evaluate.over_mavlink import final_position, in_process_rest, takeover_lag_s

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240),
              # one live flight at a time: sim + daemon in real time are timing-sensitive on a 2-core machine
              pytest.mark.xdist_group("live-daemon")]

NORMAL_TOL_DEG = 2.0  # the supervisor's straight-impact normal at a 250 Hz IMU: mean 0.06°, max 0.54° (SUPERVISION.md)
POINT_TOL_M = 0.02
REST_TOL_M = 0.03
TAKEOVER_LAG_MAX_S = 0.2  # the simulator applied the reflex's DO_SET_MODE within this (else the run is not scored)
# the daemon's own share of a takeover's delay: its IMU sample's arrival to the mode request's sendto (wall);
# measured 1.1-2.3 ms at load averages 1-8 (mostly the detecting sample's pipeline step), 6.8 ms once when
# descheduled; far below the 20 ms aim from the contact's onset to the reflex's first setpoint
DAEMON_TAKEOVER_REACTION_MAX_MS = 15.0


def run(tmp_path: Path, spec: DemoSpec) -> DemoResult:
    r = DemoRun(spec, tmp_path / "out")
    res = asyncio.run(r.run())
    assert res.ok, f"sim rc {res.sim_rc}, daemon rc {res.daemon_rc}\n{r.log_tails()}"
    return res


def truth_contacts(res: DemoResult, obstacle: str = "wall") -> list[dict[str, Any]]:
    lines = (res.out_dir / "contacts.jsonl").read_text().splitlines()
    return [c for c in (json.loads(x) for x in lines) if c["obstacle"] == obstacle]


def angle_deg(a: Any, b: Any) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def check_wall_collision(res: DemoResult, reaction: str) -> None:
    contacts = truth_contacts(res)
    first = contacts[0]
    collisions = res.of_type("collision")
    # THEN exactly one collision event, the first impact's, detected within one IMU period of the onset
    assert len(collisions) == 1, [c["t_s"] for c in collisions]
    c = collisions[0]
    assert 0.0 <= c["t_s"] - first["t_start_s"] <= 0.004 + 1e-6
    assert angle_deg(c["plane_normal_ned"], first["surface_normal_ned"]) < NORMAL_TOL_DEG
    assert np.linalg.norm(np.subtract(c["contact_point_b"], first["point_b"])) < POINT_TOL_M
    # the reflex started on that detection, and no second impact followed it
    reflex = res.of_type("reflex")
    assert len(reflex) == 1 and reflex[0]["reaction"] == reaction
    assert reflex[0]["t_s"] - c["t_s"] < 0.015
    assert [x for x in contacts[1:] if x["impact_speed_m_s"] >= 0.1] == []
    # control was handed back to the autopilot's hold when the reflex had settled
    modes = [(m["new_mode"], m["by_companion"]) for m in res.of_type("mode_change")]
    assert ("offboard", False) in modes or ("offboard", True) in modes
    assert modes[-1][0] == "hold"


@pytest.mark.parametrize("reaction", ["stop", "bounce", "admittance", "impedance"])
def test_px4_wall_reflex_over_mavlink_matches_the_in_process_run(tmp_path: Path, reaction: str) -> None:
    # GIVEN the paper's wall flown by the PX4 personality, the daemon monitoring with a reflex
    res = run(tmp_path, DemoSpec(scenario="wall", reaction=reaction, autopilot="px4"))
    # THEN one collision at the truth's first impact, the reflex, no second impact, control handed back
    check_wall_collision(res, reaction)
    # AND the vehicle comes to rest where the driver flying the simulator in one process brings it, when the
    # autopilot there takes the switch to OFFBOARD as late after the reflex's tick as the simulator over MAVLink
    # did (its tlog). That delay is the link's and, on a loaded machine, the simulator's: it steps in catch-up
    # batches after being descheduled and reads no input meanwhile (measured 1-15 ms). The impedance reflex
    # glides ~2.8 m on the force it integrates, ~0.6 cm shorter per ms of it (PERFORMANCE.md, Daemon). The
    # daemon's own share of the delay is bounded below. (The in-process run has a 1 kHz IMU, the daemon 250 Hz
    # interval means: 1.2 cm of the impedance reflex's difference.)
    lag = takeover_lag_s(res, reflex_t_s=res.of_type("reflex")[0]["t_s"])
    assert lag < TAKEOVER_LAG_MAX_S, lag
    rest = final_position(res)
    ref = in_process_rest("wall", reaction, takeover_delay_s=lag)
    assert np.linalg.norm(rest - ref) < REST_TOL_M, (rest, ref, f"mode switch applied {lag * 1e3:.1f} ms late")
    assert res.last_status is not None
    assert 0.0 < res.last_status["stats"]["takeover_reaction_max_ms"] < DAEMON_TAKEOVER_REACTION_MAX_MS
    assert res.last_status["stats"]["unsafe_setpoints"] == 0


def test_ardupilot_wall_reflex(tmp_path: Path) -> None:
    # GIVEN ArduPilot (GUIDED, GUID_OPTIONS set by the daemon) on the noisy wall (ICM-42688 at 250 Hz)
    res = run(tmp_path, DemoSpec(scenario="wall-noisy", reaction="stop", autopilot="ardupilot"))
    contacts = truth_contacts(res)
    collisions = res.of_type("collision")
    assert len(collisions) >= 1
    c = collisions[0]
    assert 0.0 <= c["t_s"] - contacts[0]["t_start_s"] <= 0.008 + 1e-6
    assert angle_deg(c["plane_normal_ned"], contacts[0]["surface_normal_ned"]) < 5.0
    assert len(res.of_type("reflex")) >= 1
    assert [x for x in contacts[1:] if x["impact_speed_m_s"] >= 0.1] == []
    modes = [m["new_mode"] for m in res.of_type("mode_change")]
    assert "offboard" in modes and modes[-1] == "hold"  # GUIDED, then LOITER
    daemon_log = (res.out_dir / "daemon.log").read_text()
    assert "climb rate" not in daemon_log  # thrust went out as thrust: GUID_OPTIONS bit 3 was set


def test_speed_4_gives_the_same_events(tmp_path: Path) -> None:
    # GIVEN the same flight at 1x and at 4x real time
    r1 = run(tmp_path / "x1", DemoSpec(scenario="wall", reaction="stop", speed=1.0))
    r4 = run(tmp_path / "x4", DemoSpec(scenario="wall", reaction="stop", speed=4.0))
    # THEN the daemon decides the same on the vehicle's clock: the collision and the reflex it starts, at the
    # same sample, with the same normal and contact point. (What the reflex then does to the physics arrives
    # later in simulated time at 4x whenever the wall-clock round trip of the mode switch is slow: on a loaded
    # machine a second touch may follow, so later events are not compared.)
    for kind in ("collision", "reflex"):
        a, b = r1.of_type(kind), r4.of_type(kind)
        assert a and b, (kind, a, b)
        assert b[0]["t_s"] == pytest.approx(a[0]["t_s"], abs=0.004 + 1e-6)
    ca, cb = r1.of_type("collision")[0], r4.of_type("collision")[0]
    assert angle_deg(ca["plane_normal_ned"], cb["plane_normal_ned"]) < 0.5
    assert np.linalg.norm(np.subtract(ca["contact_point_b"], cb["contact_point_b"])) < 0.01
    # (the surface class is not compared: it is judged from the whole pulse, which the reflex's timing shapes)
    # and the IMU stream was the requested one at both speeds, on the vehicle's clock
    for r in (r1, r4):
        assert r.last_status is not None and r.last_status["streams_hz"]["HIGHRES_IMU"] == pytest.approx(250, rel=0.05)


def test_takeoff_and_landing_events(tmp_path: Path) -> None:
    res = run(tmp_path, DemoSpec(scenario="takeoff-land", reaction="none", speed=2.0))
    to, la = res.of_type("takeoff"), res.of_type("landing")
    assert len(to) == 1 and len(la) == 1
    assert 1.0 < to[0]["t_s"] < 3.0 and 7.0 < la[0]["t_s"] < 12.0
    assert la[0]["consistent"] is True
    assert res.of_type("collision") == [] and res.of_type("reflex") == []


def test_admittance_interaction_on_push(tmp_path: Path) -> None:
    # GIVEN hover and a 1 N push on the rear arm for 2 s, the daemon in admittance mode from the start
    res = run(tmp_path, DemoSpec(scenario="push", reaction="stop", mode="admittance"))
    # THEN the companion takes control after PX4's pre-stream and follows the push (+x), no collision
    modes = [m["new_mode"] for m in res.of_type("mode_change")]
    assert "offboard" in modes
    assert res.of_type("collision") == []
    x_end = final_position(res)[0]
    assert x_end > 0.2, x_end
    assert res.last_status is not None and res.last_status["control_state"] == "interaction"


def test_reaction_kind_names_match_the_cli() -> None:
    assert {r.value for r in ReactionKind} == {"none", "stop", "bounce", "admittance", "impedance"}
