"""Scores against the simulator's truth: estimation errors, step responses,
collision/contact/take-off/landing matching."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.core.frames import quat_to_rot_batch
from companion.core.supervision.events import CollisionEvent, ContactEvent, Event, EventType, LandingEvent, TakeoffEvent
from sim.scenario import Scenario
from sim.simulator import Simulator
from sim.truth import ContactEpisode

IMPACT_MIN_SPEED_M_S = 0.3


def truth_at(sim: Simulator, t: np.ndarray) -> dict[str, np.ndarray]:
    """Truth columns interpolated (zero-order, the row ending at or after t) at times t."""
    tr = sim.truth
    assert tr is not None
    tt = tr.column("t_s")
    idx = np.clip(np.searchsorted(tt, t - 1e-9), 0, len(tt) - 1)
    d = tr.data[idx]
    cols = {n: d[:, i] for i, n in enumerate(tr.columns)}
    return cols


def ideal_lowpass(t: np.ndarray, x: np.ndarray, k: float) -> np.ndarray:
    """The exact first-order response d/dt y = k (x - y) of a piecewise-constant x sampled at t."""
    y = np.zeros_like(x)
    for i in range(1, len(t)):
        a = -math.expm1(-k * (t[i] - t[i - 1]))
        y[i] = y[i - 1] + a * (x[i] - y[i - 1])
    return y


def truth_wrench_ned(sim: Simulator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tr = sim.truth
    assert tr is not None
    t = tr.column("t_s")
    f = tr.data[:, 14:17]
    mb = tr.data[:, 17:20]
    q = tr.data[:, 7:11]
    m = np.einsum("nij,nj->ni", quat_to_rot_batch(q), mb)
    return t, f, m


def estimation_metrics(sim: Simulator, est: np.ndarray, k_f: float, k_m: float) -> dict[str, Any]:
    """RMSE of the estimate against the truth and against the ideal first-order response of the truth."""
    t_tr, f_tr, m_tr = truth_wrench_ned(sim)
    f_ideal = np.column_stack([ideal_lowpass(t_tr, f_tr[:, i], k_f) for i in range(3)])
    m_ideal = np.column_stack([ideal_lowpass(t_tr, m_tr[:, i], k_m) for i in range(3)])
    valid = est[:, 10] > 0.5
    e = est[valid]
    if e.shape[0] == 0:
        return {"samples": 0}
    idx = np.clip(np.searchsorted(t_tr, e[:, 0] - 1e-9), 0, len(t_tr) - 1)
    fe, me = e[:, 1:4], e[:, 4:7]
    out: dict[str, Any] = {
        "samples": int(e.shape[0]),
        "force_rmse_vs_truth_n": _rms(fe - f_tr[idx]),
        "force_rmse_vs_ideal_lowpass_n": _rms(fe - f_ideal[idx]),
        "torque_rmse_vs_truth_nm": _rms(me - m_tr[idx]),
        "torque_rmse_vs_ideal_lowpass_nm": _rms(me - m_ideal[idx]),
    }
    # free flight with no external wrench (and the estimator's designed response to earlier wrenches
    # decayed below 1 mN): the estimate's own error, noise and bias
    quiet = (np.linalg.norm(f_tr[idx], axis=1) < 1e-9) & (np.linalg.norm(f_ideal[idx], axis=1) < 1e-3)
    z = truth_at(sim, e[:, 0])["pos_ned_z"]
    airborne = z < -0.2
    sel = quiet & airborne
    if np.any(sel):
        out["hover_force_rms_n"] = float(np.sqrt(np.mean(np.sum(fe[sel] ** 2, axis=1))))
        out["hover_force_rms_per_axis_n"] = [float(x) for x in np.sqrt(np.mean(fe[sel] ** 2, axis=0))]
        tq = sel & (np.linalg.norm(m_tr[idx], axis=1) < 1e-9) & (np.linalg.norm(m_ideal[idx], axis=1) < 1e-5)
        if np.any(tq):
            out["hover_torque_rms_nm"] = float(np.sqrt(np.mean(np.sum(me[tq] ** 2, axis=1))))
    return out


def step_response(t: np.ndarray, y: np.ndarray, t_on: float, t_off: float, amplitude: float,
                  baseline_window_s: float = 0.5, settle_window_s: float = 1.0) -> dict[str, float]:
    """First-order fit of a step in ``y`` applied from t_on to t_off."""
    pre = (t > t_on - baseline_window_s) & (t <= t_on)
    y0 = float(np.mean(y[pre])) if np.any(pre) else 0.0
    seg = (t > t_on) & (t < t_off)
    ts, ys = t[seg] - t_on, (y[seg] - y0) / amplitude
    ss = ts > (t_off - t_on) - settle_window_s
    steady = float(np.mean(ys[ss])) if np.any(ss) else math.nan
    # time constant: least-squares fit of 1 - exp(-t/tau) on the rising part (up to 5 tau guess)
    k63 = np.argmax(ys >= 1.0 - math.exp(-1.0)) if np.any(ys >= 1.0 - math.exp(-1.0)) else -1
    tau63 = float(ts[k63]) if k63 >= 0 else math.nan
    best, best_tau = math.inf, math.nan
    if math.isfinite(tau63) and tau63 > 0:
        span = ts < 6 * tau63
        for tau in np.linspace(0.5 * tau63, 1.5 * tau63, 401):
            r = float(np.sum((ys[span] - (1.0 - np.exp(-ts[span] / tau))) ** 2))
            if r < best:
                best, best_tau = r, float(tau)
    return {"tau_63_s": tau63, "tau_fit_s": best_tau, "steady_state_gain": steady,
            "steady_state_error_frac": abs(steady - 1.0) if math.isfinite(steady) else math.nan}


def applied_steps(scenario: Scenario) -> list[dict[str, Any]]:
    """The scenario's applied wrench steps as (channel, axis, t_on, t_off, amplitude)."""
    steps = []
    for a in scenario.applied:
        for chan, vec in (("force_ned", a.force_ned_n), ("torque_ned", a.torque_ned_nm)):
            if vec is None:
                continue
            for axis in range(3):
                if abs(vec[axis]) > 0:
                    steps.append({"channel": chan, "axis": axis, "t_on": a.t_start_s, "t_off": a.t_end_s,
                                  "amplitude": vec[axis], "ramp_s": a.ramp_s})
    return steps


