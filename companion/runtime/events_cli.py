"""``companion events FILE|DIR [--follow] [--jsonl OUT]``: a journal, readably.

A table, newest last (seq, vehicle time, type, the fields that matter for the type); ``--follow``
keeps printing records as the daemon appends them (across rotation); ``--jsonl OUT`` writes the
plain events (docs/EVENTS.md, no ``seq``), as ``companion evaluate`` writes them. Imports stay
light: rich is loaded by the handler.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

FOLLOW_POLL_S = 0.25
_SKIP = {"v", "type", "t_s", "seq", "settings"}
_KEYS = {  # the fields shown first, per type; the rest follow while they fit
    "collision": ("force_ned", "contact_point_b", "surface_class", "confidence", "approach_speed_m_s"),
    "contact": ("force_ned", "contact_point_b"),
    "contact_end": ("duration_s",),
    "fault": ("fault", "detail"),
    "reflex": ("reaction", "reason", "pos_ned"),
    "reflex_end": ("reaction", "reason", "pos_ned"),
    "mode_change": ("old_mode", "new_mode", "armed", "by_companion"),
    "link": ("what", "detail"),
    "landing": ("consistent", "tilt_deg"),
    "calibration": ("kind", "status", "thrust_scale"),
}
DETAIL_CHARS = 110


def resolve_journal(path: Path) -> Path:
    """FILE, or in DIR its ``events.jsonl`` (else the one ``*.jsonl`` there)."""
    if path.is_dir():
        cand = path / "events.jsonl"
        if cand.exists():
            return cand
        found = sorted(path.glob("*.jsonl"))
        if len(found) != 1:
            raise FileNotFoundError(f"{path}: no events.jsonl (and {len(found)} other *.jsonl files)")
        return found[0]
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such journal")
    return path


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, list):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    if v is None:
        return "-"
    return str(v)


def summary(rec: dict[str, Any]) -> str:
    first = _KEYS.get(str(rec.get("type")), ())
    keys = [k for k in first if k in rec] + [k for k in rec if k not in _SKIP and k not in first]
    out = " ".join(f"{k}={_fmt(rec[k])}" for k in keys)
    return out if len(out) <= DETAIL_CHARS else out[:DETAIL_CHARS - 1] + "…"


def row(rec: dict[str, Any]) -> tuple[str, str, str, str]:
    t = rec.get("t_s")
    return (str(rec.get("seq", "")), f"{t:.3f}" if isinstance(t, int | float) else "-", str(rec.get("type", "?")),
            summary(rec))


def to_plain(recs: list[dict[str, Any]]) -> str:
    return "".join(json.dumps({k: v for k, v in r.items() if k != "seq"}, separators=(",", ":")) + "\n"
                   for r in recs)


def _follow(path: Path, last_seq: int, size: int, con: Any) -> None:
    """``size``: the file's size before the table was read (a record appended meanwhile is not missed)."""
    from companion.io.journal import read_journal

    while True:
        time.sleep(FOLLOW_POLL_S)
        now = path.stat().st_size if path.exists() else 0
        if now == size:
            continue
        size = now  # grew, or rotated (smaller): either way the records past last_seq are new
        for r in read_journal(path):
            seq = r.get("seq")
            if isinstance(seq, int) and seq > last_seq:
                last_seq = seq
                s, t, ty, d = row(r)
                con.print(f"{s:>6} {t:>10} [bold]{ty:<12}[/bold] {d}", highlight=False)
                con.file.flush()  # a follower piped into tee or grep sees each record at once


def run_events(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from companion.io.journal import read_journal

    path = resolve_journal(Path(args.path))
    size = path.stat().st_size
    recs = read_journal(path)
    if args.jsonl:
        out = Path(args.jsonl)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(to_plain(recs))
    con = Console()
    table = Table(title=f"{path} ({len(recs)} events)")
    for c, j in (("seq", "right"), ("t_s", "right"), ("type", "left"), ("detail", "left")):
        table.add_column(c, justify=j)  # type: ignore[arg-type]
    for r in recs:
        table.add_row(*row(r))
    con.print(table)
    if args.jsonl:
        con.print(f"wrote {len(recs)} events to {args.jsonl}")
    if args.follow:
        con.file.flush()
        last = max((r["seq"] for r in recs if isinstance(r.get("seq"), int)), default=0)
        try:
            _follow(path, last, size, con)
        except KeyboardInterrupt:
            return 0
    return 0


def add_events_parser(sub: Any) -> None:
    e = sub.add_parser("events", help="print a daemon's event journal as a table; convert it to events.jsonl")
    e.add_argument("path", metavar="FILE|DIR", help="the journal (with its rotated FILE.N), or a directory holding it")
    e.add_argument("--follow", action="store_true", help="keep printing records as they are appended")
    e.add_argument("--jsonl", metavar="OUT", help="write the plain events (no seq) to OUT as JSON lines")
    e.set_defaults(func=run_events)
