"""systemd's notify protocol (``Type=notify``, ``WatchdogSec=``) without libsystemd.

One datagram per notification to ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract
namespace). Sends never block and never raise: a missing or full socket costs a notification,
not the daemon.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)


class Notifier:
    def __init__(self, address: str, watchdog_s: float | None = None) -> None:
        self.address = "\0" + address[1:] if address.startswith("@") else address
        self.watchdog_s = watchdog_s  # WatchdogSec, or None: no WATCHDOG=1 pings expected
        self._sock: socket.socket | None = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.setblocking(False)
        self.sent = 0
        self.failed = 0

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None) -> Notifier | None:
        """From NOTIFY_SOCKET and WATCHDOG_USEC (honoured only when WATCHDOG_PID is unset or ours)."""
        e = os.environ if env is None else env
        addr = e.get("NOTIFY_SOCKET")
        if not addr:
            return None
        wd: float | None = None
        usec = e.get("WATCHDOG_USEC")
        pid = e.get("WATCHDOG_PID")
        if usec and usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            wd = int(usec) / 1e6
        return cls(addr, wd)

    def send(self, msg: str) -> bool:
        s = self._sock
        if s is None:
            return False
        try:
            s.sendto(msg.encode(), self.address)
        except OSError as e:
            self.failed += 1
            if self.failed <= 3:
                log.warning("sd_notify to %s failed: %s", self.address.replace("\0", "@"), e)
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        """Safe to call more than once."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