def step_metrics(scenario: Scenario, est: np.ndarray, k_f: float, k_m: float) -> list[dict[str, Any]]:
    out = []
    t = est[:, 0]
    for s in applied_steps(scenario):
        if s["ramp_s"] > 0:
            continue
        col = (1 if s["channel"] == "force_ned" else 4) + s["axis"]
        r = step_response(t, est[:, col], s["t_on"], s["t_off"], s["amplitude"])
        k = k_f if s["channel"] == "force_ned" else k_m
        r.update(s)
        r["tau_expected_s"] = 1.0 / k
        r["tau_error_frac"] = abs(r["tau_fit_s"] * k - 1.0) if math.isfinite(r["tau_fit_s"]) else math.nan
        out.append(r)
    return out


# ----------------------------------------------------------------- supervision


@dataclass(frozen=True, slots=True)
class Impact:
    """Truth impacts: contact episodes with an obstacle at >= 0.3 m/s, chatter within ``group_s`` merged."""

    t_start_s: float
    episodes: tuple[ContactEpisode, ...]


def truth_impacts(episodes: list[ContactEpisode], group_s: float, min_speed: float = IMPACT_MIN_SPEED_M_S
                  ) -> list[Impact]:
    hits = sorted((e for e in episodes if e.obstacle != "ground" and e.impact_speed_m_s >= min_speed),
                  key=lambda e: e.t_start_s)
    out: list[Impact] = []
    cur: list[ContactEpisode] = []
    for e in hits:
        if cur and e.t_start_s - max(c.t_end_s for c in cur) > group_s:
            out.append(Impact(cur[0].t_start_s, tuple(cur)))
            cur = []
        cur.append(e)
    if cur:
        out.append(Impact(cur[0].t_start_s, tuple(cur)))
    return out


