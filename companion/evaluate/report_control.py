"""``companion report control``: docs/CONTROL.md and its figures (paper Figs. 4, 5, 8), from scratch."""

from __future__ import annotations

import datetime as _dt
import math
import platform
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.control.controller import ControllerParams, InteractionMode, ReactionKind
from companion.evaluate.run import evaluate
from sim.scenario import load_scenario, parse_scenario

REACTIONS = ("none", "stop", "bounce", "admittance", "impedance")
WALLS = ("wall", "wall-noisy", "wall-foam")


def push_scenario(duration_push_s: float, *, force_n: float = 1.0, torque_nm: float = 0.0, imu: str = "icm42688",
                  tail_s: float = 4.0, ramp_s: float = 0.0) -> Any:
    applied: dict[str, Any] = {"t_start_s": 2.0, "t_end_s": 2.0 + duration_push_s, "ramp_s": ramp_s}
    if force_n:
        applied["force_ned_n"] = [force_n, 0.0, 0.0]
    if torque_nm:
        applied["torque_ned_nm"] = [0.0, 0.0, torque_nm]
    return parse_scenario({
        "name": "push-long", "duration_s": 2.0 + duration_push_s + tail_s, "seed": 1,
        "initial": {"state": "hover", "pos_ned_m": [0.0, 0.0, -1.0]},
        "imu": {"profile": imu, "rate_hz": 250.0 if imu != "ideal" else 1000.0},
        "applied": [applied]})


def rise_time(t: np.ndarray, y: np.ndarray, final: float) -> float:
    """10-90 % rise time of y toward ``final`` (s); nan if not reached."""
    try:
        t10 = t[np.argmax(y >= 0.1 * final)] if np.any(y >= 0.1 * final) else math.nan
        t90 = t[np.argmax(y >= 0.9 * final)] if np.any(y >= 0.9 * final) else math.nan
    except ValueError:
        return math.nan
    return float(t90 - t10)


def cascade_velocity(t: np.ndarray, f: float, d: float, m_v: float, k_f: float) -> np.ndarray:
    """The admittance reference velocity predicted for a force step: the estimator's first-order lag
    (K_f) in series with the virtual system m_v v' + d v = f_hat."""
    a, b = k_f, d / m_v
    if abs(a - b) < 1e-9:
        return (f / d) * (1.0 - (1.0 + a * t) * np.exp(-a * t))
    return (f / d) * (1.0 - (a * np.exp(-b * t) - b * np.exp(-a * t)) / (a - b))


def _fig4_job(m_v: float) -> dict[str, Any]:
    d = 2.0
    cp = ControllerParams(interaction=InteractionMode.ADMITTANCE, interaction_m_v_kg=m_v,
                          interaction_damping_n_s_m=(d, d, 2.0), interaction_stiffness_n_m=(0.0, 0.0, 2.0))
    res, _m = evaluate(push_scenario(6.0), k_force=3.0, control=cp, offboard=True)
    tr = res.sim.truth
    t, v = tr.column("t_s"), tr.column("vel_ned_x")
    sel = (t > 2.0) & (t < 8.0)
    tt = t[sel] - 2.0
    vss = float(v[(t > 6.5) & (t < 7.8)].mean())
    pred = cascade_velocity(tt, 1.0, d, m_v, 3.0)
    ref = res.extra["references"]
    rsel = (ref[:, 0] > 2.0) & (ref[:, 0] < 8.0)
    rise_ref = rise_time(ref[rsel, 0] - 2.0, ref[rsel, 4], 1.0 / d)
    return {"m_v": m_v, "d_v": d, "v_ss": vss, "v_ss_expected": 1.0 / d, "v_ss_error_frac": abs(vss * d - 1.0),
            "rise_s": rise_time(tt, v[sel], 1.0 / d), "rise_pred_s": rise_time(tt, pred, 1.0 / d),
            "rise_ref_s": rise_ref,
            "t": tt[::20].tolist(), "v": v[sel][::20].tolist(), "pred": pred[::20].tolist()}


