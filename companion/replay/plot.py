"""The paper-style replay figure (cf. its Fig. 11/12): position, force, torque, detection signal, with
the flight shaded and collisions marked. matplotlib with the Agg backend (no display)."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from companion.core.supervision.events import CollisionEvent, ContactEvent, EventType
from companion.replay.driver import ReplayResult


def detection_signal(per_sample: np.ndarray, k_detect: float, k_base: float) -> tuple[np.ndarray, np.ndarray]:
    """|LPF_{K_det}(f) - LPF_{K_base}(f)| of the per-sample force, the supervisor's (18) band-pass
    (the same exact first-order discretisation; without its baseline freeze during impacts)."""
    t = per_sample[:, 0]
    f = per_sample[:, 1:4]
    out = np.zeros(len(t))
    if len(t) == 0:
        return t, out
    det = f[0].copy()
    base = f[0].copy()
    for i in range(1, len(t)):
        dt = t[i] - t[i - 1]
        if not dt > 0.0:
            continue
        if dt > 0.1:  # a gap: the supervisor restarts too
            det = f[i].copy()
            base = f[i].copy()
        det += -math.expm1(-k_detect * dt) * (f[i] - det)
        base += -math.expm1(-k_base * dt) * (f[i] - base)
        out[i] = float(np.max(np.abs(det - base)))
    return t, out


def plot_replay(res: ReplayResult, path: Path) -> Path:
    s = res.summary
    t0 = float(s["samples"]["t_first_s"])
    settings = s["settings"]
    fig, ax = plt.subplots(4, 1, figsize=(7.0, 8.0), sharex=True, constrained_layout=True)
    labels = ("x", "y", "z")
    if res.position is not None and len(res.position):
        for k in range(3):
            ax[0].plot(res.position.t_s - t0, res.position.values[:, k], lw=0.8, label=f"{labels[k]} (NED)")
    ax[0].set_ylabel("position [m]")
    w = res.wrench
    for k in range(3):
        ax[1].plot(w[:, 0] - t0, w[:, 1 + k], lw=0.7, label=f"$f_{labels[k]}$")
        ax[2].plot(w[:, 0] - t0, w[:, 4 + k], lw=0.7, label=rf"$\tau_{labels[k]}$")
    ax[1].set_ylabel("force NED [N]")
    ax[2].set_ylabel("torque NED [N m]")
    ts, sig = detection_signal(res.per_sample, settings.get("k_detect_rad_s", 100.0),
                               settings.get("k_baseline_rad_s", 20.0))
    ax[3].plot(ts - t0, sig, lw=0.7, color="k", label="max |band-passed force|")
    ax[3].axhline(min(settings["f_c_n"]), color="r", ls="--", lw=0.8, label="$f_c$")
    ax[3].set_ylabel("detection [N]")
    ax[3].set_xlabel(f"time since log start [s] (vehicle clock {t0:.3f} s)")
    # shading: airborne (take-off to landing), contacts, collisions
    to = [e["t_s"] - t0 for e in s.get("takeoffs", [])]
    la = [e["t_s"] - t0 for e in s.get("landings", [])]
    t_end = float(s["samples"]["t_last_s"]) - t0
    spans = []
    for a in to:
        b = next((x for x in la if x > a), t_end)
        spans.append((a, b))
    for a_ in ax:
        for a, b in spans:
            a_.axvspan(a, b, color="tab:blue", alpha=0.07, lw=0)
        start = None
        for ev in res.events:
            if isinstance(ev, CollisionEvent):
                a_.axvline(ev.t_s - t0, color="r", lw=0.8, alpha=0.8)
            elif isinstance(ev, ContactEvent) and ev.type is EventType.CONTACT_START:
                start = ev.t_s - t0
            elif isinstance(ev, ContactEvent) and ev.type is EventType.CONTACT_END and start is not None:
                a_.axvspan(start, ev.t_s - t0, color="tab:orange", alpha=0.2, lw=0)
                start = None
        a_.grid(True, lw=0.3)
        a_.legend(loc="upper right", fontsize=7, ncol=3)
    ax[0].set_title(f"{s['log']}: {s['event_counts'].get('collision', 0)} collisions, "
                    f"thrust scale {settings['thrust_scale']:.3f}", fontsize=9)
    fig.savefig(path, dpi=130, metadata={"Software": None})
    plt.close(fig)
    return path
