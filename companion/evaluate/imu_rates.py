"""The companion's accuracy when the autopilot streams its IMU below the sensor's rate.

The IMU is sampled at 1 kHz (the simulator's IMU at the physics rate); the autopilot streams
HIGHRES_IMU at ``R`` Hz in one of three forms:

- ``mean``: each message is the mean of the 1 kHz samples since the previous message (delta
  velocity and delta angle over the message interval; the simulator's PX4 personality, and PX4's
  ``sensor_combined`` streamed at or above its integration rate);
- ``decimated``: each message is one 1 kHz sample, the latest (every k-th; the simulator's
  ArduPilot personality). The samples in between never reach the companion;
- ``window``: each message is the mean of the latest 5 samples (PX4's ``sensor_combined`` at its
  default IMU_INTEG_RATE of 200 Hz, streamed below that rate): part of each interval is seen.

The estimator treats every ImuSample as the mean over its interval, which the ``mean`` stream is
exactly. :class:`RateHarness` is :class:`~companion.evaluate.harness.Harness` with the scenario's IMU
at 1 kHz and this stream in front of the pipeline; attitude (with every IMU message), motor outputs
(1 kHz) and local position (50 Hz) reach the pipeline as the harness sends them.

``python -m companion.evaluate.imu_rates --out docs`` measures, per rate and stream kind, the
estimation accuracy (force-step, force-step-noisy) and collision supervision on straight impacts
into a frictionless plane (the Fig. 7 set-up of :mod:`companion.evaluate.fig7`) and writes
``IMU_RATES.md``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import platform
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.pipeline import PipelineConfig
from companion.core.supervision.events import CollisionEvent
from companion.evaluate.fig7 import fig7_scenario
from companion.evaluate.harness import Harness
from companion.evaluate.metrics import estimation_metrics, step_metrics
from companion.evaluate.run import pipeline_config
from sim.scenario import Scenario, load_scenario, parse_scenario
from sim.simulator import SimImuSample

SENSOR_RATE_HZ = 1000.0
RATES_HZ = (1000.0, 250.0, 100.0, 50.0)
SPEEDS_M_S = (0.5, 1.0, 1.5, 2.0)
IMUS = ("ideal", "icm42688")
K_FORCE, K_TORQUE = 3.0, 12.0


PX4_INTEG_WINDOW_MS = 5  # PX4's default IMU_INTEG_RATE, 200 Hz: sensor_combined means over 5 ms


class StreamKind(str, Enum):
    MEAN = "mean"  # the mean over the message interval (the simulator's PX4 personality)
    DECIMATED = "decimated"  # the latest sensor sample (the simulator's ArduPilot personality)
    # the latest 5 ms mean (PX4's sensor_combined at its default IMU_INTEG_RATE of 200 Hz, streamed below
    # 200 Hz: each message is the latest integration interval, the ones in between are not sent)
    WINDOW = "window"


KIND_LABEL = {StreamKind.MEAN: "mean", StreamKind.DECIMATED: "decimated",
              StreamKind.WINDOW: f"latest {PX4_INTEG_WINDOW_MS} ms mean"}


def at_sensor_rate(scenario: Scenario) -> Scenario:
    """``scenario`` with its IMU profile sampled at the sensor rate (1 kHz)."""
    return scenario.model_copy(update={"imu": scenario.imu.model_copy(update={"rate_hz": SENSOR_RATE_HZ})})


class RateHarness(Harness):
    """A Harness whose pipeline sees the 1 kHz IMU as an ``stream_hz`` HIGHRES_IMU stream of ``kind``."""

    def __init__(self, scenario: Scenario, config: PipelineConfig | None = None, *, stream_hz: float,
                 kind: StreamKind | str = StreamKind.MEAN, seed: int | None = None,
                 position_rate_hz: float = 50.0) -> None:
        super().__init__(at_sensor_rate(scenario), config, seed=seed, position_rate_hz=position_rate_hz)
        sensor_hz = self.sim.imu.rate_hz
        if abs(sensor_hz - SENSOR_RATE_HZ) > 1e-6:
            raise ValueError(f"the sensor must sample at {SENSOR_RATE_HZ:g} Hz (physics at {1 / self.sim.dt_s:g} Hz)")
        self.kind = StreamKind(kind)
        self.every = max(1, round(sensor_hz / stream_hz))  # sensor samples per message
        self.stream_hz = sensor_hz / self.every
        # sensor samples averaged into each message (the latest ones before it)
        self.window = {StreamKind.MEAN: self.every, StreamKind.DECIMATED: 1,
                       StreamKind.WINDOW: min(self.every, PX4_INTEG_WINDOW_MS)}[self.kind]
        self._n = 0
        self._sum = np.zeros(6)
        self.messages = 0

    def _on_imu(self, s: SimImuSample) -> None:
        self._n += 1
        w = self.window
        if w > 1 and self._n > self.every - w:
            self._sum[0:3] += s.accel_b
            self._sum[3:6] += s.gyro_b
        if self._n < self.every:
            return
        if w > 1:
            m = self._sum / w
            s = SimImuSample(s.t_s, m[0:3].copy(), m[3:6].copy())
            self._sum[:] = 0.0
        self._n = 0
        self.messages += 1
        super()._on_imu(s)


# ------------------------------------------------------------------ estimation

@dataclass(frozen=True, slots=True)
class EstimationRun:
    scenario: str
    imu: str
    rate_hz: float
    kind: str
    tau_fx_s: float  # fitted time constant of the 1 N x step (1/K_I^f expected)
    tau_fz_s: float
    tau_mz_s: float  # of the 0.02 N m yaw step (1/K_I^m expected)
    steady_fx_err: float  # |gain - 1| over the last second of the step
    steady_fz_err: float
    steady_mz_err: float
    hover_force_rms_n: float
    force_rmse_vs_ideal_n: float
    collision_events: int  # none belong in these scenarios


def _nan(x: Any) -> float:
    return float(x) if x is not None else math.nan


def run_estimation(scenario: str, rate_hz: float, kind: str, duration_s: float | None = None) -> EstimationRun:
    sc = load_scenario(scenario)
    h = RateHarness(sc, pipeline_config(sc, k_force=K_FORCE, k_torque=K_TORQUE), stream_hz=rate_hz, kind=kind)
    res = h.run(duration_s)
    m = estimation_metrics(res.sim, res.estimates, K_FORCE, K_TORQUE)
    steps = {(s["channel"], s["axis"]): s for s in step_metrics(sc, res.estimates, K_FORCE, K_TORQUE)}
    fx, fz, mz = (steps.get(k, {}) for k in (("force_ned", 0), ("force_ned", 2), ("torque_ned", 2)))
    cols = sum(isinstance(e, CollisionEvent) for e in res.events)
    return EstimationRun(scenario, sc.imu.profile.value, h.stream_hz, h.kind.value,
                         _nan(fx.get("tau_fit_s")), _nan(fz.get("tau_fit_s")), _nan(mz.get("tau_fit_s")),
                         _nan(fx.get("steady_state_error_frac")), _nan(fz.get("steady_state_error_frac")),
                         _nan(mz.get("steady_state_error_frac")), _nan(m.get("hover_force_rms_n")),
                         _nan(m.get("force_rmse_vs_ideal_lowpass_n")), cols)


# ------------------------------------------------------------------ supervision

@dataclass(frozen=True, slots=True)
class ImpactRun:
    material: str
    imu: str
    rate_hz: float
    kind: str
    speed_m_s: float
    seed: int
    detected: bool
    delay_s: float  # detection time - truth contact start
    normal_error_deg: float
    plane_distance_m: float  # d = n^T (r_p - o), as Fig. 7
    contact_point_error_m: float  # |r_contact_est - r_contact_true| in body axes
    impulse_ratio: float  # |estimated impulse| / truth impulse
    truth_impulse_n_s: float
    pulse_s: float  # truth contact duration
    surface_class: str  # the event's class; "none" when missed
    extra_events: int  # collision events outside the impact's window
    # m n^T (v_after - v_before) / truth impulse from the autopilot's 50 Hz velocity (LOCAL_POSITION_NED) around
    # the contact: what the linear momentum, a state the autopilot integrates from every sensor sample, carries
    velocity_impulse_ratio: float


def run_impact(imu: str, rate_hz: float, kind: str, speed: float, seed: int,
               material: str = "polycarbonate") -> ImpactRun:
    """One straight impact into a frictionless plane (fig7's set-up); stops 0.3 s after the contact."""
    sc = parse_scenario(fig7_scenario("straight", speed, seed, imu, SENSOR_RATE_HZ, material=material))
    h = RateHarness(sc, pipeline_config(sc, k_force=K_FORCE, k_torque=K_TORQUE), stream_hz=rate_hz, kind=kind)
    sim = h.sim
    found: list[CollisionEvent] = []
    h.output_listeners.append(lambda out: found.extend(e for e in out.events if isinstance(e, CollisionEvent)))
    vel: list[tuple[float, tuple[float, float, float]]] = []
    n_max = round(sc.duration_s / sim.dt_s)
    done = h.step()
    while done < n_max:
        done += h.step(n_max - done)
        pos = h.pipeline.position
        if pos is not None and (not vel or pos.t_s > vel[-1][0]):
            vel.append((pos.t_s, pos.vel_ned))
        ep = next((e for e in sim.episodes if e.obstacle == "plane"), None)
        if ep is not None and sim.t_s > ep.t_start_s + 0.3:
            break
    sim.close_episodes(sim.t_s + 1.0)
    eps = [e for e in sim.episodes if e.obstacle == "plane"]
    if not eps:
        raise RuntimeError(f"no impact in {sc.name} seed {seed}")
    ep = eps[0]
    n_true = np.array(ep.surface_normal_ned)
    before = [v for t, v in vel if t <= ep.t_start_s]
    after = [v for t, v in vel if t >= ep.t_end_s]
    j_v = math.nan
    if before and after and ep.impulse_n_s > 0:
        j_v = sim.vehicle.mass_kg * float(n_true @ (np.array(after[0]) - np.array(before[-1]))) / ep.impulse_n_s
    period = 1.0 / h.stream_hz
    lo, hi = ep.t_start_s - period, ep.t_end_s + 5 * period + 0.01
    inside = [e for e in found if lo <= e.t_s <= hi]
    extra = len(found) - len(inside)
    common = dict(material=material, imu=imu, rate_hz=h.stream_hz, kind=h.kind.value, speed_m_s=speed, seed=seed,
                  truth_impulse_n_s=ep.impulse_n_s, pulse_s=ep.t_end_s - ep.t_start_s, velocity_impulse_ratio=j_v)
    if not inside:
        return ImpactRun(**common, detected=False, delay_s=math.nan, normal_error_deg=math.nan,
                         plane_distance_m=math.nan, contact_point_error_m=math.nan, impulse_ratio=math.nan,
                         surface_class="none", extra_events=extra)
    ev = inside[0]
    ang = math.degrees(math.acos(max(-1.0, min(1.0, float(n_true @ np.array(ev.plane_normal_ned))))))
    d = float(n_true @ (np.array(ev.plane_point_ned) - np.array(ep.surface_point_ned)))
    cp = float(np.linalg.norm(np.array(ev.contact_point_b) - np.array(ep.point_b)))
    ratio = float(np.linalg.norm(ev.impulse_ned)) / ep.impulse_n_s if ep.impulse_n_s > 0 else math.nan
    return ImpactRun(**common, detected=True, delay_s=ev.t_s - ep.t_start_s, normal_error_deg=ang,
                     plane_distance_m=d, contact_point_error_m=cp, impulse_ratio=ratio,
                     surface_class=ev.surface_class.value, extra_events=extra + len(inside) - 1)


# ------------------------------------------------------------------ the study

def combos(rates: tuple[float, ...] = RATES_HZ) -> list[tuple[float, str]]:
    """(rate, kind) pairs. At the sensor rate every kind is the same stream (run once, as ``mean``); the
    latest-5-ms-mean stream differs from the mean only below 200 Hz."""
    out = []
    for r in rates:
        for k in StreamKind:
            if r >= SENSOR_RATE_HZ and k is not StreamKind.MEAN:
                continue
            if k is StreamKind.WINDOW and SENSOR_RATE_HZ / r <= PX4_INTEG_WINDOW_MS:
                continue
            out.append((r, k.value))
    return out


def _est_job(a: tuple[str, float, str]) -> EstimationRun:
    return run_estimation(*a)


def _imp_job(a: tuple[str, float, str, float, int, str]) -> ImpactRun:
    return run_impact(*a)


@dataclass(frozen=True, slots=True)
class Study:
    estimation: list[EstimationRun]
    impacts: list[ImpactRun]
    seeds: int
    wall_s: float


def study(seeds: int = 3, workers: int = 2, speeds: tuple[float, ...] = SPEEDS_M_S,
          rates: tuple[float, ...] = RATES_HZ, foam_seeds: int | None = None) -> Study:
    """Estimation on force-step(-noisy); straight rigid impacts with both IMUs; straight foam impacts
    (~9 ms contacts) with the ICM-42688."""
    t0 = time.perf_counter()
    cs = combos(rates)
    est_jobs = [(s, r, k) for s in ("force-step", "force-step-noisy") for r, k in cs]
    fs = seeds if foam_seeds is None else foam_seeds
    imp_jobs = [(imu, r, k, v, seed, "polycarbonate") for imu in IMUS for r, k in cs for v in speeds
                for seed in range(seeds)]
    imp_jobs += [("icm42688", r, k, v, seed, "foam") for r, k in cs for v in speeds for seed in range(fs)]
    if workers <= 1:
        est, imp = [_est_job(a) for a in est_jobs], [_imp_job(a) for a in imp_jobs]
    else:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            est_f = ex.map(_est_job, est_jobs)
            imp_f = ex.map(_imp_job, imp_jobs, chunksize=4)
            est, imp = list(est_f), list(imp_f)
    return Study(est, imp, seeds, time.perf_counter() - t0)


def summarise_impacts(runs: list[ImpactRun]) -> list[dict[str, Any]]:
    rows = []
    order = {k.value: i for i, k in enumerate(StreamKind)}
    for key in sorted({(r.material, r.imu, -r.rate_hz, order[r.kind]) for r in runs}):
        rs = [r for r in runs if (r.material, r.imu, -r.rate_hz, order[r.kind]) == key]
        ok = [r for r in rs if r.detected]

        def agg(f: str, fn: Any = np.mean, rs_: list[ImpactRun] = ok) -> float:
            v = np.array([abs(getattr(r, f)) for r in rs_])
            v = v[np.isfinite(v)]
            return float(fn(v)) if len(v) else math.nan

        jv = [r.velocity_impulse_ratio for r in rs if math.isfinite(r.velocity_impulse_ratio)]
        rows.append({
            "material": key[0], "imu": key[1], "rate_hz": -key[2], "kind": rs[0].kind, "runs": len(rs),
            "detected": len(ok), "missed_speeds": sorted({r.speed_m_s for r in rs if not r.detected}),
            "delay_mean_ms": 1e3 * agg("delay_s"), "delay_max_ms": 1e3 * agg("delay_s", np.max),
            "angle_mean_deg": agg("normal_error_deg"), "angle_max_deg": agg("normal_error_deg", np.max),
            "d_mean_cm": 100 * agg("plane_distance_m"), "cp_mean_cm": 100 * agg("contact_point_error_m"),
            "cp_max_cm": 100 * agg("contact_point_error_m", np.max),
            "impulse_ratio_min": float(min((r.impulse_ratio for r in ok), default=math.nan)),
            "impulse_ratio_max": float(max((r.impulse_ratio for r in ok), default=math.nan)),
            "extra": sum(r.extra_events for r in rs),
            "class_ok": sum(r.surface_class == _CLASS_OF[r.material] for r in ok),
            "pulse_mean_ms": 1e3 * float(np.mean([r.pulse_s for r in rs])),
            "velocity_ratio_min": float(min(jv, default=math.nan)),
            "velocity_ratio_max": float(max(jv, default=math.nan)),
        })
    return rows


_CLASS_OF = {"polycarbonate": "rigid", "foam": "compliant"}


# ------------------------------------------------------------------ the page

def _f(x: Any, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{nd}f}"


def _cpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or platform.machine()


def _label(rate_hz: float, kind: str) -> str:
    return "all (one stream)" if rate_hz >= SENSOR_RATE_HZ else KIND_LABEL[StreamKind(kind)]


def _impact_table(rows: list[dict[str, Any]]) -> list[str]:
    L = ["| IMU | R Hz | stream | detected | delay mean / max ms | normal error mean / max ° | \\|d\\| mean cm "
         "| contact point mean / max cm | impulse ratio min–max | class right | velocity Δp ratio min–max "
         "| extra events |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        miss = f" (missed at {', '.join(f'{v:g}' for v in r['missed_speeds'])} m/s)" if r["missed_speeds"] else ""
        L.append(f"| {r['imu']} | {r['rate_hz']:g} | {_label(r['rate_hz'], r['kind'])} "
                 f"| {r['detected']}/{r['runs']}{miss} "
                 f"| {_f(r['delay_mean_ms'], 1)} / {_f(r['delay_max_ms'], 1)} "
                 f"| {_f(r['angle_mean_deg'], 3)} / {_f(r['angle_max_deg'], 3)} | {_f(r['d_mean_cm'], 2)} "
                 f"| {_f(r['cp_mean_cm'], 2)} / {_f(r['cp_max_cm'], 2)} "
                 f"| {_f(r['impulse_ratio_min'], 2)}–{_f(r['impulse_ratio_max'], 2)} "
                 f"| {r['class_ok']}/{r['detected']} "
                 f"| {_f(r['velocity_ratio_min'], 2)}–{_f(r['velocity_ratio_max'], 2)} | {r['extra']} |")
    return L


def markdown(st: Study, *, command: str, workers: int, findings: str = "") -> str:
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    speeds = sorted({r.speed_m_s for r in st.impacts})
    L = [
        "# IMU stream rate and kind",
        "",
        f"Produced by `{command}` on {now} (machine: {_cpu()}, {workers} workers, Python "
        f"{platform.python_version()}; {st.wall_s:.0f} s). Code: `companion/evaluate/imu_rates.py`; test: "
        "`tests/unit/test_imu_rates.py`.",
        "",
        "The IMU samples at 1 kHz; the autopilot streams HIGHRES_IMU at R Hz as",
        "",
        "- **mean**: the mean of the 1 kHz samples since the previous message (delta velocity and delta",
        "  angle over the message interval; the simulator's PX4 personality);",
        "- **decimated**: the latest 1 kHz sample, every k-th (the simulator's ArduPilot personality);",
        "  the k − 1 samples in between never reach the companion;",
        f"- **latest {PX4_INTEG_WINDOW_MS} ms mean** (R < 200 Hz only): the mean of the latest "
        f"{PX4_INTEG_WINDOW_MS} samples before each message — PX4's",
        "  `sensor_combined` at its default IMU_INTEG_RATE (200 Hz) streamed below that rate (see",
        "  `companion/io/decode.py`): at 100 Hz half of each interval is seen, at 50 Hz a quarter.",
        "",
        "The estimator treats each ImuSample as the mean over its interval, which only the first kind is.",
        "The driver is `RateHarness`: `companion evaluate`'s Harness with the IMU at 1 kHz and the stream",
        "in front of the pipeline; attitude arrives with every IMU message, motor outputs at 1 kHz, local",
        "position at 50 Hz. At 1000 Hz the kinds are one stream. Gains K_I^f = "
        f"{K_FORCE:g}, K_I^m = {K_TORQUE:g} rad/s (1/K = {1 / K_FORCE:.4f} s and {1 / K_TORQUE:.4f} s); "
        "supervisor defaults.",
        "",
        "## Estimation",
        "",
        "`force-step` (ideal IMU, ideal motors) and `force-step-noisy` (ICM-42688 noise and biases, motor lag):",
        "1 N steps along x and z, a 0.02 N m yaw step, hover in between. τ: first-order fits (expected 1/K);",
        "steady: |gain − 1| over the last second of each step; hover |f̂| RMS over the quiet hover; RMSE",
        "against the ideal first-order response of the truth; collision events (there is no impact: 0 is",
        "right).",
        "",
        "| scenario | R Hz | stream | τ f_x s | τ f_z s | τ m_z s | steady f_x | steady f_z | steady m_z "
        "| hover \\|f̂\\| RMS N | RMSE vs ideal N | collisions |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = {k.value: i for i, k in enumerate(StreamKind)}
    for r in sorted(st.estimation, key=lambda r: (r.scenario, -r.rate_hz, order[r.kind])):
        L.append(f"| {r.scenario} | {r.rate_hz:g} | {_label(r.rate_hz, r.kind)} | {_f(r.tau_fx_s, 4)} "
                 f"| {_f(r.tau_fz_s, 4)} | {_f(r.tau_mz_s, 4)} | {100 * r.steady_fx_err:.2f} % "
                 f"| {100 * r.steady_fz_err:.2f} % | {100 * r.steady_mz_err:.2f} % | {_f(r.hover_force_rms_n, 4)} "
                 f"| {_f(r.force_rmse_vs_ideal_n, 4)} | {r.collision_events} |")
    rows = summarise_impacts(st.impacts)
    rigid = [r for r in rows if r["material"] == "polycarbonate"]
    foam = [r for r in rows if r["material"] == "foam"]
    pulse_r = np.mean([r["pulse_mean_ms"] for r in rigid]) if rigid else math.nan
    pulse_f = np.mean([r["pulse_mean_ms"] for r in foam]) if foam else math.nan
    L += [
        "",
        "## Supervision: straight impacts",
        "",
        "The Fig. 7 `straight` set-up (`companion/evaluate/fig7.py`): the vehicle at speed "
        f"({', '.join(f'{v:g}' for v in speeds)} m/s) flies along +x into a frictionless plane; "
        f"{st.seeds} seeds per speed (random lateral/height offsets and plane distance, so the impact falls at "
        "a random phase of the stream). Detected: a collision event between one stream period before the",
        "truth contact and 5 periods + 10 ms after it ends. Delay: event time − truth contact start. Normal",
        "error: angle between the event's plane normal and the true one; d = nᵀ(r_p − o) as in Fig. 7; contact",
        "point: |r̂_c − r_c| in body axes; impulse ratio: |event impulse| / truth impulse (1 is right); class",
        "right: rigid for the polycarbonate, compliant for the foam. The event's impulse is summed over the",
        "isolation window, max(1 ms, one sample): for the ~9 ms foam contact at 1000 and 250 Hz that is only",
        "part of it (ratio < 1 by design), at 100 and 50 Hz the whole contact. Velocity Δp ratio: m nᵀ(v_after −",
        "v_before) / truth impulse from the autopilot's 50 Hz velocity estimate around the contact (not used",
        "by the companion: what the linear momentum, a state the autopilot integrates from every sensor",
        "sample, still carries).",
        "",
        f"### Rigid (polycarbonate, contacts {pulse_r:.2f} ms on average)",
        "",
        *_impact_table(rigid),
        "",
        f"### Compliant (foam, ICM-42688, contacts {pulse_f:.1f} ms on average)",
        "",
        *_impact_table(foam),
        "",
    ]
    if findings:
        L += [findings, ""]
    return "\n".join(L)


def build(out_dir: Path, seeds: int = 8, workers: int = 2) -> Path:
    st = study(seeds=seeds, workers=workers)
    out_dir.mkdir(parents=True, exist_ok=True)
    cmd = f"python -m companion.evaluate.imu_rates --out {out_dir} --seeds {seeds} --workers {workers}"
    path = out_dir / "IMU_RATES.md"
    path.write_text(markdown(st, command=cmd, workers=workers, findings=findings(st)))
    return path


def _pool(rows: list[dict[str, Any]], material: str, rate: float, kind: str) -> dict[str, Any]:
    """One (material, rate, kind) cell over both IMUs."""
    rs = [r for r in rows if r["material"] == material and r["rate_hz"] == rate and r["kind"] == kind]
    if not rs:
        return {"detected": 0, "runs": 0}

    def mx(k: str) -> float:
        v = [r[k] for r in rs if math.isfinite(r[k])]
        return max(v) if v else math.nan

    def mn(k: str) -> float:
        v = [r[k] for r in rs if math.isfinite(r[k])]
        return min(v) if v else math.nan

    return {"detected": sum(r["detected"] for r in rs), "runs": sum(r["runs"] for r in rs),
            "angle_max": mx("angle_max_deg"), "cp_max": mx("cp_max_cm"), "delay_max": mx("delay_max_ms"),
            "j_min": mn("impulse_ratio_min"), "j_max": mx("impulse_ratio_max"), "extra": sum(r["extra"] for r in rs),
            "class_ok": sum(r["class_ok"] for r in rs)}


def findings(st: Study) -> str:
    """The page's conclusions, with the figures taken from this run."""
    rows = summarise_impacts(st.impacts)
    rates = sorted({r.rate_hz for r in st.impacts}, reverse=True)
    low = [r for r in rates if r < SENSOR_RATE_HZ]
    M, D, W = StreamKind.MEAN.value, StreamKind.DECIMATED.value, StreamKind.WINDOW.value

    def det(mat: str, r: float, k: str) -> str:
        c = _pool(rows, mat, r, k)
        return f"{c['detected']}/{c['runs']}" if c["runs"] else "–"

    est = st.estimation
    tau_f = max(abs(x * K_FORCE - 1.0) for e in est for x in (e.tau_fx_s, e.tau_fz_s) if math.isfinite(x))
    tau_m = max(abs(e.tau_mz_s * K_TORQUE - 1.0) for e in est if math.isfinite(e.tau_mz_s))
    steady = max(max(e.steady_fx_err, e.steady_fz_err, e.steady_mz_err) for e in est)
    noisy = [e.hover_force_rms_n for e in est if e.scenario == "force-step-noisy"]
    cols = sum(e.collision_events for e in est)
    at_low = [e for e in est if e.rate_hz == min(rates) and math.isfinite(e.tau_fz_s)]
    tau_z_pt = max((e.tau_fz_s * K_FORCE - 1.0 for e in at_low if e.kind != M), default=math.nan)
    tau_z_mean = max((e.tau_fz_s * K_FORCE - 1.0 for e in at_low if e.kind == M), default=math.nan)
    means = [_pool(rows, "polycarbonate", r, M) for r in rates]
    m_det = sum(c["detected"] for c in means)
    m_runs = sum(c["runs"] for c in means)
    m_ang = max(c["angle_max"] for c in means)
    m_j = (min(c["j_min"] for c in means), max(c["j_max"] for c in means))
    m_cp = max(c["cp_max"] for c in means)
    delays = ", ".join(f"{_pool(rows, 'polycarbonate', r, M)['delay_max']:.1f} ms at {r:g} Hz" for r in low)
    cls50 = _pool(rows, "polycarbonate", min(rates), M)
    foam50 = _pool(rows, "foam", min(rates), M)
    dec = {r: _pool(rows, "polycarbonate", r, D) for r in low}
    win = {r: _pool(rows, "polycarbonate", r, W) for r in low if _pool(rows, "polycarbonate", r, W)["runs"]}
    jv = [r.velocity_impulse_ratio for r in st.impacts if math.isfinite(r.velocity_impulse_ratio)]
    pulse = np.mean([r.pulse_s for r in st.impacts if r.material == "polycarbonate"]) * 1e3
    extra = sum(r["extra"] for r in rows)
    L = [
        "## Findings",
        "",
        f"- **Estimation does not depend on the stream kind or rate.** Over every row: force time constants within "
        f"{100 * tau_f:.1f} % of 1/K_I^f, yaw within {100 * tau_m:.1f} % of 1/K_I^m, steady-state errors ≤ "
        f"{100 * steady:.2f} %, hover |f̂| RMS {min(noisy):.4f}–{max(noisy):.4f} N with the ICM-42688, "
        f"{cols} collision events. A decimated sample carries the full 1 kHz noise (√k times the mean's), but at "
        "K_I^f = 3 rad/s the hover error is set by biases and the attitude estimate, not by accelerometer white "
        "noise. The largest effect is the z step's time constant at "
        f"{min(rates):g} Hz on point-like streams ({100 * tau_z_pt:+.1f} %; the mean stream "
        f"{100 * abs(tau_z_mean):.1f} % off): the control force changes within an interval after the step, and "
        "the estimator takes its exact mean from the 1 kHz motor outputs but only one point of the specific force.",
        f"- **Interval-mean streams detect every rigid impact at every rate** ({m_det}/{m_runs}), normal error ≤ "
        f"{m_ang:.2f}°, impulse ratio {m_j[0]:.2f}–{m_j[1]:.2f}, contact point within {m_cp:.2f} cm. A lower rate "
        f"costs delay (at most one period plus the pulse: {delays}) and, at {min(rates):g} Hz, classification: "
        "one sample is longer than the classifier's 15 ms soft limit, so every impact is called soft "
        f"({cls50['class_ok']}/{cls50['detected']} rigid impacts classified rigid, "
        f"{foam50['class_ok']}/{foam50['detected']} foam impacts compliant).",
        f"- **Decimated streams lose rigid impacts.** A {pulse:.1f} ms contact touches about two 1 kHz samples; a "
        "decimated stream sends one in k, so about 2/k of the impacts are seen: detected "
        + ", ".join(f"{dec[r]['detected']}/{dec[r]['runs']} at {r:g} Hz" for r in low) + " (both IMUs). "
        "A seen one is the one sample on the pulse, held by the estimator for the whole interval: the impulse is "
        "off by up to k (ratios " + ", ".join(f"{dec[r]['j_min']:.2f}–{dec[r]['j_max']:.2f} at {r:g} Hz"
                                               for r in low) + "), the contact point by up to "
        f"{max(dec[r]['cp_max'] for r in low):.0f} cm, and the classification is unreliable. A missed impact "
        f"leaves no trace at all (no late or spurious event: {extra} extra events in the whole study).",
    ]
    if win:
        L.append("- **PX4 below its IMU_INTEG_RATE** (the latest 5 ms mean) sits in between: detected "
                 + ", ".join(f"{c['detected']}/{c['runs']} at {r:g} Hz" for r, c in win.items()) + ".")
    fd = {r: _pool(rows, "foam", r, D) for r in low}
    if any(c["runs"] for c in fd.values()):
        foam_ms = 1e3 * float(np.mean([r.pulse_s for r in st.impacts if r.material == "foam"]))
        L.append(f"- **Compliant impacts** (foam, ~{foam_ms:.0f} ms) last several stream periods, so decimation "
                 "matters less: detected "
                 + ", ".join(f"{fd[r]['detected']}/{fd[r]['runs']} at {r:g} Hz" for r in low)
                 + " decimated, every one with the mean stream; the contact point still degrades "
                 f"(up to {max(fd[r]['cp_max'] for r in low):.0f} cm decimated).")
    L += [
        f"- **What physics allows.** Point samples of the specific force carry nothing of a pulse that falls "
        "between them, and of a seen pulse not its width: no processing of the IMU stream recovers a missed "
        "impact or the impulse of a seen one, so the companion's input handling is left as it is (it would "
        "only trade one error for another). Two states still carry the impact, because the autopilot integrates "
        "them from every sensor sample: the body rate (the hybrid estimator's torque channel differences I ω "
        "between samples, so a point sample of ω loses nothing there) and the velocity — m nᵀΔv from the autopilot's "
        f"50 Hz velocity estimate around the contact gives the impulse to {min(jv):.2f}–{max(jv):.2f} of the "
        "truth in every run, whatever the IMU stream. Using it (a linear-momentum channel on LOCAL_POSITION_NED "
        "velocity for the supervisor's impulse and a velocity-jump detection, late by up to one position "
        "period) is a change of `companion/core/estimation` and the supervisor, not an input filter; the "
        "simulator's velocity estimate is the truth plus white noise, so a real EKF's response to an impact "
        "would have to be checked first.",
        "",
        "## Recommendation",
        "",
        "- **PX4**: request HIGHRES_IMU at or above IMU_INTEG_RATE (200 Hz by default; 250 Hz is fine — a repeated "
        "`sensor_combined` sample has the same timestamp and is skipped as a non-positive interval), on a link "
        "with headroom (messages lost on the link are intervals lost, like decimation). Every integration "
        "interval then reaches the companion and the stream is the interval-mean one above: every rigid impact "
        "detected, normal error well under 1°. At 100 or 50 Hz it is the latest-5-ms stream (impacts missed); "
        "IMU_INTEG_RATE could be lowered to the stream rate instead, but it also sets PX4's attitude-estimate "
        "rate. Keep the stream above ~70 Hz for classification.",
        "- **ArduPilot**: its HIGHRES_IMU is one sample per message (the simulator's personality: decimated) and "
        "250 Hz is the most it honours; request 250 Hz. The estimated wrench (interaction control) is as good as "
        "with PX4; collision detection of rigid impacts is best effort (about half missed at 250 Hz, most at "
        "100/50 Hz) and the isolation and class of a seen one are unreliable; compliant impacts are detected "
        "at 250 and 100 Hz. Where rigid collisions must be caught, use PX4's averaged stream. ArduPilot also "
        "low-passes the stream (INS_ACCEL_FILTER, 20 Hz on Copter), which the simulator does not model: that "
        "spreads a pulse over tens of milliseconds (seen, but late and smeared, and the companion would have "
        "to filter its modelled input alike); not measured here.",
    ]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.evaluate.imu_rates",
                                 description="IMU stream rate and kind: accuracy tables (docs/IMU_RATES.md)")
    ap.add_argument("--out", type=Path, default=Path("docs"))
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    print(build(a.out, seeds=a.seeds, workers=a.workers))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
