"""SIGINT / SIGTERM as a stop request for an asyncio service (the daemon and the simulator's endpoint)."""

from __future__ import annotations

import asyncio
import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any


@contextmanager
def stop_on_signals(loop: asyncio.AbstractEventLoop, callback: Callable[..., None], *args: Any) -> Iterator[None]:
    """Call ``callback(*args)`` on SIGINT or SIGTERM while inside; the handlers are removed on the way out.
    Outside the main thread nothing is installed: the owner stops the service itself (``request_stop_threadsafe``)."""
    installed: list[signal.Signals] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, callback, *args)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):
            break
    try:
        yield
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
