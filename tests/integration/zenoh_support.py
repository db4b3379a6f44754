"""Zenoh peers for the tests: loopback tcp on a free port, multicast scouting off, and a
subscriber that records what it hears (Zenoh threads) and lets the test wait on it."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def open_session(*, listen: list[str] | None = None, connect: list[str] | None = None,
                 extra: dict[str, Any] | None = None) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen or []))
    c.insert_json5("connect/endpoints", json.dumps(connect or []))
    for k, v in (extra or {}).items():
        c.insert_json5(k, json.dumps(v))
    return zenoh.open(c)


class Recorder:
    """Samples on a key expression, decoded as JSON where they are JSON."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.items: list[tuple[str, Any, float]] = []  # key, payload, monotonic time received
        self._cond = threading.Condition()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        raw = s.payload.to_bytes()
        try:
            val: Any = json.loads(raw)
        except ValueError:
            val = raw
        with self._cond:
            self.items.append((str(s.key_expr), val, time.monotonic()))
            self._cond.notify_all()

    def wait(self, pred: Callable[[list[tuple[str, Any, float]]], bool], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not pred(self.items):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"condition not met in {timeout_s} s; got {len(self.items)} samples")
                self._cond.wait(left)

    @property
    def payloads(self) -> list[Any]:
        with self._cond:
            return [p for _, p, _ in self.items]


class LivelinessWatch:
    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.changes: list[tuple[str, str]] = []  # key, "put" | "delete"
        self._cond = threading.Condition()
        self.sub = session.liveliness().declare_subscriber(key, self._on, history=True)

    def _on(self, s: zenoh.Sample) -> None:
        with self._cond:
            self.changes.append((str(s.key_expr), "put" if s.kind == zenoh.SampleKind.PUT else "delete"))
            self._cond.notify_all()

    def wait_for(self, change: tuple[str, str], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while change not in self.changes:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"{change} not seen in {timeout_s} s: {self.changes}")
                self._cond.wait(left)


def query(session: zenoh.Session, key: str, *, payload: Any = None, parameters: str | None = None,
          timeout_s: float = 5.0) -> list[tuple[bool, Any]]:
    """Every reply: (ok, decoded JSON payload)."""
    kw: dict[str, Any] = {"timeout": timeout_s}
    if payload is not None:
        kw["payload"] = json.dumps(payload).encode()
    sel = key if parameters is None else f"{key}?{parameters}"
    out = []
    for r in session.get(sel, **kw):
        if r.ok is not None:
            out.append((True, json.loads(r.ok.payload.to_bytes())))
        else:
            assert r.err is not None
            out.append((False, json.loads(r.err.payload.to_bytes())))
    return out

