"""Impacts beyond the paper's Fig. 7: oblique, frictional, on every airframe, walls, ceilings and boxes.

One run: the vehicle, already at speed, flies into one surface whose normal is ``angle_deg`` off the
direction of flight, with Coulomb coefficient ``friction``; impacts up to ``AFTER_IMPACT_S`` after the
first touch are scored, so that rebounds and cartwheels count too (the run lasts ``SETTLE_S`` longer). Every truth
contact episode with the surface at >= 0.3 m/s (``sim/truth.py``: its first point, normal and
time) must be reported as its own collision event: matched one to one, in time order, to the first
unused event from one IMU period before to five periods (+10 ms) after it. Scored per impact: the
normal error of the reported normal and of the raw impulse direction, whether the stated
``normal_uncertainty_deg`` covers the true normal, and the contact point's error (body axes):
against the truth's first point, and against the truth's centre of pressure (where the truth's
contact wrench over the ``CENTRE_OF_PRESSURE_PERIODS`` IMU samples the isolation sums, the one whose
interval holds the onset and the next, acts on the surface). The two differ when several points touch at once (a level
vehicle's flat top on a ceiling): a single wrench locates only their centre of pressure, and which of
them the truth lists first is arbitrary.

Surfaces: ``wall`` (a vertical plane, the slip sideways), ``ceiling`` (a horizontal plane above,
flown into upwards and forwards), ``box`` (the side of a 2 m box turned about z). The surface's
azimuth is turned so that one arm tip leads (no two tips touch at once by construction) plus a
random ±10°.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.config.vehicle import load_vehicle
from companion.core.estimation import EstimatorParams
from companion.core.frames import quat_to_rot
from companion.core.pipeline import PipelineConfig
from companion.core.supervision.events import CollisionEvent
from companion.evaluate.harness import Harness
from companion.evaluate.metrics import IMPACT_MIN_SPEED_M_S
from sim.scenario import parse_scenario
from sim.truth import TRUTH_COLUMNS

SURFACES = ("wall", "ceiling", "box")
ANGLES_DEG = (0.0, 20.0, 40.0, 60.0)
FRICTIONS = (0.0, 0.3, 0.6)
NORMAL_SPEEDS_M_S = (0.5, 1.0)  # approach speed along the normal (the flight speed is this / cos(angle))
IMUS = (("ideal", 1000.0), ("icm42688", 250.0))
SHIPPED_AIRFRAMES = ("paper-quad", "hummingbird", "hexa-x")
HEAVY_AIRFRAME = "x500-3kg"  # issue 13's ~3 kg airframe (configs/vehicles/x500-3kg.toml), swept when present
APPROACH_GAP_M = 0.3  # normal distance from the leading tip to the surface at the start
AFTER_IMPACT_S = 0.6  # truth impacts are scored up to this long after the first touch ...
SETTLE_S = 0.3  # ... and the run goes on this much longer, so that the last one's pulse ends (its event)
AZIMUTH_JITTER_DEG = 10.0
MATCH_LATE_PERIODS = 5
MATCH_LATE_EXTRA_S = 0.01
MATERIAL = "polycarbonate"  # rigid; its friction is overridden per cell
CENTRE_OF_PRESSURE_PERIODS = 2  # the isolation's window: the impact's first sample and the one after detection
MULTI_POINT_M = 0.01  # a centre of pressure this far from the first point: several points touched at once


def airframes(config_dir: Path | None = None) -> tuple[str, ...]:
    """The shipped airframes, and the heavy one when its vehicle file exists."""
    from companion.config.paths import config_root

    root = config_dir if config_dir is not None else config_root() / "vehicles"
    heavy = (HEAVY_AIRFRAME,) if (root / f"{HEAVY_AIRFRAME}.toml").exists() else ()
    return SHIPPED_AIRFRAMES + heavy


@dataclass(frozen=True, slots=True)
class RunCell:
    """The sweep cell and seed a score belongs to (the first fields of every score)."""

    airframe: str
    surface: str
    angle_deg: float
    friction: float
    imu: str
    seed: int


@dataclass(frozen=True, slots=True)
class ImpactScore(RunCell):
    impact_speed_m_s: float
    t_truth_s: float
    detected: bool
    normal_error_deg: float  # reported normal vs truth (nan when missed)
    raw_normal_error_deg: float  # impulse direction vs truth
    uncertainty_deg: float
    covered: bool
    point_error_m: float  # contact point against the truth's first point, body axes
    first: bool  # the run's first impact
    cop_error_m: float = math.nan  # contact point against the truth's centre of pressure, body axes
    multi_point: bool = False  # the centre of pressure is MULTI_POINT_M or more from the first point


@dataclass(frozen=True, slots=True)
class MapScore(RunCell):
    """The contact map after one run: its most-touched surface against the true plane."""

    hits: int
    normal_source: str  # impulse | line | points (contact_map.py)
    normal_error_deg: float  # the map's normal for that surface
    impulse_normal_error_deg: float  # the mean of its collisions' normals (what the map had without the points)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / float(np.linalg.norm(v))


def _leading_azimuth(points_b: np.ndarray) -> float:
    """Azimuth (rad) of the outermost horizontal contact point nearest the nose: a surface facing it is
    touched by that one point first."""
    r = np.hypot(points_b[:, 0], points_b[:, 1])
    outer = points_b[r >= r.max() - 1e-6]
    az = np.arctan2(outer[:, 1], outer[:, 0])
    return float(az[np.argmin(np.abs(az))])


def impact_scenario(airframe: str, surface: str, angle_deg: float, friction: float, imu: str, imu_rate_hz: float,
                    seed: int, normal_speed_m_s: float) -> tuple[dict[str, Any], float]:
    """The scenario dict and the time of the first touch (s)."""
    if surface not in SURFACES:
        raise ValueError(f"unknown surface {surface!r}; known: {SURFACES}")
    veh = load_vehicle(airframe)
    pts = np.asarray(veh.contact_points_b, dtype=float)
    rng = np.random.default_rng(seed)
    th = math.radians(angle_deg)
    speed = normal_speed_m_s / math.cos(th)
    x0 = np.array([0.0, rng.uniform(-0.05, 0.05), -1.5 + rng.uniform(-0.05, 0.05)])
    if surface == "ceiling":
        # the surface above, its normal down (+z); the vehicle climbs into it and forwards (the slip along +x)
        n = np.array([0.0, 0.0, 1.0])
        tang = np.array([1.0, 0.0, 0.0])
    else:
        az = _leading_azimuth(pts) + math.radians(rng.uniform(-AZIMUTH_JITTER_DEG, AZIMUTH_JITTER_DEG))
        facing = np.array([math.cos(az), math.sin(az), 0.0])  # from the vehicle toward the surface
        n = -facing
        sgn = 1.0 if rng.uniform() < 0.5 else -1.0
        tang = sgn * np.array([-math.sin(az), math.cos(az), 0.0])
    d = _unit(-math.cos(th) * n + math.sin(th) * tang)  # direction of flight
    extent = float(np.max(pts @ -n))  # the leading point's reach toward the surface (level attitude)
    p0 = x0 - n * (extent + APPROACH_GAP_M)
    t_hit = APPROACH_GAP_M / normal_speed_m_s
    t_end = t_hit + AFTER_IMPACT_S
    v0 = speed * d
    far = x0 + v0 * (t_end + 1.0)
    obstacle: dict[str, Any] = {"name": "surface", "material": MATERIAL, "friction": friction}
    if surface == "box":
        half = 1.0
        obstacle.update({"type": "box", "center_ned_m": list(p0 - n * half), "size_m": [2 * half] * 3,
                         "yaw_deg": math.degrees(math.atan2(-n[1], -n[0]))})
    else:
        obstacle.update({"type": "plane", "point_ned_m": list(p0), "normal_ned": list(n)})
    sc = {
        "name": f"impact-{airframe}-{surface}-{angle_deg:g}-{friction:g}", "vehicle": airframe,
        "duration_s": t_end + SETTLE_S, "seed": seed,
        "initial": {"state": "hover", "pos_ned_m": list(x0), "vel_ned_m_s": list(v0)},
        "reference": {"waypoints": [
            {"t_s": 0.0, "pos_ned_m": list(x0), "vel_ned_m_s": list(v0)},
            {"t_s": t_end + 1.0, "pos_ned_m": list(far), "vel_ned_m_s": list(v0)},
        ]},
        "imu": {"profile": imu, "rate_hz": imu_rate_hz},
        "obstacles": [obstacle],
    }
    return sc, t_hit


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, float(a @ b) / float(np.linalg.norm(a) * np.linalg.norm(b))))))


def centre_of_pressure_b(truth: np.ndarray, t_start_s: float, window_s: float, point_b: np.ndarray,
                         normal_ned: np.ndarray) -> np.ndarray | None:
    """Where the truth's contact wrench over ``(t_start_s, t_start_s + window_s]`` acts on the surface, in body
    axes at the onset: its line of action (the mean force and body torque, ``sim/truth.py`` rows) met with the
    surface's plane through ``point_b`` (normal ``normal_ned``). None without a force or for a line along the
    plane."""
    c = {k: i for i, k in enumerate(TRUTH_COLUMNS)}
    t = truth[:, c["t_s"]]
    rows = truth[(t > t_start_s + 1e-9) & (t <= t_start_s + window_s + 1e-9)]
    if len(rows) == 0:
        return None
    i0 = c["q_w"]
    R = quat_to_rot(rows[0, i0:i0 + 4])
    f_b = R.T @ rows[:, c["force_ext_ned_x"]:c["force_ext_ned_x"] + 3].sum(axis=0)
    m_b = rows[:, c["torque_ext_b_x"]:c["torque_ext_b_x"] + 3].sum(axis=0)
    ff = float(f_b @ f_b)
    n_b = R.T @ normal_ned
    if not ff > 0.0:
        return None
    p0 = np.cross(f_b, m_b) / ff
    d = f_b / math.sqrt(ff)
    den = float(n_b @ d)
    if abs(den) < 1e-6:
        return None
    return p0 + (float(n_b @ (point_b - p0)) / den) * d


def run_impacts(airframe: str, surface: str, angle_deg: float, friction: float, imu: str, imu_rate_hz: float,
                seed: int, normal_speed_m_s: float = NORMAL_SPEEDS_M_S[0],
                config: PipelineConfig | None = None) -> list[ImpactScore]:
    """One run, every truth impact >= 0.3 m/s scored."""
    return run_with_map(airframe, surface, angle_deg, friction, imu, imu_rate_hz, seed, normal_speed_m_s, config)[0]


def run_with_map(airframe: str, surface: str, angle_deg: float, friction: float, imu: str, imu_rate_hz: float,
                 seed: int, normal_speed_m_s: float = NORMAL_SPEEDS_M_S[0],
                 config: PipelineConfig | None = None) -> tuple[list[ImpactScore], MapScore | None]:
    """One run: every truth impact >= 0.3 m/s scored, and the contact map's plane (None: nothing mapped)."""
    spec, t_hit = impact_scenario(airframe, surface, angle_deg, friction, imu, imu_rate_hz, seed, normal_speed_m_s)
    t_score_end = t_hit + AFTER_IMPACT_S
    sc = parse_scenario(spec)
    cfg = config or PipelineConfig(estimator_params=EstimatorParams(k_i_force_rad_s=3.0, k_i_torque_rad_s=12.0))
    h = Harness(sc, cfg)
    events: list[CollisionEvent] = []
    h.output_listeners.append(lambda out: events.extend(e for e in out.events if isinstance(e, CollisionEvent)))
    n_max = round(sc.duration_s / h.sim.dt_s)
    done = 0
    while done < n_max:
        done += h.step(n_max - done)
    h.sim.finish()
    period = 1.0 / imu_rate_hz
    surfaces = h.pipeline.supervisor.map.surfaces
    mapped = None
    truth_eps = [e for e in h.sim.episodes if e.obstacle == "surface"]
    if surfaces and truth_eps:
        top = max(surfaces, key=lambda x: x.hits)
        n_surf = np.asarray(truth_eps[0].surface_normal_ned, dtype=float)
        imp_n = top.impulse_normal_ned if top.impulse_normal_ned is not None else top.normal_ned
        mapped = MapScore(airframe, surface, angle_deg, friction, imu, seed, top.hits, top.normal_source,
                          _angle_deg(n_surf, np.asarray(top.normal_ned)), _angle_deg(n_surf, np.asarray(imp_n)))
    eps = sorted((e for e in h.sim.episodes if e.obstacle == "surface" and e.impact_speed_m_s >= IMPACT_MIN_SPEED_M_S
                  and e.t_start_s <= t_score_end), key=lambda e: e.t_start_s)
    used: set[int] = set()
    out: list[ImpactScore] = []
    truth = h.sim.truth.data if h.sim.truth is not None else np.zeros((0, 1))
    for k, ep in enumerate(eps):
        match = None
        for i, ev in enumerate(events):
            if i not in used and ep.t_start_s - period <= ev.t_s <= ep.t_start_s + MATCH_LATE_PERIODS * period \
                    + MATCH_LATE_EXTRA_S:
                match = i
                break
        n_true = np.asarray(ep.surface_normal_ned, dtype=float)
        if match is None:
            out.append(ImpactScore(airframe, surface, angle_deg, friction, imu, seed, ep.impact_speed_m_s,
                                   ep.t_start_s, False, math.nan, math.nan, math.nan, False, math.nan, k == 0))
            continue
        used.add(match)
        ev = events[match]
        err = _angle_deg(n_true, np.asarray(ev.plane_normal_ned))
        raw = _angle_deg(n_true, np.asarray(ev.impulse_direction_ned)) \
            if all(math.isfinite(x) for x in ev.impulse_direction_ned) else err
        unc = ev.normal_uncertainty_deg
        pb = np.asarray(ep.point_b, dtype=float)
        perr = float(np.linalg.norm(np.asarray(ev.contact_point_b) - pb))
        # the IMU samples the isolation sums: the one whose interval holds the onset, and the next
        t_sample = math.ceil(ep.t_start_s / period - 1e-9) * period
        cop = centre_of_pressure_b(truth, t_sample - period, CENTRE_OF_PRESSURE_PERIODS * period, pb, n_true)
        cop_err = float(np.linalg.norm(np.asarray(ev.contact_point_b) - cop)) if cop is not None else perr
        multi = cop is not None and float(np.linalg.norm(cop - pb)) >= MULTI_POINT_M
        out.append(ImpactScore(airframe, surface, angle_deg, friction, imu, seed, ep.impact_speed_m_s, ep.t_start_s,
                               True, err, raw, unc, bool(err <= unc), perr, k == 0, cop_err, multi))
    return out, mapped


