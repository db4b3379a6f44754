"""A loopback UDP relay between the simulator and the daemon that timestamps every setpoint on the wire.

``python -m tests.reliability.udp_relay DAEMON_PORT OUT.json``: binds 127.0.0.1 on an OS-chosen port and
prints ``relay-ready PORT``; the simulator sends there (``--mavlink udpout:127.0.0.1:PORT``). Datagrams from
the simulator go to the daemon from a second socket; the daemon's replies go back to the simulator's
address. Every SET_ATTITUDE_TARGET frame the daemon sends is recorded (``time.monotonic()``, the system-wide
monotonic clock, comparable with the test's own), and so is every HIGHRES_IMU from the simulator (its
``time_usec`` and when it passed): written to OUT.json on SIGTERM / SIGINT.

A process of its own, so that what loads or blocks the daemon's process (the test's) does not delay it.
"""

from __future__ import annotations

import json
import selectors
import signal
import socket
import sys
import time

SET_ATTITUDE_TARGET = 82
HIGHRES_IMU = 105
LOOPBACK = "127.0.0.1"


def frames(data: bytes) -> list[tuple[int, bytes]]:
    """(message id, payload) of the MAVLink frames in one datagram (v2 and v1 framing)."""
    out: list[tuple[int, bytes]] = []
    i = 0
    while i + 8 <= len(data):
        if data[i] == 0xFD and i + 12 <= len(data):
            n = data[i + 1]
            out.append((data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16, data[i + 10:i + 10 + n]))
            i += 12 + n + (13 if data[i + 2] & 0x01 else 0)
        elif data[i] == 0xFE:
            out.append((data[i + 5], data[i + 6:i + 6 + data[i + 1]]))
            i += 8 + data[i + 1]
        else:
            break
    return out


def main() -> int:
    daemon_port, out_path = int(sys.argv[1]), sys.argv[2]
    sim_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sim_side.bind((LOOPBACK, 0))
    daemon_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    daemon_side.bind((LOOPBACK, 0))
    daemon_side.connect((LOOPBACK, daemon_port))
    for s in (sim_side, daemon_side):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.setblocking(False)
    stop = False

    def on_signal(_sig: int, _frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    sel = selectors.DefaultSelector()
    sel.register(sim_side, selectors.EVENT_READ)
    sel.register(daemon_side, selectors.EVENT_READ)
    sim_addr: tuple[str, int] | None = None
    setpoints_t: list[float] = []
    imu: list[tuple[int, float]] = []  # (time_usec, passed at)
    forwarded = [0, 0]
    print(f"relay-ready {sim_side.getsockname()[1]}", flush=True)
    while not stop:
        for key, _ in sel.select(0.1):
            sock = key.fileobj
            while True:
                try:
                    data, addr = sock.recvfrom(65536)  # type: ignore[union-attr]
                except (BlockingIOError, ConnectionRefusedError):
                    break
                now = time.monotonic()
                if sock is sim_side:
                    sim_addr = addr
                    imu.extend((int.from_bytes(p[:8].ljust(8, b"\0"), "little"), now)
                               for i, p in frames(data) if i == HIGHRES_IMU)
                    try:
                        daemon_side.send(data)
                        forwarded[0] += 1
                    except (BlockingIOError, ConnectionRefusedError):
                        pass
                else:
                    setpoints_t.extend(now for i, _ in frames(data) if i == SET_ATTITUDE_TARGET)
                    if sim_addr is not None:
                        try:
                            sim_side.sendto(data, sim_addr)
                            forwarded[1] += 1
                        except BlockingIOError:
                            pass
    with open(out_path, "w") as f:
        json.dump({"setpoints_t": setpoints_t, "imu": imu, "to_daemon": forwarded[0], "to_sim": forwarded[1]}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