def collision_metrics(sim: Simulator, events: list[Event], imu_period_s: float, group_s: float) -> dict[str, Any]:
    impacts = truth_impacts(sim.episodes, group_s)
    cols = [e for e in events if isinstance(e, CollisionEvent)]
    used = set()
    matches = []
    for imp in impacts:
        best = None
        for i, c in enumerate(cols):
            if i in used:
                continue
            if imp.t_start_s - imu_period_s <= c.t_s <= imp.t_start_s + 5 * imu_period_s + 0.01:
                best = i
                break
        if best is not None:
            used.add(best)
            c = cols[best]
            ep = imp.episodes[0]
            n_true = np.array(ep.surface_normal_ned)
            n_est = np.array(c.plane_normal_ned)
            ang = math.degrees(math.acos(max(-1.0, min(1.0, float(n_true @ n_est)))))
            d = float(n_true @ (np.array(c.plane_point_ned) - np.array(ep.surface_point_ned)))
            matches.append({"t_truth_s": imp.t_start_s, "t_event_s": c.t_s, "delay_s": c.t_s - imp.t_start_s,
                            "delay_imu_periods": (c.t_s - imp.t_start_s) / imu_period_s,
                            "normal_error_deg": ang, "plane_distance_error_m": d,
                            "impact_speed_m_s": ep.impact_speed_m_s, "surface_class": c.surface_class.value,
                            "confidence": c.confidence})
    # an unmatched event inside a contact episode with an obstacle is a real impulsive change of an
    # ongoing contact (a tumbling vehicle knocking the wall it leans on), not a false alarm
    obstacle_eps = [e for e in sim.episodes if e.obstacle != "ground"]
    during, extra = [], []
    for i, c in enumerate(cols):
        if i in used:
            continue
        inside = any(e.t_start_s - imu_period_s <= c.t_s <= e.t_end_s + 2 * imu_period_s for e in obstacle_eps)
        (during if inside else extra).append(c.t_s)
    missed = [imp.t_start_s for imp in impacts if not any(abs(m["t_truth_s"] - imp.t_start_s) < 1e-12
                                                          for m in matches)]
    return {
        "truth_impacts": len(impacts),
        "collision_events": len(cols),
        "detected": len(matches),
        "missed": len(missed),
        "missed_t_s": missed,
        "extra": len(extra),
        "extra_t_s": extra,
        "during_contact": len(during),
        "during_contact_t_s": during,
        "matches": matches,
    }


def ground_metrics(sim: Simulator, events: list[Event]) -> dict[str, Any]:
    ground = sorted((e for e in sim.episodes if e.obstacle == "ground"), key=lambda e: e.t_start_s)
    # truth take-offs: ends of ground contact not at the end of the run; landings: starts after flight
    # merge touchdown bounces: a landing is the first touch after >= 0.5 s of flight
    land_first = []
    last_end = -math.inf
    for e in ground:
        if e.t_start_s > 0.01 and e.t_start_s - last_end > 0.5:
            land_first.append(e.t_start_s)
        last_end = e.t_end_s
    tk_true = []
    for i, e in enumerate(ground):
        nxt = ground[i + 1].t_start_s if i + 1 < len(ground) else math.inf
        if not e.open_at_end and nxt - e.t_end_s > 0.5:
            tk_true.append(e.t_end_s)
    tk_ev = [e.t_s for e in events if isinstance(e, TakeoffEvent)]
    ld_ev = [e for e in events if isinstance(e, LandingEvent)]

    def pair(truth: list[float], evs: list[float]) -> list[float]:
        errs = []
        for t in truth:
            cand = [abs(x - t) for x in evs]
            errs.append(min(cand) if cand else math.inf)
        return errs

    tk_err = pair(tk_true, tk_ev)
    ld_err = pair(land_first, [e.t_s for e in ld_ev])
    return {
        "truth_takeoffs": len(tk_true), "takeoff_events": len(tk_ev),
        "takeoff_errors_s": tk_err, "takeoff_max_error_s": max(tk_err) if tk_err else 0.0,
        "truth_landings": len(land_first), "landing_events": len(ld_ev),
        "landing_errors_s": ld_err, "landing_max_error_s": max(ld_err) if ld_err else 0.0,
        "landings_consistent": [e.consistent for e in ld_ev],
    }


def contact_metrics(events: list[Event]) -> dict[str, Any]:
    starts = [e for e in events if isinstance(e, ContactEvent) and e.type is EventType.CONTACT_START]
    ends = [e for e in events if isinstance(e, ContactEvent) and e.type is EventType.CONTACT_END]
    return {"contact_starts": [e.t_s for e in starts], "contact_ends": [e.t_s for e in ends]}


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(x**2, axis=1))))
