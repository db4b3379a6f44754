"""``companion demo``: the simulator and the daemon in two processes, a live terminal view, a summary."""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import math
import shutil
import tempfile
from pathlib import Path
from typing import Any

from rich import box
from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.table import Table

from companion.demo.orchestrate import DemoResult, DemoRun, DemoSpec

MAX_EVENTS_SHOWN = 8
_SHORT = {"HIGHRES_IMU": "imu", "ATTITUDE_QUATERNION": "attitude", "LOCAL_POSITION_NED": "position",
          "ACTUATOR_OUTPUT_STATUS": "outputs", "SERVO_OUTPUT_RAW": "outputs", "EXTENDED_SYS_STATE": "landed"}
QUIET_EVENTS = ("contact", "contact_end", "calibration")


def _vec(v: Any, fmt: str = "{:+.2f}", sep: str = ", ") -> str:
    if not v:
        return "-"
    return "(" + sep.join(fmt.format(x) if x is not None else "nan" for x in v) + ")"


def _event_line(e: dict[str, Any]) -> str:
    t = e.get("t_s") or 0.0
    kind = e.get("type")
    if kind == "collision":
        return (f"{t:7.3f}  [bold red]collision[/] point_b {_vec(e.get('contact_point_b'), sep=',')} m "
                f"n {_vec(e.get('plane_normal_ned'), sep=',')} {e.get('surface_class')}")
    if kind == "reflex":
        return f"{t:7.3f}  [bold yellow]reflex[/] {e.get('reaction')} ({e.get('reason')})"
    if kind == "reflex_end":
        return f"{t:7.3f}  [yellow]reflex end[/] -> {e.get('state')} ({e.get('reason')})"
    if kind == "mode_change":
        return f"{t:7.3f}  mode {e.get('old_mode')} -> {e.get('new_mode')}"
    if kind == "link":
        return f"{t:7.3f}  link {e.get('what')}: {e.get('detail')}"
    if kind == "fault":
        return f"{t:7.3f}  [magenta]fault[/] {e.get('fault')}: {e.get('detail')}"
    return f"{t:7.3f}  {kind}"


class LiveView:
    def __init__(self, spec: DemoSpec) -> None:
        self.spec = spec
        self.status: dict[str, Any] | None = None
        self.events: list[dict[str, Any]] = []
        self.live: Live | None = None

    def on_status(self, s: dict[str, Any]) -> None:
        self.status = s
        if self.live is not None:
            self.live.update(self.render())

    def on_event(self, e: dict[str, Any]) -> None:
        if e.get("type") not in QUIET_EVENTS:
            self.events.append(e)
        if self.live is not None:
            self.live.update(self.render())

    def render(self) -> Panel:
        s = self.status or {}
        t = Table.grid(padding=(0, 2))
        t.add_column(style="bold")
        t.add_column()
        f = s.get("force_ned")
        fn = math.sqrt(sum(x * x for x in f)) if f else float("nan")
        t.add_row("vehicle time", f"{s.get('t_s', 0.0):.2f} s   ({self.spec.autopilot}, {self.spec.speed:g}x)")
        t.add_row("autopilot", f"{s.get('mode')}  armed={s.get('armed')}")
        t.add_row("companion", f"{s.get('authority')} / {s.get('control_state')}"
                  + ("  [magenta]inhibited[/]" if s.get("inhibited") else ""))
        t.add_row("force NED", f"{_vec(f)} N   |f| {fn:.2f} N")
        t.add_row("torque NED", f"{_vec(s.get('torque_ned'), '{:+.3f}')} N m")
        rates = s.get("streams_hz") or {}
        t.add_row("streams Hz", "  ".join(f"{_SHORT.get(k, k)} {v:g}" for k, v in rates.items()) or "-")
        st = s.get("stats") or {}
        t.add_row("setpoints", f"{st.get('setpoints_sent', 0)} sent, {st.get('setpoints_resent', 0)} re-sent, "
                  f"loop lag max {st.get('loop_lag_max_ms', 0.0):.1f} ms")
        ev = Table.grid()
        for e in self.events[-MAX_EVENTS_SHOWN:]:
            ev.add_row(_event_line(e))
        return Panel(Group(t, Panel(ev, title="events", border_style="dim")),
                     title=f"companion demo: {self.spec.scenario}, reaction {self.spec.reaction}")