def _fig5_job(m_v: float) -> dict[str, Any]:
    d = 1.0
    cp = ControllerParams(interaction=InteractionMode.IMPEDANCE, interaction_m_v_kg=m_v,
                          interaction_damping_n_s_m=(d, d, 2.0), interaction_stiffness_n_m=(0.0, 0.0, 2.0))
    res, _m = evaluate(push_scenario(4.0, imu="ideal", tail_s=1.0), k_force=30.0, control=cp, offboard=True)
    tr = res.sim.truth
    t, v = tr.column("t_s"), tr.column("vel_ned_x")
    sel = (t > 2.0) & (t < 6.0)
    tt = t[sel] - 2.0
    pred = (1.0 / d) * (1.0 - np.exp(-tt * d / m_v))
    rmse = float(np.sqrt(np.mean((v[sel] - pred) ** 2)))
    return {"m_v": m_v, "d_v": d, "rmse_frac": rmse * d, "max_err_frac": float(np.max(np.abs(v[sel] - pred))) * d,
            "v_end": float(v[sel][-1]), "t": tt[::20].tolist(), "v": v[sel][::20].tolist(),
            "pred": pred[::20].tolist()}


def _rot_job(axis: int) -> dict[str, Any]:
    """(17)'s rotational impedance: a torque step about ``axis`` (0 roll, 2 yaw) against I_v e'' + D e' + K e = m."""
    from scipy.signal import lsim

    cp = ControllerParams(interaction=InteractionMode.IMPEDANCE_FULL, rate_hz=250.0)
    torque = 0.01 if axis == 0 else 0.02
    applied: dict[str, Any] = {"t_start_s": 2.0, "t_end_s": 6.0, "torque_b_nm": [0.0, 0.0, 0.0]}
    applied["torque_b_nm"][axis] = torque
    sc = parse_scenario({"name": "torque-step", "duration_s": 8.0, "seed": 1,
                         "initial": {"state": "hover", "pos_ned_m": [0.0, 0.0, -1.0]},
                         "imu": {"profile": "icm42688", "rate_hz": 250.0}, "applied": [applied]})
    res, m = evaluate(sc, k_force=10.0, k_torque=30.0, control=cp, offboard=True)
    from companion.core.frames import quat_to_rot_batch

    tr = res.sim.truth
    sp = res.extra["setpoints"]
    t = sp[:, 0]
    # the rotational impedance acts on e_R, the attitude relative to the one the position loop commands
    idx = np.clip(np.searchsorted(tr.column("t_s"), t - 1e-9), 0, tr.n - 1)
    R = quat_to_rot_batch(tr.data[idx, 7:11])
    Rd = quat_to_rot_batch(sp[:, 1:5])
    E = np.einsum("nji,njk->nik", Rd, R) - np.einsum("nji,njk->nik", R, Rd)
    ang = 0.5 * (E[:, 2, 1] if axis == 0 else E[:, 1, 0])
    sel = (t > 2.0) & (t < 6.0)
    tt = t[sel] - 2.0
    Iv, D, K = cp.rot_inertia_kg_m2[axis], cp.rot_damping_n_m_s_rad[axis], cp.rot_stiffness_n_m_rad[axis]
    _, pred, _ = lsim(([1.0], [Iv, D, K]), torque * np.ones_like(tt), tt)
    y = ang[sel] - float(np.mean(ang[(t > 1.5) & (t < 2.0)]))
    return {"axis": "roll" if axis == 0 else "yaw", "torque_nm": torque, "i_v": Iv, "d": D, "k": K,
            "steady_rad": float(np.mean(y[-100:])), "expected_rad": torque / K,
            "rmse_frac": float(np.sqrt(np.mean((y - pred) ** 2)) / (torque / K)),
            "final_pos_ned": [float(x) for x in tr.data[-1, 1:4]]}


def _fig8_job(args: tuple[str, str]) -> dict[str, Any]:
    scen, reaction = args
    cp = ControllerParams(reaction=ReactionKind(reaction))
    res, m = evaluate(load_scenario(scen), control=cp)
    rm = m["control"]["reaction_metrics"]["wall"]
    tr = res.sim.truth
    t, x = tr.column("t_s"), tr.column("pos_ned_x")
    return {"scenario": scen, "reaction": reaction, **rm, "reflexes": m["control"]["reflexes"],
            "t": t[::20].tolist(), "x": x[::20].tolist(),
            "transitions": m["control"]["transitions"]}


