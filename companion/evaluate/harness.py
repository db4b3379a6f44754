"""``companion evaluate``: the simulator and the companion's pipeline in one
process, fed sample by sample exactly as the daemon would be, scored against
the simulator's truth.

Streams, as an autopilot would send them: the IMU at the scenario's rate
(HIGHRES_IMU), the autopilot's attitude estimate with every IMU sample
(ATTITUDE_QUATERNION), its motor outputs at the physics rate
(ACTUATOR_OUTPUT_STATUS), its local position at ``position_rate_hz``
(LOCAL_POSITION_NED). Every sample carries the simulator's clock.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.core.pipeline import Pipeline, PipelineConfig, PipelineOutput
from companion.core.samples import (
    AttitudeSample,
    AutopilotMode,
    AutopilotStateSample,
    ImuSample,
    LocalPosition,
    MotorOutputs,
)
from companion.core.supervision.events import Event, event_to_dict
from sim.autopilot import FlightMode
from sim.runner import write_truth
from sim.scenario import Scenario
from sim.simulator import SimImuSample, Simulator

log = logging.getLogger(__name__)

ESTIMATE_COLUMNS = [
    "t_s", "force_ned_x", "force_ned_y", "force_ned_z", "torque_ned_x", "torque_ned_y", "torque_ned_z",
    "torque_b_x", "torque_b_y", "torque_b_z", "valid",
]


@dataclass(slots=True)
class EvaluationResult:
    sim: Simulator
    pipeline: Pipeline
    estimates: np.ndarray  # rows of ESTIMATE_COLUMNS
    events: list[Event]
    wall_time_s: float
    outputs_seen: int = 0
    rejected: int = 0
    extra: dict = field(default_factory=dict)


_MODE_OF = {FlightMode.MANUAL: AutopilotMode.MANUAL, FlightMode.TAKEOFF: AutopilotMode.TAKEOFF,
            FlightMode.HOLD: AutopilotMode.HOLD, FlightMode.POSITION: AutopilotMode.POSITION,
            FlightMode.MISSION: AutopilotMode.MISSION, FlightMode.LAND: AutopilotMode.LAND,
            FlightMode.OFFBOARD: AutopilotMode.OFFBOARD}


class Harness:
    """Couples one Simulator to one Pipeline."""

    def __init__(self, scenario: Scenario, config: PipelineConfig | None = None, *, seed: int | None = None,
                 position_rate_hz: float = 50.0) -> None:
        self.sim = Simulator(scenario, seed=seed)
        self.pipeline = Pipeline(self.sim.vehicle, config)
        self._pos_every = max(1, round(1.0 / (position_rate_hz * self.sim.dt_s)))
        self._rows: list[tuple[float, ...]] = []
        self.events: list[Event] = []
        self.output_listeners: list = []  # callables(PipelineOutput)
        self.sim.imu_listeners.append(self._on_imu)
        self.sim.step_listeners.append(self._on_step)
        self.sim.autopilot.mode_listeners.append(self._on_mode)
        self._on_mode(self.sim.autopilot.mode, self.sim.autopilot.armed)
        self._out_of = self.sim.output_from_omega  # the simulated rotors' curve (a scenario may differ from the file)

    def _on_mode(self, mode: FlightMode, armed: bool) -> None:
        """The autopilot's HEARTBEAT: armed state and mode, as the daemon decodes them."""
        self.pipeline.push(AutopilotStateSample(self.sim.t_s, armed, _MODE_OF[mode], 0))

    def _on_step(self, t_start: float, omega_cmd: np.ndarray) -> None:
        """The motor outputs the autopilot applied during the step that starts at ``t_start``."""
        if self.sim.autopilot.armed:
            outs = tuple(self._out_of(float(w)) for w in omega_cmd)
        else:
            outs = (0.0,) * len(omega_cmd)
        self.pipeline.push(MotorOutputs(t_start, outs))

    def _on_imu(self, s: SimImuSample) -> None:
        sim = self.sim
        est = sim.est
        q = est.q_ned_b
        self.pipeline.push(AttitudeSample(s.t_s, (float(q[0]), float(q[1]), float(q[2]), float(q[3]))))
        imu = ImuSample(s.t_s, (float(s.accel_b[0]), float(s.accel_b[1]), float(s.accel_b[2])),
                        (float(s.gyro_b[0]), float(s.gyro_b[1]), float(s.gyro_b[2])))
        out = self.pipeline.step(imu)
        self._record(out)

    def _record(self, out: PipelineOutput) -> None:
        e = out.estimate
        if e is not None:
            self._rows.append((e.t_s, *e.force_ned, *e.torque_ned, *e.torque_b, 1.0 if e.valid else 0.0))
        if out.events:
            self.events.extend(out.events)
        for f in self.output_listeners:
            f(out)

    def step(self, max_steps: int = 1) -> int:
        """Advance the simulator by up to ``max_steps`` (one compiled block; the motor outputs of each step
        reach the pipeline before the IMU sample that closes the block); returns the steps taken."""
        sim = self.sim
        to_pos = self._pos_every - sim.step_index % self._pos_every
        n = sim.advance(min(max_steps, to_pos))
        if sim.step_index % self._pos_every == 0:
            est = sim.est
            p, v = est.pos_ned, est.vel_ned
            self.pipeline.push(LocalPosition(sim.t_s, (float(p[0]), float(p[1]), float(p[2])),
                                             (float(v[0]), float(v[1]), float(v[2]))))
        return n

    def run(self, duration_s: float | None = None) -> EvaluationResult:
        n = round((duration_s if duration_s is not None else self.sim.scenario.duration_s) / self.sim.dt_s)
        # the first step compiles the physics kernel; time the rest
        done = self.step()
        t0 = time.perf_counter()
        while done < n:
            done += self.step(n - done)
        wall = time.perf_counter() - t0
        self.sim.finish()
        est = np.array(self._rows) if self._rows else np.zeros((0, len(ESTIMATE_COLUMNS)))
        return EvaluationResult(self.sim, self.pipeline, est, list(self.events), wall,
                                rejected=self.pipeline.estimator.stats.rejected_total)


def write_outputs(res: EvaluationResult, out_dir: Path, metrics: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    write_truth(res.sim, out_dir)
    np.savetxt(out_dir / "estimate.csv", res.estimates, delimiter=",", header=",".join(ESTIMATE_COLUMNS),
               comments="", fmt="%.9g")
    with (out_dir / "events.jsonl").open("w") as f:
        for ev in res.events:
            f.write(json.dumps(event_to_dict(ev)) + "\n")
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    res.pipeline.supervisor.map.save(out_dir / "contact_map.json")
