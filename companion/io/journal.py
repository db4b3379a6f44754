"""The on-disk event journal: JSON lines, appended and flushed before an event goes anywhere else.

Each record is one event (docs/EVENTS.md) plus ``seq``, a per-daemon sequence
number that starts at the journal's last ``seq`` + 1, so a reader can tell a gap
from a quiet vehicle and the numbering survives restarts. Files rotate by size:
``events.jsonl`` is the live file, ``events.jsonl.1`` the previous one, and so on
(``keep`` files in all). A torn last line (power lost mid-write) is skipped on
read, never fatal.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

DEFAULT_ROTATE_BYTES = 16 * 1024 * 1024
DEFAULT_KEEP = 5


def _decode_lines(data: bytes, path: Path) -> Iterator[dict[str, Any]]:
    lines = data.split(b"\n")
    for i, raw in enumerate(lines):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            if i == len(lines) - 1:
                log.warning("journal %s: torn last line skipped (%d bytes)", path, len(raw))
            else:
                log.warning("journal %s: unreadable line %d skipped", path, i + 1)
            continue
        if isinstance(rec, dict):
            yield rec


def journal_files(path: Path) -> list[Path]:
    """The journal's files, oldest first (``path.N`` ... ``path.1``, ``path``)."""
    rotated = []
    for p in path.parent.glob(path.name + ".*"):
        suffix = p.name[len(path.name) + 1:]
        if suffix.isdigit():
            rotated.append((int(suffix), p))
    out = [p for _, p in sorted(rotated, reverse=True)]
    if path.exists():
        out.append(path)
    return out


def read_journal(path: Path) -> list[dict[str, Any]]:
    """Every readable record of the journal at ``path`` (with its rotated files), oldest first."""
    recs: list[dict[str, Any]] = []
    for p in journal_files(path):
        recs.extend(_decode_lines(p.read_bytes(), p))
    return recs


class Journal:
    """Append-only JSONL with size-based rotation. ``append`` returns the record's sequence number."""

    def __init__(self, path: Path, *, rotate_bytes: int = DEFAULT_ROTATE_BYTES, keep: int = DEFAULT_KEEP,
                 fsync: bool = False) -> None:
        if rotate_bytes < 1024:
            raise ValueError(f"journal rotate_bytes must be at least 1024, got {rotate_bytes}")
        if keep < 1:
            raise ValueError(f"journal keep must be at least 1, got {keep}")
        self.path = path
        self.rotate_bytes = rotate_bytes
        self.keep = keep
        self.fsync = fsync  # fsync every record: survives power loss, costs ~ms per event on SD cards
        path.parent.mkdir(parents=True, exist_ok=True)
        last = read_journal(path)
        self.seq = max((int(r["seq"]) for r in last if isinstance(r.get("seq"), int)), default=0)
        self._f = path.open("ab")
        self._repair_torn_tail()
        self.written = 0

    def _repair_torn_tail(self) -> None:
        # a torn last line must not glue itself to the next record
        size = self._f.tell()
        if size == 0:
            return
        with self.path.open("rb") as r:
            r.seek(size - 1)
            if r.read(1) != b"\n":
                self._f.write(b"\n")
                self._f.flush()

    def append(self, record: dict[str, Any]) -> int:
        self.seq += 1
        rec = dict(record)
        rec["seq"] = self.seq
        line = json.dumps(rec, separators=(",", ":"), allow_nan=False).encode() + b"\n"
        if self._f.tell() + len(line) > self.rotate_bytes and self._f.tell() > 0:
            self._rotate()
        self._f.write(line)
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())
        self.written += 1
        return self.seq

    def _rotate(self) -> None:
        self._f.close()
        for i in range(self.keep - 1, 0, -1):
            src = self.path.with_name(f"{self.path.name}.{i}")
            if src.exists():
                if i + 1 >= self.keep:
                    src.unlink()
                else:
                    src.replace(self.path.with_name(f"{self.path.name}.{i + 1}"))
        if self.keep > 1:
            self.path.replace(self.path.with_name(f"{self.path.name}.1"))
        else:
            self.path.unlink()
        self._f = self.path.open("ab")
        log.info("journal %s rotated", self.path)

    def close(self) -> None:
        """Flush and close; safe to call more than once."""
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