def _truth_rows(out: Path) -> list[dict[str, float]]:
    with (out / "truth.csv").open() as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def summarise(res: DemoResult, con: Console) -> None:
    out = res.out_dir
    contacts = []
    if (out / "contacts.jsonl").exists():
        contacts = [json.loads(x) for x in (out / "contacts.jsonl").read_text().splitlines() if x.strip()]
    hits = [c for c in contacts if c["obstacle"] != "ground"]
    con.print(f"[bold]{res.spec.scenario}[/]: {len(hits)} impact(s) in the truth, "
              f"{len(res.of_type('collision'))} collision event(s) from the companion ({res.wall_s:.1f} s)")
    tab = Table(title="collisions: companion vs truth", box=box.SIMPLE, padding=(0, 1), pad_edge=False)
    for c in ("t s", "m/s", "point_b m", "cm", "normal NED", "deg", "class"):
        tab.add_column(c, no_wrap=True)
    for e in res.of_type("collision"):
        near = min(hits, key=lambda h: abs(h["t_start_s"] - e["t_s"]), default=None)
        p_b, n_e = e.get("contact_point_b"), e.get("plane_normal_ned")
        perr = nerr = "-"
        if near is not None and p_b and n_e:
            perr = f"{100.0 * math.dist(p_b, near['point_b']):.1f}"
            dot = sum(a * b for a, b in zip(n_e, near["surface_normal_ned"]))
            nerr = f"{math.degrees(math.acos(max(-1.0, min(1.0, dot)))):.1f}"
        tab.add_row(f"{e['t_s']:.3f}", f"{near['impact_speed_m_s']:.2f}" if near else "-",
                    _vec(p_b, "{:+.2f}", " ").strip("()"), perr, _vec(n_e, "{:+.2f}", " ").strip("()"), nerr,
                    str(e.get("surface_class")))
    con.print(tab)
    for e in res.of_type("reflex") + res.of_type("reflex_end"):
        con.print(_event_line(e))
    if (out / "truth.csv").exists():
        rows = _truth_rows(out)
        last = rows[-1]
        p = (last["pos_ned_x"], last["pos_ned_y"], last["pos_ned_z"])
        second = [h for h in hits[1:] if h["impact_speed_m_s"] >= 0.1]
        con.print(f"final position NED {_vec(p, '{:+.3f}')} m; later impacts >= 0.1 m/s: {len(second)}")
    s = res.last_status or {}
    st = s.get("stats") or {}
    con.print(f"daemon: {st.get('imu_samples', 0)} IMU samples, {st.get('setpoints_sent', 0)} setpoints "
              f"({st.get('unsafe_setpoints', 0)} unsafe), loop lag p99 {st.get('loop_lag_p99_ms', 0)} ms")
    con.print(f"exit codes: sim {res.sim_rc}, daemon {res.daemon_rc}")


def run_demo_cli(args: argparse.Namespace) -> int:
    spec = DemoSpec(scenario=args.scenario, reaction=args.reaction, mode=args.mode, autopilot=args.autopilot,
                    speed=args.speed, seed=args.seed)
    tmp = None
    if args.out:
        out = Path(args.out)
    else:
        tmp = tempfile.mkdtemp(prefix="companion-demo-")
        out = Path(tmp)
    con = Console()
    view = LiveView(spec)
    runner = DemoRun(spec, out, on_status=None if args.no_ui else view.on_status,
                     on_event=(lambda e: con.print(_event_line(e)) if e.get("type") not in QUIET_EVENTS else None)
                     if args.no_ui else view.on_event)
    try:
        if args.no_ui:
            res = asyncio.run(runner.run())
        else:
            with Live(view.render(), console=con, refresh_per_second=10, transient=False) as live:
                view.live = live
                res = asyncio.run(runner.run())
        summarise(res, con)
        if args.out:
            con.print(f"kept in {out}: truth.csv contacts.jsonl sim.tlog events.jsonl *.log")
        if not res.ok:
            con.print(runner.log_tails())
        return 0 if res.ok else 1
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
