"""Faithful to live: the .tlog the simulator recorded during ``companion demo --scenario wall`` (simulator
and daemon in two processes over UDP loopback) replays to the events the daemon journaled."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.config.paths import config_root
from companion.core.supervision.events import event_to_dict
from companion.replay.config import load_replay_config
from companion.replay.driver import ReplayOptions, replay_log

pytestmark = pytest.mark.integration

# what the supervisor emits (the journal also holds the daemon's link, mode and stale-input records)
SUPERVISION = {"collision", "contact", "contact_end", "takeoff", "landing"}


def test_demo_tlog_replays_to_the_daemons_journal(tmp_path: Path) -> None:
    # GIVEN a demo run (monitor mode, no reflex) with its sim.tlog and the daemon's events.jsonl
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "companion.cli", "demo", "--scenario", "wall", "--reaction", "none",
           "--speed", "4", "--out", str(out), "--no-ui"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    live = [e for e in (json.loads(x) for x in (out / "events.jsonl").read_text().splitlines())
            if e["type"] in SUPERVISION]
    assert any(e["type"] == "collision" for e in live)
    # WHEN the tlog is replayed with the daemon's own configuration
    cfg = load_replay_config(config_root() / "companion" / "sim.toml")
    res = replay_log(out / "sim.tlog", ReplayOptions(config=cfg))
    assert res.ok, res.reason
    rep = [event_to_dict(e) for e in res.events if e.type.value in SUPERVISION]
    # THEN the same events: count and types in order, times within one IMU period, contact points within 1 cm
    imu_period_s = 1.0 / res.summary["samples"]["imu_rate_hz"]
    assert [e["type"] for e in rep] == [e["type"] for e in live]
    for a, b in zip(rep, live):
        assert abs(a["t_s"] - b["t_s"]) <= imu_period_s + 1e-6, (a["t_s"], b["t_s"])
        if a["type"] == "collision":
            np.testing.assert_allclose(a["contact_point_b"], b["contact_point_b"], atol=0.01)