Job = tuple[str, str, float, float, str, float, int, float]


def jobs(seeds: int, frames: tuple[str, ...] | None = None) -> list[Job]:
    """Every cell: airframe x surface x angle x friction x IMU, ``seeds`` runs each (alternating normal speeds)."""
    frames = frames if frames is not None else airframes()
    return [(a, s, ang, mu, imu, rate, seed, NORMAL_SPEEDS_M_S[seed % len(NORMAL_SPEEDS_M_S)])
            for imu, rate in IMUS for a in frames for s in SURFACES for ang in ANGLES_DEG for mu in FRICTIONS
            for seed in range(seeds)]


def job(args: Job) -> tuple[list[ImpactScore], MapScore | None]:
    return run_with_map(*args)


def summarise(scores: list[ImpactScore], keys: tuple[str, ...]) -> list[dict[str, Any]]:
    """Per cell of ``keys`` (ImpactScore field names): detection, median errors, coverage."""
    cells: dict[tuple[Any, ...], list[ImpactScore]] = {}
    for s in scores:
        cells.setdefault(tuple(getattr(s, k) for k in keys), []).append(s)
    rows = []
    for key in sorted(cells):
        ss = cells[key]
        det = [s for s in ss if s.detected]
        row: dict[str, Any] = dict(zip(keys, key, strict=True))
        row.update({
            "impacts": len(ss), "detected": len(det),
            "median_normal_error_deg": float(np.median([s.normal_error_deg for s in det])) if det else math.nan,
            "p95_normal_error_deg": float(np.percentile([s.normal_error_deg for s in det], 95)) if det else math.nan,
            "median_raw_error_deg": float(np.median([s.raw_normal_error_deg for s in det])) if det else math.nan,
            "median_uncertainty_deg": float(np.median([s.uncertainty_deg for s in det])) if det else math.nan,
            "coverage": sum(s.covered for s in det) / len(det) if det else math.nan,
            "median_point_error_m": float(np.median([s.point_error_m for s in det])) if det else math.nan,
            "p95_point_error_m": float(np.percentile([s.point_error_m for s in det], 95)) if det else math.nan,
            "median_cop_error_m": float(np.median([s.cop_error_m for s in det])) if det else math.nan,
            "p95_cop_error_m": float(np.percentile([s.cop_error_m for s in det], 95)) if det else math.nan,
            "multi_point": sum(s.multi_point for s in det),
        })
        rows.append(row)
    return rows