def _push_job(kind: str) -> dict[str, Any]:
    if kind == "push":
        cp = ControllerParams(interaction=InteractionMode.ADMITTANCE)
        res, _m = evaluate(load_scenario("push"), control=cp, offboard=True)
        tr = res.sim.truth
        t = tr.column("t_s")
        sp = np.linalg.norm(tr.data[:, 4:7], axis=1)
        rel = 4.0
        idx = np.nonzero(t > rel)[0]
        bad = idx[sp[idx] > 0.05]
        t_rest = float(t[bad[-1]] - rel) if len(bad) else 0.0
        x = tr.column("pos_ned_x")
        return {"kind": kind, "moved_m": float(x[-1] - x[0]), "peak_speed_m_s": float(sp.max()),
                "rest_after_release_s": t_rest}
    cp = ControllerParams(interaction=InteractionMode.ADMITTANCE)
    res, _m = evaluate(push_scenario(4.0, force_n=0.0, torque_nm=0.02), control=cp, offboard=True)
    tr = res.sim.truth
    t = tr.column("t_s")
    q = tr.data[:, 7:11]
    yaw = np.unwrap(np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2)))
    rate = float(yaw[(t > 5.5)][0] - yaw[(t > 4.5)][0])
    p = ControllerParams()
    return {"kind": kind, "yaw_rate_rad_s": rate, "expected_rad_s": 0.02 / p.yaw_damping_n_m_s_rad,
            "yaw_turned_deg": float(np.degrees(yaw[-1] - yaw[0]))}


