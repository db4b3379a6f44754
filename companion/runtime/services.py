"""What the daemon offers beyond its MAVLink link: the Zenoh bus and the systemd notifications.

Kept out of ``app.py`` so that the daemon's control path reads on its own: the daemon calls
:func:`make_bus` once, offers every journaled event to the bus, and starts :func:`service_tasks`
in its TaskGroup. Everything here runs in the loop; the bus does its Zenoh calls in its own
threads (``companion.io.bus``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Coroutine
from typing import TYPE_CHECKING, Any

from companion.core.control.controller import ControlState, InteractionMode, ReferenceRefused
from companion.runtime.systemd import Notifier

if TYPE_CHECKING:
    from companion.io.bus import Bus
    from companion.runtime.app import Daemon

log = logging.getLogger(__name__)

NOTIFY_STATUS_PERIOD_S = 2.0  # STATUS= refresh without a watchdog
LOOP_HEALTHY_LAG_S = 0.5  # the notify task waking this late means the loop is not healthy: no WATCHDOG=1
_MODES = {"off": InteractionMode.OFF, "admittance": InteractionMode.ADMITTANCE,
          "impedance": InteractionMode.IMPEDANCE}


def make_bus(d: Daemon) -> Bus | None:
    """The daemon's bus when ``[zenoh] enabled``; zenoh itself is imported only then."""
    zs = d.cfg.zenoh_settings()
    if not zs.enabled:
        return None
    from companion.io.bus import Bus

    return Bus(zs, d.vs.vehicle_id, journal_path=d.journal.path if d.journal is not None else None,
               start_seq=d.journal.seq if d.journal is not None else 0,
               status_fn=lambda: bus_status(d), contacts_fn=lambda: d.pipeline.supervisor.map.to_dict(),
               command_fn=lambda n, a: command(d, n, a))


def inhibit_reason(d: Daemon) -> str | None:
    """Why reflexes are inhibited: the fault that inhibited them (the last fault before recovery)."""
    if not d._inhibited:
        return None
    for e in reversed(d.events):
        if e.get("type") == "fault" and e.get("fault") != "input_recovered":
            return f"{e.get('fault')}: {e.get('detail')}"
    return "inhibited"


def bus_status(d: Daemon) -> dict[str, Any]:
    """``status()`` plus link health: what ``companion/<vehicle>/status`` answers."""
    s = d.status()
    age = d.imu_age_s
    s["v"] = 1
    s["vehicle_id"] = d.vs.vehicle_id
    s["link_health"] = {"link_up": d.link is not None, "url": d.bound_url,
                        "autopilot_present": d._autopilot_present,
                        "imu_age_s": round(age, 3) if math.isfinite(age) else None,
                        "low_streams": sorted(d._low_streams),
                        "requested_hz": {r.name: r.hz for r in d._requested}}
    s["inhibited_why"] = inhibit_reason(d)
    vs = d.driver.state(d._t())
    s["pos_ned"] = [round(x, 4) for x in vs.pos_ned] if vs is not None else None  # m, local NED
    s["interaction"] = interaction_status(d)
    s["calibration"] = [e for e in d.events if e.get("type") == "calibration"][-5:]
    s["journal"] = ({"path": str(d.journal.path), "seq": d.journal.seq} if d.journal is not None else None)
    return s


def command(d: Daemon, name: str, args: dict[str, Any]) -> dict[str, Any]:
    """``cmd/mode``: interaction on (admittance / impedance) or off, as the controller's
    ``set_interaction`` does it; refused during a reflex, on stale input or without a vehicle state.
    ``cmd/reference``: :func:`reference_command`."""
    if name == "reference":
        return reference_command(d, args)
    if name != "mode":
        return {"ok": False, "error": f"unknown command {name!r}"}
    mode = _MODES.get(str(args.get("mode")))
    if mode is None:
        return {"ok": False, "error": f"mode: one of {sorted(_MODES)}"}
    ctrl = d.driver.controller
    if ctrl.state is ControlState.REFLEX:
        return {"ok": False, "error": "a reflex is running"}
    if d._inhibited or not d._autopilot_present:
        return {"ok": False, "error": "input stale or no autopilot: interaction stays as it is"}
    s = d.driver.state(d._t())
    if s is None:
        return {"ok": False, "error": "no vehicle state yet (attitude and position)"}
    old = ctrl.p.interaction.value
    ctrl.set_interaction(mode, s)
    if mode is not InteractionMode.OFF:
        d._override = False  # an explicit request: interaction may take control again
    log.info("cmd/mode: interaction %s -> %s", old, mode.value)
    return {"ok": True, "old_mode": old, "new_mode": mode.value, "control_state": d.driver.controller.state.value}


