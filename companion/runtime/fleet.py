"""``companion fleet [--zenoh-connect ENDPOINT] [--once]``: every vehicle's daemon on one screen.

Who is up comes from the daemons' liveliness tokens (``companion/*/alive``); each second every
daemon's ``status`` and ``contacts`` are queried with one wildcard query each, and the events of
all vehicles (``companion/*/event/**``) are followed. The merged contact map is the union of the
vehicles' maps, each surface labelled with its vehicle: every map is in its own vehicle's local
NED frame, so surfaces of two vehicles line up only where their local origins coincide.

Zenoh callbacks arrive on Zenoh's threads; the view's state is guarded by one lock and read by
the (synchronous) terminal loop.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections import deque
from typing import Any

FLEET_PERIOD_S = 1.0
QUERY_TIMEOUT_S = 2.0
RECENT_EVENTS = 12


def _vehicle_of(key: str) -> str:
    parts = key.split("/")
    return parts[1] if len(parts) > 1 and parts[0] == "companion" else "?"


class FleetView:
    """The fleet as seen from one Zenoh session (multicast scouting off, explicit endpoints)."""

    def __init__(self, *, connect: list[str], listen: list[str] | None = None, mode: str = "client") -> None:
        import zenoh

        self._zenoh = zenoh
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(mode))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("connect/endpoints", json.dumps(connect))
        c.insert_json5("listen/endpoints", json.dumps(listen or []))
        self.session = zenoh.open(c)
        self._lock = threading.Lock()
        self.alive: dict[str, bool] = {}
        self.status: dict[str, dict[str, Any]] = {}
        self.contacts: dict[str, dict[str, Any]] = {}
        self.events: deque[dict[str, Any]] = deque(maxlen=RECENT_EVENTS)
        self.last_seq: dict[str, int] = {}
        self._subs = [
            self.session.liveliness().declare_subscriber("companion/*/alive", self._on_alive, history=True),
            self.session.declare_subscriber("companion/*/event/**", self._on_event),
        ]

    def _on_alive(self, s: Any) -> None:
        with self._lock:
            self.alive[_vehicle_of(str(s.key_expr))] = s.kind == self._zenoh.SampleKind.PUT

    def _on_event(self, s: Any) -> None:
        try:
            rec = json.loads(s.payload.to_bytes())
        except ValueError:
            return
        v = _vehicle_of(str(s.key_expr))
        with self._lock:
            self.events.append({"vehicle": v, **rec})
            if isinstance(rec.get("seq"), int):
                self.last_seq[v] = rec["seq"]

    def _query(self, key: str) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for r in self.session.get(key, timeout=QUERY_TIMEOUT_S):
            if r.ok is None:
                continue
            try:
                out[_vehicle_of(str(r.ok.key_expr))] = json.loads(r.ok.payload.to_bytes())
            except ValueError:
                continue
        return out

    def refresh(self) -> None:
        """One round of status and contacts queries (blocking, up to the query timeout)."""
        st = self._query("companion/*/status")
        cm = self._query("companion/*/contacts")
        with self._lock:
            self.status.update(st)
            self.contacts.update(cm)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            names = sorted(set(self.alive) | set(self.status))
            vehicles = {v: {"alive": self.alive.get(v, False), "status": self.status.get(v),
                            "surfaces": len((self.contacts.get(v) or {}).get("surfaces", [])),
                            "last_seq": self.last_seq.get(v)} for v in names}
            merged = [{"vehicle": v, **s} for v in sorted(self.contacts)
                      for s in self.contacts[v].get("surfaces", [])]
            return {"v": 1, "vehicles": vehicles, "contacts": merged, "recent_events": list(self.events)}

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _render(snap: dict[str, Any]) -> Any:
    from rich.console import Group
    from rich.table import Table

    vt = Table(title="vehicles")
    for c in ("vehicle", "up", "authority/state", "mode", "armed", "IMU Hz", "zenoh", "events", "surfaces"):
        vt.add_column(c)
    for name, v in snap["vehicles"].items():
        st = v["status"] or {}
        zs = st.get("zenoh") or {}
        vt.add_row(name, "yes" if v["alive"] else "[red]no[/red]",
                   f"{st.get('authority', '-')}/{st.get('control_state', '-')}", str(st.get("mode")),
                   str(st.get("armed")), str((st.get("streams_hz") or {}).get("HIGHRES_IMU", "-")),
                   f"{zs.get('pending_events', '-')} pending", str(v["last_seq"] or "-"), str(v["surfaces"]))
    ct = Table(title="contact map (each vehicle's local NED)")
    for c in ("vehicle", "id", "point_ned m", "normal_ned", "hits", "class"):
        ct.add_column(c)
    for s in snap["contacts"]:
        ct.add_row(s["vehicle"], str(s["id"]), ", ".join(f"{x:.2f}" for x in s["point_ned"]),
                   ", ".join(f"{x:.2f}" for x in s["normal_ned"]), str(s["hits"]), s["surface_class"])
    et = Table(title="recent events")
    for c in ("vehicle", "seq", "t_s", "type"):
        et.add_column(c)
    for e in snap["recent_events"]:
        et.add_row(e["vehicle"], str(e.get("seq", "")), f"{e.get('t_s') or 0.0:.3f}", str(e.get("type")))
    return Group(vt, ct, et)


def run_fleet(args: argparse.Namespace) -> int:
    view = FleetView(connect=list(args.zenoh_connect or []), listen=list(args.zenoh_listen or []),
                     mode=args.zenoh_mode)
    try:
        time.sleep(args.settle)  # the liveliness history and the routes arrive first
        if args.once:
            view.refresh()
            print(json.dumps(view.snapshot(), separators=(",", ":")))
            return 0
        from rich.live import Live

        with Live(_render(view.snapshot()), refresh_per_second=4) as live:
            while True:
                view.refresh()
                live.update(_render(view.snapshot()))
                time.sleep(FLEET_PERIOD_S)
    except KeyboardInterrupt:
        return 0
    finally:
        view.close()


def add_fleet_parser(sub: Any) -> None:
    f = sub.add_parser("fleet", help="every vehicle's status, events and the merged contact map, live (Zenoh)")
    f.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help="a router or daemon to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    f.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT", help="listen for daemons (repeatable)")
    # client by default: a router forwards between its clients and the daemons' peer sessions, but not from
    # one peer to another peer that has no listening endpoint (the daemons listen nowhere by default)
    f.add_argument("--zenoh-mode", choices=["peer", "client"], default="client")
    f.add_argument("--once", action="store_true", help="print one snapshot as JSON and exit")
    f.add_argument("--settle", type=float, default=1.0, help="seconds to wait for the fleet before the first look")
    f.set_defaults(func=run_fleet)