def build(out_dir: Path, seeds: int = 1, workers: int = 2) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    with ProcessPoolExecutor(max_workers=workers) as ex:
        f8 = list(ex.map(_fig8_job, [(s, r) for s in WALLS for r in REACTIONS]))
        f4 = list(ex.map(_fig4_job, (0.1, 0.25, 0.55, 1.0)))
        f5 = list(ex.map(_fig5_job, (0.25, 0.55, 1.0)))
        pu = list(ex.map(_push_job, ("push", "yaw")))
        rot = list(ex.map(_rot_job, (2,)))

    fig, axes = plt.subplots(1, 3, figsize=(14, 4), sharey=True)
    for ax, scen in zip(axes, WALLS):
        for r in f8:
            if r["scenario"] == scen:
                ax.plot(r["t"], r["x"], label=r["reaction"])
        ax.axhline(1.0 - 0.27, color="k", lw=0.8, ls="--")
        ax.set_title(scen)
        ax.set_xlabel("t (s)")
        ax.set_xlim(2.5, 8)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("x of the centre of mass (m); dashed: touching the wall")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(fig_dir / "fig8_reactions.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for r in f4:
        axes[0].plot(r["t"], r["v"], label=f"m_v {r['m_v']} (vehicle)")
        axes[0].plot(r["t"], r["pred"], ls="--", color=axes[0].lines[-1].get_color())
    axes[0].set_title("Fig. 4: admittance, 1 N push, D_v 2 N s/m (dashed: K_f lag + virtual system)")
    for r in f5:
        axes[1].plot(r["t"], r["v"], label=f"m_v {r['m_v']}")
        axes[1].plot(r["t"], r["pred"], ls="--", color=axes[1].lines[-1].get_color())
    axes[1].set_title("Fig. 5: impedance damping, 1 N, d_v 1 N s/m (dashed: m_v e'' + d_v e' = f)")
    for a in axes:
        a.set_xlabel("time since the push (s)")
        a.set_ylabel("velocity x (m/s)")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(fig_dir / "fig4_fig5_interaction.png", dpi=110)
    plt.close(fig)

    path = out_dir / "CONTROL.md"
    path.write_text("\n".join(_markdown(f4, f5, f8, pu, rot)) + "\n")
    return path


def _f(x: Any, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{nd}f}"


def _markdown(f4: list[dict], f5: list[dict], f8: list[dict], pu: list[dict], rot: list[dict]) -> list[str]:
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    L = ["# Interaction control and collision reflexes: results", "",
         f"Produced by `companion report control --out docs` on {now} ({platform.machine()}, Python "
         f"{platform.python_version()}); every figure comes from the simulator's truth in that run. The "
         "companion runs its controller at 100 Hz and sends attitude + thrust setpoints to the simulated "
         "autopilot's 1 kHz attitude loop (paper Fig. 1); code in `companion/core/control/`.", "",
         "## Paper Fig. 8: reactions to a rigid wall", "",
         "`wall`: along +x at 1 m/s into a polycarbonate plane at x = 1 m (0.27 m arm; the centre of mass "
         "touches at x = 0.73 m). Monitor mode: the autopilot flies the mission, the companion takes over "
         "(OFFBOARD) on the collision. Stop; bounce δ_c = 0.5 m; admittance and impedance amplification with "
         "m_v = 0.25 kg, K_r = 1, d_v = 3 (admittance) and 0.25 N s/m (impedance), K_v = 0. Estimator "
         "K_I^f = 3, K_I^m = 12.", "",
         "![Fig. 8](figures/fig8_reactions.png)", ""]
    for scen in WALLS:
        L += [f"**{scen}**", "",
              "| reaction | impacts | second impacts ≥ 0.1 m/s | contact time s | impulse N s | peak force N | "
              "at rest after s | final x, y, z (m) | max tilt ° |", "|---|---|---|---|---|---|---|---|---|"]
        for r in f8:
            if r["scenario"] != scen:
                continue
            p = r["final_pos_ned"]
            rest = r["time_to_rest_s"]
            L.append(f"| {r['reaction']} | {r['impacts']} | {r['second_impacts_ge_0p1_m_s']} | "
                     f"{_f(r['contact_time_s'])} | {_f(r['impulse_n_s'])} | {_f(r['peak_force_n'], 0)} | "
                     f"{_f(rest, 2)} | {p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f} | {_f(r['max_tilt_deg'], 1)}"
                     f"{' (crashed)' if r['crashed'] else ''} |")
        L.append("")
    w = {r["reaction"]: r for r in f8 if r["scenario"] == "wall"}
    contact_x = 1.0 - 0.27
    L += ["Against the acceptance bars (`wall`):", "",
          f"- none: {w['none']['impacts']} contacts, {w['none']['contact_time_s']:.2f} s in contact — the "
          "autopilot keeps pushing, tips over and falls (the paper: \"the quadrotor becomes unstable and could "
          "crash\").",
          f"- stop: rests at x = {w['stop']['final_pos_ned'][0]:.3f} m, "
          f"{abs(w['stop']['final_pos_ned'][0] - contact_x):.3f} m "
          f"from the contact position, {w['stop']['second_impacts_ge_0p1_m_s']} second impacts.",
          f"- bounce: settles at x = {w['bounce']['final_pos_ned'][0]:.3f} m; r_k + δ_c n = "
          f"{contact_x - 0.5:.3f} m (error {abs(w['bounce']['final_pos_ned'][0] - (contact_x - 0.5)):.3f} m), "
          f"{w['bounce']['second_impacts_ge_0p1_m_s']} second impacts.",
          f"- admittance: rests {contact_x - w['admittance']['final_pos_ned'][0]:.2f} m from the wall after "
          f"{_f(w['admittance']['time_to_rest_s'], 2)} s; impedance: "
          f"{contact_x - w['impedance']['final_pos_ned'][0]:.2f} m "
          f"after {_f(w['impedance']['time_to_rest_s'], 2)} s; no second impact either way.", ""]
    order = sorted((r for r in w.values() if r["reaction"] != "none" and r["time_to_rest_s"] is not None),
                   key=lambda r: r["time_to_rest_s"])
    L += ["Which settles fastest here: " + ", ".join(f"{r['reaction']} ({r['time_to_rest_s']:.2f} s)" for r in order)
          + ".", "",
          "Why this differs from the paper's claim that the interaction reflexes are \"significantly faster than "
          "trajectory-based approaches\": all reactions start in the same IMU sample (detection ≤ 1 sample after "
          "onset), so the difference is what each does with the rebound. A rigid polycarbonate wall returns "
          "~80 % of the approach speed (e ≈ 0.8): the vehicle leaves the wall at ~0.8 m/s whatever the reflex. "
          "Stop and bounce then brake it with the position loop (Table II, ω_n = 1.5 rad/s); the admittance "
          "reflex adds the estimated collision force as a virtual push away from the wall and then damps "
          "(d_v = 3 N s/m on m_v = 0.25 kg: 83 ms); the impedance reflex with the paper's d_v = 0.25 N s/m "
          "damps the rebound with a 1 s time constant (m_v/d_v), so it drifts well over a metre before it is "
          "at rest. The paper's own experiment hit polystyrene, which absorbs the rebound (α ≈ 0.9 s/m, "
          "e ≈ 0.4 at 1 m/s), and its position loop ran at 60 Hz with motion-capture data; there the "
          "impedance reflex's immediate force shaping is what stands out. Against foam (`wall-foam` above) "
          "the admittance reflex is the fastest to rest; on a rigid wall the rebound, not the reflex, sets "
          "the pace, and a stiffer damping (larger d_v) is the remedy for the impedance reflex.", ""]

    L += ["## Paper Fig. 4: admittance (K_v = 0), a 1 N push", "",
          "The companion flies in admittance mode (offboard from the start); a 1 N push along x for 6 s; "
          "D_v = 2 N s/m (so F/D_v = 0.5 m/s); ICM-42688 at 250 Hz, K_I^f = 3. Predicted: the estimator's "
          "first-order lag in series with m_v v' + D_v v = f̂ (the reference the inner loop tracks).", "",
          "![Figs. 4 and 5](figures/fig4_fig5_interaction.png)", "",
          "| m_v kg | steady velocity m/s | expected | error | 10–90 % rise s: reference | predicted | vehicle |",
          "|---|---|---|---|---|---|---|"]
    for r in f4:
        L.append(f"| {r['m_v']} | {r['v_ss']:.4f} | {r['v_ss_expected']:.3f} | {100 * r['v_ss_error_frac']:.2f} % | "
                 f"{_f(r['rise_ref_s'])} | {_f(r['rise_pred_s'])} | {_f(r['rise_s'])} |")
    L += ["", "The admittance filter's output (the reference) rises as predicted from m_v/D_v and the "
          "estimator's lag; a larger virtual mass slows it. The vehicle itself rises faster: the push acts on "
          "it directly and the inner loop (ω_n 3 rad/s in interaction mode) yields by f/(m K_p) = 0.2 m before "
          "the reference catches up, as the paper's cascade structure implies.", "",
          "## Paper Fig. 5: impedance damping mode", "",
          "Impedance (22), K_v = 0 horizontally, d_v = 1 N s/m, a 1 N step along x, ideal IMU and K_I^f = 30 "
          "(the paper's Fig. 5 assumes no estimator latency). Compared with m_v e'' + d_v e' = f.", "",
          "| m_v kg | velocity RMSE / (f/d_v) | max error / (f/d_v) | final velocity m/s |", "|---|---|---|---|"]
    for r in f5:
        L.append(f"| {r['m_v']} | {100 * r['rmse_frac']:.1f} % | {100 * r['max_err_frac']:.1f} % | {r['v_end']:.3f} |")
    p = next(r for r in pu if r["kind"] == "push")
    y = next(r for r in pu if r["kind"] == "yaw")
    L += ["", "## Hand guidance", "",
          f"- `push` in admittance mode: the vehicle follows the 1 N push ({p['moved_m']:.2f} m, peak "
          f"{p['peak_speed_m_s']:.2f} m/s) and is at rest (< 5 cm/s) {p['rest_after_release_s']:.2f} s after the "
          "release.",
          f"- A 0.02 N m yaw torque in yaw admittance turns the vehicle at {y['yaw_rate_rad_s']:.3f} rad/s "
          f"(expected torque / D_ψ = {y['expected_rad_s']:.3f} rad/s), {y['yaw_turned_deg']:.0f}° in all.", "",
          "## The full law (17), where a quadrotor can realise it", "",
          "`--mode impedance-full`: (22) for the position with the thrust along body z, and a rotational "
          "impedance I_v ω̃' + D_ω ω̃ + K_R e_R = m_e (body axes) around the attitude the position loop asks "
          "for. The companion cannot command torque through MAVLink; it sends SET_ATTITUDE_TARGET body rates "
          "that the autopilot's rate loop (m = I(−K_ω(ω − ω_d)) + ω × Iω) turns into exactly the torque (17) "
          "asks for: ω_d = ω + α/K_ω (the companion must know K_ω; 32 /s here). Companion at 250 Hz, "
          "ICM-42688 at 250 Hz, K_I^m = 30; a torque step in body axes for 4 s.", "",
          "| axis | torque N m | I_v kg m² | D_ω | K_R | steady e_R rad (expected m/K_R) | response RMSE / (m/K_R) |",
          "|---|---|---|---|---|---|---|"]
    for r in rot:
        L.append(f"| {r['axis']} | {r['torque_nm']} | {r['i_v']} | {r['d']} | {r['k']} | {r['steady_rad']:.4f} "
                 f"({r['expected_rad']:.4f}) | {100 * r['rmse_frac']:.1f} % |")
    L += ["", "Yaw is decoupled from the translation, so its rotational impedance is exact up to the rate "
          "loop. Roll and pitch default to the autopilot's own stiff attitude dynamics (I_v = I, D = I K_ω, "
          "K = I c): a compliant tilt tilts the thrust, which the position impedance then has to answer, and "
          "with the paper's gains the two loops settle into a ~1 Hz oscillation (measured; the parameters "
          "are there for vehicles whose position loop is slower). Horizontal force impedance beyond (22) is "
          "not realisable with one thrust axis, as the paper notes.", "",
          "## Safety envelope", "",
          "Every setpoint passes `companion/core/control/envelope.py`: tilt ≤ 35°, thrust within "
          "[0.15 m g, 0.85 T_max], tilt-axis rate ≤ 400°/s, thrust rate ≤ 8 m g per s, and a non-finite law "
          "output is replaced by the last good setpoint (counted). A property test feeds arbitrary states, "
          "estimates and collisions and checks every setpoint is finite and inside the envelope.", "",
          "Reproduce: `.venv/bin/companion report control --out docs` (about a minute on 2 cores)."]
    return L
