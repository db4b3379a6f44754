"""The paper-style replay figure (cf. its Fig. 11/12): position, force, torque, detection signal (18),
with the airborne phase and contacts shaded and collisions marked; matplotlib's Agg backend (no display)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from companion.core.supervision.events import CollisionEvent, ContactEvent, EventType
from companion.replay.driver import ReplayResult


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
    d = res.detection
    ax[3].plot(d[:, 0] - t0, d[:, 1], lw=0.7, color="k", label="max |band-passed force| (18)")
    ax[3].axhline(min(settings["f_c_n"]), color="r", ls="--", lw=0.8, label="$f_c$")
    ax[3].set_ylabel("detection [N]")
    ax[3].set_xlabel(f"time since log start [s] (vehicle clock {t0:.3f} s)")
    # shading: airborne (the supervisor's flight phase), contacts, collisions
    spans = []
    if len(d):
        air = d[:, 2] > 0.5
        edges = np.flatnonzero(np.diff(air.astype(np.int8))) + 1
        starts = ([0] if air[0] else []) + [int(i) for i in edges if air[i]]
        ends = [int(i) for i in edges if not air[i]] + ([len(air) - 1] if air[-1] else [])
        spans = [(d[a, 0] - t0, d[b, 0] - t0) for a, b in zip(starts, ends)]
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