def _number(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ReferenceRefused(f"a number expected, got {v!r}")
    return float(v)


def reference_command(d: Daemon, args: dict[str, Any]) -> dict[str, Any]:
    """``cmd/reference`` ``{"pos_ned": [n, e, d], "yaw_rad": y}`` (m, local NED; ``yaw_rad`` optional): the
    reference the interaction mode flies around, approached at a bounded speed
    (``Driver.set_interaction_reference``). Refused, with the reason, outside interaction mode, when
    non-finite, farther than ``zenoh.reference_max_step_m`` from the vehicle, lower than the controller's
    ``min_reflex_height_m`` above the ground, on stale input or without an autopilot."""
    try:
        raw = args.get("pos_ned")
        if not isinstance(raw, list) or len(raw) != 3:
            raise ReferenceRefused(f"pos_ned: three numbers (m, NED) expected, got {raw!r}")
        pos = (_number(raw[0]), _number(raw[1]), _number(raw[2]))
        yaw = _number(args["yaw_rad"]) if args.get("yaw_rad") is not None else None
        if d._inhibited or not d._autopilot_present:
            raise ReferenceRefused("input stale or no autopilot: the reference stays as it is")
        t = d._t()
        s = d.driver.state(t)
        tgt = d.driver.set_interaction_reference(pos, yaw, t, max_step_m=d.cfg.zenoh.reference_max_step_m)
    except ReferenceRefused as e:
        return {"ok": False, "error": str(e), "control_state": d.driver.controller.state.value}
    assert s is not None
    log.info("cmd/reference: %s yaw %.3f (vehicle at %s)", tgt.pos_ned, tgt.yaw_rad, s.pos_ned)
    return {"ok": True, "pos_ned": list(tgt.pos_ned), "yaw_rad": tgt.yaw_rad, "from_ned": list(s.pos_ned),
            "distance_m": math.dist(tgt.pos_ned, s.pos_ned), "control_state": d.driver.controller.state.value}


def interaction_status(d: Daemon) -> dict[str, Any] | None:
    """The interaction's anchor and a commanded reference not reached yet (status), None outside interaction."""
    c = d.driver.controller
    a = c.interaction_reference
    if a is None:
        return None
    tgt = c.interaction_target
    return {"mode": c.p.interaction.value, "anchor_ned": list(a.pos_ned), "yaw_rad": a.yaw_rad,
            "target_ned": list(tgt.pos_ned) if tgt is not None else None}


def _healthy(d: Daemon, lag_s: float) -> tuple[bool, str]:
    if lag_s > LOOP_HEALTHY_LAG_S:
        return False, f"event loop {lag_s * 1e3:.0f} ms late"
    if d.link is None:
        return False, "MAVLink link down"
    return True, "ok"


def _status_line(d: Daemon, why: str) -> str:
    st = d.ap_state
    bus = d.bus.health() if d.bus is not None else None
    parts = [f"{d.authority.value}/{d.driver.controller.state.value}",
             f"autopilot {'present' if d._autopilot_present else 'absent'}",
             f"mode {st.mode.value if st is not None else '-'}", f"imu {d.stats.imu_samples}",
             f"events {d.stats.events}"]
    why_inhibited = inhibit_reason(d)
    if why_inhibited is not None:
        parts.append(f"reflexes inhibited ({why_inhibited})")
    if bus is not None:
        parts.append(f"zenoh {'subscribed' if bus['subscribed'] else 'no subscriber'}, "
                     f"{bus['pending_events']} pending")
    if why != "ok":
        parts.append(f"unhealthy: {why}")
    return ", ".join(parts)


async def notify_task(d: Daemon, n: Notifier, done: asyncio.Event) -> None:
    """READY=1 once the link is open; STATUS= and, while healthy, WATCHDOG=1 every half watchdog period."""
    period = n.watchdog_s / 2 if n.watchdog_s is not None else NOTIFY_STATUS_PERIOD_S
    ready = False
    t_due = time.monotonic()
    while not done.is_set():
        now = time.monotonic()
        lag = max(0.0, now - t_due)
        ok, why = _healthy(d, lag)
        if not ready and d.link is not None:
            ready = True
            n.send("READY=1")
        msg = f"STATUS={_status_line(d, why)}"
        if ok and ready and n.watchdog_s is not None:
            msg += "\nWATCHDOG=1"
        n.send(msg)
        t_due = time.monotonic() + period
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(period):
                await done.wait()
    n.send("STOPPING=1")
    n.close()


def service_tasks(d: Daemon, done: asyncio.Event) -> list[tuple[Coroutine[Any, Any, None], str]]:
    """The extra tasks for the daemon's TaskGroup: ``bus`` (with ``[zenoh] enabled``) and ``notify``
    (under systemd: NOTIFY_SOCKET set). Both end when ``done`` is set, after the shutdown's hand-back."""
    out: list[tuple[Coroutine[Any, Any, None], str]] = []
    if d.bus is not None:
        out.append((d.bus.run(done), "bus"))
    n = Notifier.from_env()
    if n is not None:
        out.append((notify_task(d, n, done), "notify"))
    return out
