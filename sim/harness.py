"""Child processes for tests: the simulator (``companion sim --mavlink``) and the daemon
(``companion run``), on loopback, ended and reaped by their PID.

The pytest plugin (``sim.pytest_plugin``) and the project's own integration tests share this one
implementation. Each child's stderr (its log) goes to a file; its stdout is read by a thread (the
simulator's ready line ``mavlink-sim ready URL ...``, the daemon's JSON status and events). A
child is stopped with SIGINT (the simulator then writes its truth, the daemon hands control
back), killed with SIGKILL if it has not exited within the stop timeout, and always waited for.
On Linux a child started from the main thread also dies with its parent (PR_SET_PDEATHSIG), so
even a test runner that is killed or calls ``os._exit`` (pytest-timeout's thread method) leaves
no simulator behind. Every live child is kept in a registry that ``end_all()`` clears.

Also here: free loopback ports, the ground truth read back after a flight (``SimTruth``) and
its one-paragraph summary for failure reports.
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import ctypes
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
# the first start after a change to sim/kernel/ recompiles the physics kernel (numba): be patient
READY_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 10.0  # SIGINT -> exit; the simulator writes its truth in this time (then SIGKILL)
POLL_S = 0.01  # async waits poll the child (no asyncio child watcher: works from any loop)
READY_RE = re.compile(r"mavlink-sim ready (\S+)")
LOOPBACK = "127.0.0.1"

_PR_SET_PDEATHSIG = 1
_live: set[Child] = set()
_live_lock = threading.Lock()


# ------------------------------------------------------------------------- ports
def free_udp_port() -> int:
    """A currently free loopback UDP port (for a peer that must listen first, e.g. MAVSDK ``udpin://``)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def port_in_use(port: int, kind: str = "udp") -> bool:
    """Whether something on this machine holds ``port`` on loopback (we cannot bind it)."""
    st = socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM
    with socket.socket(socket.AF_INET, st) as s:
        try:
            s.bind((LOOPBACK, port))
        except OSError:
            return True
    return False


def url_port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def child_pids(pid: int | None = None) -> list[int]:
    """PIDs whose parent is ``pid`` (default: this process), from /proc (Linux); [] elsewhere."""
    pid = os.getpid() if pid is None else pid
    out = []
    try:
        entries = os.listdir("/proc")
    except OSError:
        return []
    for e in entries:
        if not e.isdigit():
            continue
        try:
            stat = Path(f"/proc/{e}/stat").read_text()
        except OSError:
            continue
        # "pid (comm) state ppid ...": comm may hold spaces and parentheses
        fields = stat[stat.rfind(")") + 2:].split()
        if len(fields) > 1 and fields[0] != "Z" and int(fields[1]) == pid:
            out.append(int(e))
    return out


def _die_with_parent() -> None:
    """In the child between fork and exec: SIGKILL when the parent (thread) goes away."""
    with contextlib.suppress(Exception):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def end_all(timeout_s: float = STOP_TIMEOUT_S) -> int:
    """Stop every child still alive (SIGINT, then SIGKILL); returns how many there were. Safe to call twice."""
    with _live_lock:
        live = list(_live)
    for c in live:
        c.stop(timeout_s=timeout_s)
    return len(live)


atexit.register(end_all, 2.0)


# ------------------------------------------------------------------------- child
class Child:
    """One child process: stdout lines read by a thread, stderr (the log) to ``log_path``.

    Sync (``start``/``stop``/``wait``, ``with``) and async (``astart``/``astop``/``await_exit``,
    ``async with``) use the same process; every stop is idempotent."""

    def __init__(self, name: str, args: Sequence[str], log_path: Path, *, cwd: Path | None = None,
                 env: dict[str, str] | None = None, keep_lines: int = 2000) -> None:
        self.name = name
        self.args = list(args)
        self.log_path = log_path
        self.cwd = cwd
        self.env = dict(os.environ if env is None else env, MAVLINK20="1", PYTHONUNBUFFERED="1")
        self.proc: subprocess.Popen[bytes] | None = None
        self.lines: deque[str] = deque(maxlen=keep_lines)  # stdout, latest kept
        self.t_start_wall: float | None = None
        self._cond = threading.Condition()
        self._eof = False
        self._reader: threading.Thread | None = None
        self._log: Any = None
        self._stop_sent = False  # SIGINT/SIGTERM sent once: a second one would cut the child's clean exit short

    # ------------------------------------------------------------------ start
    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def returncode(self) -> int | None:
        return self.proc.poll() if self.proc is not None else None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def launch(self) -> None:
        """Start the process (returns at once)."""
        if self.proc is not None:
            raise RuntimeError(f"{self.name}: already started")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = self.log_path.open("wb")
        main = threading.current_thread() is threading.main_thread()
        # PDEATHSIG follows the creating thread: only from the main thread (a worker thread may end first)
        pre = _die_with_parent if (main and sys.platform.startswith("linux")) else None
        self.proc = subprocess.Popen(self.args, cwd=self.cwd, env=self.env, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=self._log, preexec_fn=pre)
        self.t_start_wall = time.monotonic()
        with _live_lock:
            _live.add(self)
        self._reader = threading.Thread(target=self._read_stdout, name=f"{self.name}-stdout", daemon=True)
        self._reader.start()

    def _read_stdout(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for raw in iter(self.proc.stdout.readline, b""):
            line = raw.decode(errors="replace").rstrip("\n")
            self.on_line(line)
            with self._cond:
                self.lines.append(line)
                self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def on_line(self, line: str) -> None:
        """Called in the reader thread for every stdout line."""

    def wait_line(self, pred: Callable[[str], bool], timeout_s: float) -> str:
        """The first stdout line (already read or to come) matching ``pred``; RuntimeError if the child
        exits first, TimeoutError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.lines:
                    if pred(line):
                        return line
                if self._eof:
                    raise RuntimeError(f"{self.name} exited (code {self.returncode_after(1.0)}) before it was "
                                       f"ready:\n{self.log_tail()}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"{self.name} not ready within {timeout_s:g} s:\n{self.log_tail()}")
                self._cond.wait(min(left, 0.5))

    async def await_line(self, pred: Callable[[str], bool], timeout_s: float) -> str:
        async with asyncio.timeout(timeout_s):
            while True:
                try:
                    return self.wait_line(pred, 0.0)
                except TimeoutError:
                    await asyncio.sleep(POLL_S)

    def returncode_after(self, timeout_s: float) -> int | None:
        if self.proc is None:
            return None
        with contextlib.suppress(subprocess.TimeoutExpired):
            return self.proc.wait(timeout_s)
        return None

    # ------------------------------------------------------------------- stop
    def wait(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """Wait for the exit (TimeoutError after ``timeout_s``)."""
        assert self.proc is not None
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise TimeoutError(f"{self.name} (pid {self.proc.pid}) still running after {timeout_s:g} s") from None
        self._reaped()
        return rc

    async def await_exit(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        assert self.proc is not None
        async with asyncio.timeout(timeout_s):
            while self.proc.poll() is None:  # noqa: ASYNC110 - a Popen has no awaitable exit: poll it
                await asyncio.sleep(POLL_S)
        self._reaped()
        return int(self.proc.returncode)

    def send_signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            if sig in (signal.SIGINT, signal.SIGTERM):
                if self._stop_sent:
                    return  # already asked: the child is writing its truth / handing control back
                self._stop_sent = True
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)

    def kill(self) -> None:
        """Last resort, by our child's PID only."""
        self.send_signal(signal.SIGKILL)

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """``sig``, wait up to ``timeout_s``, then SIGKILL and wait; the exit code (None if never started)."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            self.send_signal(sig)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
                p.wait()
        self._reaped()
        return p.returncode

    async def astop(self, sig: int = signal.SIGINT, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            self.send_signal(sig)
            try:
                await self.await_exit(timeout_s)
            except TimeoutError:
                self.kill()
                await self.await_exit(timeout_s)
        self._reaped()
        return p.returncode

    def _reaped(self) -> None:
        with _live_lock:
            _live.discard(self)
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(1.0)  # EOF follows the exit
        if self._log is not None:
            self._log.close()
            self._log = None
        if self.proc is not None and self.proc.stdout is not None:
            self.proc.stdout.close()

    # -------------------------------------------------------------------- log
    def log_tail(self, n: int = 40) -> str:
        if self._log is not None:
            with contextlib.suppress(ValueError):
                self._log.flush()
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name} pid={self.pid} rc={self.returncode}>"


# --------------------------------------------------------------------- simulator
def cli_args() -> list[str]:
    return [sys.executable, "-m", "companion.cli"]


@dataclass(frozen=True, slots=True)
class SimOptions:
    """What ``companion sim --mavlink`` is started with (docs/MAVLINK_SIM.md)."""

    mavlink: str = "udpin:127.0.0.1:0"  # port 0: the OS chooses, the ready line tells
    scenario: str = "ground"
    autopilot: str = "px4"  # px4 | ardupilot
    speed: float = 1.0
    seed: int | None = None
    sysid: int = 1
    realistic: bool | None = None  # None: the simulator's default (fast)
    arm_warmup_s: float | None = None
    duration_s: float | None = None  # None: the scenario's
    signing_key_file: Path | None = None
    truth_dir: Path | None = None
    tlog_path: Path | None = None
    verbose: int = 1
    extra: tuple[str, ...] = ()

    def args(self) -> list[str]:
        a = [*cli_args()]
        if self.verbose:
            a.append("-" + "v" * self.verbose)
        a += ["sim", "--scenario", self.scenario, "--mavlink", self.mavlink, "--speed", f"{self.speed:g}",
              "--autopilot", self.autopilot]
        if self.sysid != 1:
            a += ["--sysid", str(self.sysid)]
        if self.realistic is not None:
            a.append("--realistic" if self.realistic else "--fast")
        if self.arm_warmup_s is not None:
            a += ["--arm-warmup", f"{self.arm_warmup_s:g}"]
        if self.seed is not None:
            a += ["--seed", str(self.seed)]
        if self.duration_s is not None:
            a += ["--duration", f"{self.duration_s:g}"]
        if self.signing_key_file is not None:
            a += ["--signing-key", str(self.signing_key_file)]
        if self.truth_dir is not None:
            a += ["--truth", str(self.truth_dir)]
        if self.tlog_path is not None:
            a += ["--tlog", str(self.tlog_path)]
        return a + list(self.extra)


class SimProcess(Child):
    """``companion sim --mavlink`` in a child process; ``url`` is the link as bound (from the ready line).

    ``SimProcess(log_path, mavlink=..., scenario=, speed=, autopilot=, extra=[...])``, or
    ``SimProcess(log_path, options=SimOptions(...))``."""

    def __init__(self, log_path: Path, *, mavlink: str | None = None, scenario: str = "ground", speed: float = 1.0,
                 autopilot: str = "px4", extra: Sequence[str] | None = None, options: SimOptions | None = None,
                 cwd: Path | None = REPO) -> None:
        if options is None:
            options = SimOptions(mavlink=mavlink or "udpin:127.0.0.1:0", scenario=scenario, speed=speed,
                                 autopilot=autopilot, extra=tuple(extra or ()))
        self.options = options
        super().__init__(f"sim[{options.autopilot} sysid {options.sysid}]", options.args(), log_path, cwd=cwd)
        self.url: str | None = None
        self.t_ready_wall: float | None = None
        self.ready_line: str | None = None

    def start(self, timeout_s: float = READY_TIMEOUT_S) -> str:
        """Start and wait for the ready line; the bound URL. The child is ended if it does not come up."""
        self.launch()
        return self.wait_ready(timeout_s)

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> str:
        """After ``launch()``: wait for the ready line (the child is ended if it does not come up)."""
        try:
            return self._ready(self.wait_line(lambda s: READY_RE.search(s) is not None, timeout_s))
        except BaseException:
            self.stop(signal.SIGKILL, 5.0)
            raise

    async def astart(self, timeout_s: float = READY_TIMEOUT_S) -> str:
        self.launch()
        try:
            return self._ready(await self.await_line(lambda s: READY_RE.search(s) is not None, timeout_s))
        except BaseException:
            self.stop(signal.SIGKILL, 5.0)
            raise

    def _ready(self, line: str) -> str:
        m = READY_RE.search(line)
        assert m is not None
        self.ready_line = line
        self.url = m.group(1)
        self.t_ready_wall = time.monotonic()
        return self.url

    @property
    def port(self) -> int:
        assert self.url is not None, "not ready"
        return url_port(self.url)

    def __enter__(self) -> SimProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    async def __aenter__(self) -> SimProcess:
        await self.astart()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.astop()


# ---------------------------------------------------------------------- daemon
class DaemonProcess(Child):
    """``companion run ... --status-json`` in a child process: its events and statuses as they arrive."""

    def __init__(self, log_path: Path, args: Sequence[str], *, cwd: Path | None = None) -> None:
        super().__init__("companion-daemon", args, log_path, cwd=cwd)
        self.events: list[dict[str, Any]] = []  # every event on stdout, in order
        self.last_status: dict[str, Any] | None = None
        self.n_status = 0
        self._ev = threading.Condition()

    def on_line(self, line: str) -> None:
        try:
            d = json.loads(line)
        except ValueError:
            return
        if not isinstance(d, dict):
            return
        if d.get("kind") == "status":
            self.last_status = d
            self.n_status += 1
        elif d.get("kind") == "event":
            with self._ev:
                self.events.append(d)
                self._ev.notify_all()

    def wait_event(self, pred: Callable[[dict[str, Any]], bool], timeout_s: float) -> dict[str, Any]:
        """The first event (already seen or to come) matching ``pred``."""
        deadline = time.monotonic() + timeout_s
        with self._ev:
            while True:
                for e in self.events:
                    if pred(e):
                        return e
                if not self.running:
                    raise RuntimeError(f"the daemon exited (code {self.returncode}):\n{self.log_tail()}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no such daemon event within {timeout_s:g} s:\n{self.log_tail()}")
                self._ev.wait(min(left, 0.25))


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """Every JSON object line of ``path`` (a torn or bad line is skipped); [] if there is no file."""
    out: list[dict[str, Any]] = []
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return out
    for line in text.splitlines():
        with contextlib.suppress(ValueError):
            d = json.loads(line)
            if isinstance(d, dict):
                out.append(d)
    return out


# ----------------------------------------------------------------------- truth
@dataclass(slots=True)
class SimTruth:
    """The simulator's ground truth of one flight (``--truth DIR``: truth.csv at the physics rate,
    contacts.jsonl, meta.json; docs/SCENARIOS.md "Truth output"). Arrays are per physics step."""

    t_s: np.ndarray  # (N,) s, simulated time
    pos_ned: np.ndarray  # (N, 3) m, scenario NED frame, ground at z = 0 (up is -z)
    vel_ned: np.ndarray  # (N, 3) m/s
    q_ned_b: np.ndarray  # (N, 4) w, x, y, z: body FRD -> NED
    omega_b: np.ndarray  # (N, 3) rad/s, body rates
    force_ext_ned: np.ndarray  # (N, 3) N, external force: contacts, pushes, unmodelled aerodynamics
    torque_ext_b: np.ndarray  # (N, 3) N m, external torque, body axes
    contacts: list[dict[str, Any]] = field(default_factory=list)  # one per contact episode (contacts.jsonl)
    meta: dict[str, Any] = field(default_factory=dict)
    columns: list[str] = field(default_factory=list)
    data: np.ndarray | None = None  # every column of truth.csv (``columns`` names them)

    @classmethod
    def load(cls, truth_dir: Path) -> SimTruth:
        csv = truth_dir / "truth.csv"
        with csv.open() as f:
            header = f.readline().strip().split(",")
        data = np.loadtxt(csv, delimiter=",", skiprows=1, ndmin=2)
        if data.size == 0:
            data = np.zeros((0, len(header)))

        def cols(*names: str) -> np.ndarray:
            return data[:, [header.index(n) for n in names]]

        xyz = ("x", "y", "z")
        meta_p = truth_dir / "meta.json"
        meta = json.loads(meta_p.read_text()) if meta_p.exists() else {}
        return cls(t_s=data[:, 0], pos_ned=cols(*(f"pos_ned_{a}" for a in xyz)),
                   vel_ned=cols(*(f"vel_ned_{a}" for a in xyz)), q_ned_b=cols("q_w", "q_x", "q_y", "q_z"),
                   omega_b=cols(*(f"omega_b_{a}" for a in xyz)),
                   force_ext_ned=cols(*(f"force_ext_ned_{a}" for a in xyz)),
                   torque_ext_b=cols(*(f"torque_ext_b_{a}" for a in xyz)),
                   contacts=read_jsonl(truth_dir / "contacts.jsonl"), meta=meta, columns=header, data=data)

    @property
    def altitude_m(self) -> np.ndarray:
        """Height above the ground (m, up positive)."""
        return -self.pos_ned[:, 2]

    @property
    def max_altitude_m(self) -> float:
        return float(self.altitude_m.max()) if len(self.t_s) else 0.0

    def at(self, t_s: float) -> int:
        """Row index of the step nearest ``t_s``."""
        return int(np.clip(np.searchsorted(self.t_s, t_s), 0, max(len(self.t_s) - 1, 0)))

    def summary(self) -> str:
        """A few lines for a failure report."""
        n = len(self.t_s)
        if n == 0:
            return "truth: no samples"
        f = np.linalg.norm(self.force_ext_ned, axis=1)
        k = int(np.argmax(self.altitude_m))
        p_end = self.pos_ned[-1]
        lines = [
            f"truth: {self.meta.get('scenario', '?')} seed {self.meta.get('seed', '?')}, "
            f"{self.t_s[0]:.3f}..{self.t_s[-1]:.3f} s simulated, {n} steps",
            f"  max altitude {self.altitude_m[k]:.2f} m at t={self.t_s[k]:.2f} s; end position NED "
            f"({p_end[0]:.2f}, {p_end[1]:.2f}, {p_end[2]:.2f}) m, speed {np.linalg.norm(self.vel_ned[-1]):.2f} m/s",
            f"  external force: max {f.max():.1f} N at t={self.t_s[int(np.argmax(f))]:.3f} s, "
            f"end {f[-1]:.1f} N",
            f"  contacts: {len(self.contacts)}",
        ]
        for c in self.contacts[:5]:
            lines.append(f"    {c.get('obstacle')}: t={c.get('t_start_s', 0):.3f}..{c.get('t_end_s', 0):.3f} s, "
                         f"peak {c.get('peak_force_n', 0):.1f} N, impact {c.get('impact_speed_m_s', 0):.2f} m/s")
        return "\n".join(lines)
