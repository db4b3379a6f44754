"""The companion flying the simulator in one process (the paper's Fig. 1): the
pipeline and the interaction controller at ``rate_hz`` sending attitude + thrust
setpoints to the simulated autopilot's 1 kHz attitude loop, as SET_ATTITUDE_TARGET
would carry them.

Monitor mode (default): the autopilot flies the scenario; the companion streams
hold-here setpoints and takes over (OFFBOARD) on a collision. ``offboard=True``:
the companion flies the scenario's reference from the start.

By default the link is ideal: the pipeline sees the scenario's IMU, and every
setpoint and mode request takes effect in the step of the tick that made it. A
:class:`LinkModel` makes the run what ``companion run`` sees over MAVLink from
``companion sim``: a HIGHRES_IMU stream of interval means below the sensor's rate,
and commands that reach the autopilot some time after their tick (the round trip;
on a loaded machine the simulator's late reading of its socket). It is how a run
over the wire is compared with one in process on equal terms.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from companion.core.control.controller import (
    ControllerParams,
    ControlOutput,
    InteractionController,
    Reference,
    Transition,
)
from companion.core.driver import Driver, DriverParams
from companion.core.pipeline import PipelineConfig, PipelineOutput
from companion.evaluate.harness import EvaluationResult, Harness
from sim.autopilot import FlightMode, OffboardSetpoint, SetpointKind
from sim.scenario import Scenario

MAX_LINK_DELAY_S = 1.0
DELIVERY_TOL_S = 1e-6  # a command due within this of a step's start is applied in that step


@dataclass(frozen=True, slots=True)
class LinkModel:
    """What lies between the companion and the autopilot (see the module's docstring)."""

    imu_stream_hz: float | None = None  # HIGHRES_IMU as means over each interval at this rate (None: as sampled)
    command_delay_s: float = 0.0  # each setpoint reaches the autopilot this long after its tick
    takeover_delay_s: float = 0.0  # the OFFBOARD request reaches it this long after the tick that made it

    def __post_init__(self) -> None:
        hz = self.imu_stream_hz
        if hz is not None and not (math.isfinite(hz) and hz > 0.0):
            raise ValueError(f"LinkModel.imu_stream_hz must be a finite number > 0 or None, got {hz!r}")
        for name in ("command_delay_s", "takeover_delay_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= MAX_LINK_DELAY_S):
                raise ValueError(f"LinkModel.{name} must be within [0, {MAX_LINK_DELAY_S:g}] s, got {v!r}")

    @property
    def delayed(self) -> bool:
        return self.command_delay_s > 0.0 or self.takeover_delay_s > 0.0


IDEAL_LINK = LinkModel()


@dataclass(slots=True)
class ClosedLoopResult:
    evaluation: EvaluationResult
    transitions: list[Transition]
    setpoints: np.ndarray  # t, q (4), thrust_n, thrust_norm, engaged
    controller: InteractionController
    references: np.ndarray  # t, pos (3), vel (3), yaw


class ClosedLoop:
    """The simulator's autopilot flown by the one :class:`Driver` the daemon also runs: its commands are
    applied as SET_ATTITUDE_TARGET would deliver them, its control requests as OFFBOARD mode switches."""

    def __init__(self, scenario: Scenario, config: PipelineConfig | None = None,
                 params: ControllerParams | None = None, *, offboard: bool = False, seed: int | None = None,
                 link: LinkModel = IDEAL_LINK) -> None:
        self.params = params or ControllerParams()
        self.link = link
        if link.imu_stream_hz is None:
            self.h = Harness(scenario, config, seed=seed, position_rate_hz=self.params.rate_hz)
        else:
            from companion.evaluate.imu_rates import RateHarness, StreamKind  # (imports this module's user)

            self.h = RateHarness(scenario, config, stream_hz=link.imu_stream_hz, kind=StreamKind.MEAN, seed=seed,
                                 position_rate_hz=self.params.rate_hz)
        self.sim = self.h.sim
        # commands on their way to the autopilot: (time due, setpoint) and the time the OFFBOARD request is due
        self._in_flight: deque[tuple[float, OffboardSetpoint]] = deque()
        self._takeover_due_s: float | None = None
        if link.delayed:
            self.sim.pre_step_hooks.append(self._deliver)
        self.driver = Driver(self.sim.vehicle, self.params, DriverParams(fly_reference=offboard),
                             reference=self._mission_reference)
        self.offboard = offboard
        # before the harness's listener, which runs the pipeline and the driver on this sample
        self.sim.imu_listeners.insert(0, self._on_imu)
        self.transitions: list[Transition] = []
        self._sp_rows: list[tuple[float, ...]] = []
        self._ref_rows: list[tuple[float, ...]] = []
        self.h.output_listeners.append(self._on_output)

    @property
    def ctrl(self) -> InteractionController:
        return self.driver.controller

    @property
    def last(self) -> ControlOutput | None:
        return self.driver.last.output if self.driver.last is not None else None

    def _on_imu(self, s: Any) -> None:
        self.driver.on_gyro((float(s.gyro_b[0]), float(s.gyro_b[1]), float(s.gyro_b[2])))

    def _mission_reference(self, t: float) -> Reference | None:
        tr = self.sim.trajectory
        if tr.empty:
            return None
        p, v, a, yaw = tr.sample(t)
        return Reference(tuple(float(x) for x in p), tuple(float(x) for x in v),  # type: ignore[arg-type]
                         tuple(float(x) for x in a), yaw)  # type: ignore[arg-type]

    def _on_output(self, out: PipelineOutput) -> None:
        ap = self.sim.autopilot
        tick = self.driver.on_output(out)
        if tick is None:
            return
        t = tick.command.t_s
        self.transitions.extend(tick.transitions)
        cmd = tick.command
        if cmd.rates_b is not None:  # SET_ATTITUDE_TARGET with body rates (all-zero quaternion) + thrust
            sp = OffboardSetpoint(kind=SetpointKind.RATES, t_s=t, rates_b=np.array(cmd.rates_b), thrust_n=cmd.thrust_n)
        else:
            sp = OffboardSetpoint(kind=SetpointKind.ATTITUDE, t_s=t, q_ned_b=np.array(cmd.q_ned_b),
                                  thrust_n=cmd.thrust_n)
        link = self.link
        if link.command_delay_s > 0.0:
            self._in_flight.append((t + link.command_delay_s, sp))
        else:
            ap.set_offboard(sp)
        if tick.want_control and ap.mode is not FlightMode.OFFBOARD:
            if link.takeover_delay_s > 0.0:
                if self._takeover_due_s is None:
                    self._takeover_due_s = t + link.takeover_delay_s
            else:
                ap.set_mode(FlightMode.OFFBOARD, t, self.sim.est)
        self._sp_rows.append((t, *cmd.q_ned_b, cmd.thrust_n, cmd.thrust_norm, 1.0 if cmd.engaged else 0.0))
        r = tick.output.reference
        self._ref_rows.append((t, *r.pos_ned, *r.vel_ned, r.yaw_rad))

    def _deliver(self, sim: Any) -> None:
        """Before each physics step: the commands due by its start reach the autopilot (as the simulator's
        MAVLink server applies what it has received, stamped with its own clock; to the microsecond of its tlog's
        stamps)."""
        t = sim.t_s + DELIVERY_TOL_S
        ap = sim.autopilot
        q = self._in_flight
        while q and q[0][0] <= t:
            sp = replace(q.popleft()[1], t_s=sim.t_s)
            ap.set_offboard(sp)
        due = self._takeover_due_s
        if due is not None and due <= t:
            self._takeover_due_s = None
            if ap.mode is not FlightMode.OFFBOARD:
                ap.set_mode(FlightMode.OFFBOARD, sim.t_s, sim.est)

    def run(self, duration_s: float | None = None) -> ClosedLoopResult:
        res = self.h.run(duration_s)
        sp = np.array(self._sp_rows) if self._sp_rows else np.zeros((0, 8))
        ref = np.array(self._ref_rows) if self._ref_rows else np.zeros((0, 8))
        return ClosedLoopResult(res, list(self.transitions), sp, self.ctrl, ref)


def reaction_metrics(sim: Any, obstacle: str = "wall", rest_speed_m_s: float = 0.05, rest_time_s: float = 0.5
                     ) -> dict[str, Any]:
    """The paper's Fig. 8 table: impacts, contact time and impulse, peak force, time to rest, final position."""
    eps = [e for e in sim.episodes if e.obstacle == obstacle]
    tr = sim.truth
    t = tr.column("t_s")
    v = tr.data[:, 4:7]
    speed = np.linalg.norm(v, axis=1)
    first = eps[0].t_start_s if eps else math.nan
    rest_t = math.nan
    if eps:
        after = t > first
        still = (speed < rest_speed_m_s) & after
        n_rest = round(rest_time_s / sim.dt_s)
        run = 0
        for i in np.nonzero(after)[0]:
            run = run + 1 if still[i] else 0
            if run >= n_rest:
                rest_t = float(t[i - n_rest + 1] - first)
                break
    second = [e for e in eps[1:] if e.impact_speed_m_s >= 0.1]
    pos = tr.data[-1, 1:4]
    out = {
        "impacts": len(eps),
        "second_impacts_ge_0p1_m_s": len(second),
        "contact_time_s": float(sum(e.t_end_s - e.t_start_s for e in eps)),
        "impulse_n_s": float(sum(e.impulse_n_s for e in eps)),
        "peak_force_n": float(max((e.peak_force_n for e in eps), default=0.0)),
        "first_contact_s": first,
        "time_to_rest_s": rest_t,
        "final_pos_ned": [float(x) for x in pos],
        "max_tilt_deg": float(np.degrees(np.max(np.arccos(np.clip(1 - 2 * (tr.data[:, 8] ** 2 + tr.data[:, 9] ** 2),
                                                                    -1, 1))))),
        # tipped beyond any autopilot's limits, or hit the ground hard
        "crashed": bool(any(e.obstacle == "ground" and e.impact_speed_m_s > 1.0 for e in sim.episodes)),
    }
    if eps:
        i0 = int(np.searchsorted(t, first))
        out["com_at_first_contact_ned"] = [float(x) for x in tr.data[i0, 1:4]]
    return out
