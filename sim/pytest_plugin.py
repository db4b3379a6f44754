"""pytest plugin: a flying simulated PX4 or ArduPilot Copter in one fixture (docs/CI.md).

Registered as the ``pytest11`` entry point ``companion_sim`` of this package, so installing the
package is enough (or ``-p sim.pytest_plugin``). Fixtures:

* ``sim_vehicle``: one simulated vehicle (``companion sim --mavlink``) in a child process, ready
  (its link open) when the test starts. Configure it with a marker,
  ``@pytest.mark.sim_vehicle(autopilot="ardupilot", speed=4, scenario="ground", seed=1)``, or
  indirectly, ``@pytest.mark.parametrize("sim_vehicle", [{"autopilot": "px4"}], indirect=True)``.
* ``sim_vehicle_factory``: ``factory(**options)`` starts one more vehicle (several in one test:
  distinct system ids, one URL each).
* ``companion_daemon``: ``companion run`` against ``sim_vehicle``; its journal and events.

Options (``SimVehicleFactory.start``): ``autopilot`` (px4 | ardupilot), ``scenario``, ``speed``
(simulated s per wall s), ``seed``, ``sysid``, ``realistic`` (default True: the real autopilot's
pre-arm warm-up and take-off; False: arm at once), ``arm_warmup_s``, ``signing`` (True: a random
key, MAVLink 2 signing required; or the key bytes), ``link`` ("udpin": the vehicle listens on a
port the OS chose, clients send first; "udpout": it sends to a free port clients listen on),
``duration_s``, ``extra_args``. Command line: ``--sim-speed X`` and ``--sim-fast`` change the
defaults for every vehicle.

Everything is on loopback (127.0.0.1) with ports chosen by the OS; every child is stopped
(SIGINT, then SIGKILL after 10 s) and reaped at teardown, also when the test failed, timed out or
was interrupted. A failing test's report carries each vehicle's log tail and truth summary (and
the daemon's log tail) as report sections and ``user_properties`` (junit XML).

This module imports nothing heavy: the simulator runs in its own process.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from sim.harness import (
    LOOPBACK,
    READY_TIMEOUT_S,
    STOP_TIMEOUT_S,
    DaemonProcess,
    SimOptions,
    SimProcess,
    SimTruth,
    cli_args,
    end_all,
    free_tcp_port,
    free_udp_port,
    read_jsonl,
    url_port,
)

DEFAULT_SPEED = 1.0
DEFAULT_DURATION_S = 600.0  # simulated; the truth is kept in memory at the physics rate (~250 B per ms)
LOG_TAIL_LINES = 40
DAEMON_READY_TIMEOUT_S = 60.0

_vehicles_key = pytest.StashKey[list["SimVehicle"]]()
_daemons_key = pytest.StashKey[list["CompanionDaemon"]]()


# ------------------------------------------------------------------------ handles
@dataclass(eq=False)
class SimVehicle:
    """One simulated vehicle: where to connect, its process, and after the flight its truth."""

    process: SimProcess
    options: SimOptions
    workdir: Path
    signing_key: bytes | None = None
    _truth: SimTruth | None = field(default=None, repr=False)
    _rc: int | None = field(default=None, repr=False)

    # ---------------------------------------------------------------- where
    @property
    def url(self) -> str:
        """The simulator's link as bound, e.g. ``udpin:127.0.0.1:40123`` (docs/MAVLINK_SIM.md "URLs")."""
        assert self.process.url is not None
        return self.process.url

    @property
    def port(self) -> int:
        return url_port(self.url)

    @property
    def listens(self) -> bool:
        """The vehicle listens (clients send first: ``udpout``); otherwise it sends to ``port``."""
        return self.url.startswith(("udpin:", "udp:"))

    @property
    def mavsdk_url(self) -> str:
        """For ``Mavsdk.add_any_connection``: ``udpout://127.0.0.1:P`` or ``udpin://127.0.0.1:P``."""
        return f"{'udpout' if self.listens else 'udpin'}://{LOOPBACK}:{self.port}"

    @property
    def pymavlink_url(self) -> str:
        """For ``mavutil.mavlink_connection``: ``udpout:127.0.0.1:P`` (send a HEARTBEAT first) or ``udpin:...``."""
        return f"{'udpout' if self.listens else 'udpin'}:{LOOPBACK}:{self.port}"

    @property
    def sysid(self) -> int:
        return self.options.sysid

    @property
    def autopilot(self) -> str:
        return self.options.autopilot

    @property
    def speed(self) -> float:
        return self.options.speed

    @property
    def realistic(self) -> bool:
        """The real autopilot's timing (pre-arm warm-up, take-off kinematics), not the fast one."""
        return bool(self.options.realistic)

    @property
    def pid(self) -> int | None:
        return self.process.pid

    @property
    def log_path(self) -> Path:
        return self.process.log_path

    @property
    def truth_dir(self) -> Path:
        assert self.options.truth_dir is not None
        return self.options.truth_dir

    @property
    def tlog_path(self) -> Path | None:
        return self.options.tlog_path

    # ------------------------------------------------------------- lifetime
    @property
    def running(self) -> bool:
        return self.process.running

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """End the flight (SIGINT: the simulator writes its truth and exits 0). Safe to call again."""
        if self._rc is None:
            self._rc = self.process.stop(signal.SIGINT, timeout_s)
        return self._rc

    @property
    def truth(self) -> SimTruth:
        """The ground truth of the whole run; stops the vehicle first if it is still flying."""
        if self._truth is None:
            self.stop()
            self._truth = SimTruth.load(self.truth_dir)
        return self._truth

    def truth_summary(self) -> str:
        try:
            return self.truth.summary()
        except (OSError, ValueError) as e:
            return f"truth: not available ({e})"

    def log_tail(self, n: int = LOG_TAIL_LINES) -> str:
        return self.process.log_tail(n)

    def __repr__(self) -> str:
        state = f"url={self.process.url}" if self.running else f"rc={self.process.returncode}"
        return f"<SimVehicle {self.autopilot} sysid={self.sysid} {state} pid={self.pid}>"


@dataclass(eq=False)
class CompanionDaemon:
    """``companion run`` on a simulated vehicle's link: its journal and its events."""

    process: DaemonProcess
    journal_path: Path
    vehicle: SimVehicle
    zenoh_endpoint: str | None = None  # "tcp/127.0.0.1:P" when started with zenoh=True
    _rc: int | None = field(default=None, repr=False)

    @property
    def events(self) -> list[dict[str, Any]]:
        """The journal so far (every event, appended and flushed before anything else; docs/EVENTS.md)."""
        return read_jsonl(self.journal_path)

    @property
    def stdout_events(self) -> list[dict[str, Any]]:
        """Events as printed on stdout (``--status-json``), in arrival order."""
        return list(self.process.events)

    @property
    def last_status(self) -> dict[str, Any] | None:
        return self.process.last_status

    def wait_event(self, pred: Callable[[dict[str, Any]], bool], timeout_s: float) -> dict[str, Any]:
        return self.process.wait_event(pred, timeout_s)

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """SIGINT: control handed back, exit 0. Safe to call again."""
        if self._rc is None:
            self._rc = self.process.stop(signal.SIGINT, timeout_s)
        return self._rc

    @property
    def log_path(self) -> Path:
        return self.process.log_path

    def log_tail(self, n: int = LOG_TAIL_LINES) -> str:
        return self.process.log_tail(n)


# ----------------------------------------------------------------------- factory
class SimVehicleFactory:
    """Starts vehicles for one test and ends them all at teardown."""

    def __init__(self, workdir: Path, defaults: dict[str, Any]) -> None:
        self.workdir = workdir
        self.defaults = defaults
        self.vehicles: list[SimVehicle] = []

    def _next_sysid(self) -> int:
        used = {v.sysid for v in self.vehicles}
        return next(i for i in range(1, 256) if i not in used)

    def __call__(self, **options: Any) -> SimVehicle:
        return self.start(**options)

    def fleet(self, n: int, **options: Any) -> list[SimVehicle]:
        """``n`` vehicles started side by side (system ids 1..n unless used), each with ``options``."""
        if "sysid" in options:
            raise ValueError("fleet() numbers the vehicles itself")
        vs = [self.start(wait=False, **options) for _ in range(n)]
        for v in vs:
            v.process.wait_ready(options.get("ready_timeout_s", READY_TIMEOUT_S))
        return vs

    def start(self, *, autopilot: str | None = None, scenario: str | None = None, speed: float | None = None,
              seed: int | None = None, sysid: int | None = None, realistic: bool | None = None,
              arm_warmup_s: float | None = None, signing: bool | bytes = False, link: str = "udpin",
              duration_s: float | None = None, tlog: bool = True, extra_args: tuple[str, ...] | list[str] = (),
              ready_timeout_s: float = READY_TIMEOUT_S, wait: bool = True) -> SimVehicle:
        d = self.defaults
        sysid = self._next_sysid() if sysid is None else int(sysid)
        if sysid in {v.sysid for v in self.vehicles}:
            raise ValueError(f"sysid {sysid} is already used by another vehicle of this test")
        n = len(self.vehicles) + 1
        wd = self.workdir / f"vehicle{n}-sysid{sysid}"
        wd.mkdir(parents=True, exist_ok=True)
        key: bytes | None = None
        key_file: Path | None = None
        if signing:
            key = secrets.token_bytes(32) if signing is True else bytes(signing)
            key_file = wd / "signing.key"
            key_file.write_bytes(key)
            os.chmod(key_file, 0o600)
        if link == "udpin":
            mavlink = f"udpin:{LOOPBACK}:0"  # the OS chooses; the ready line tells
        elif link == "udpout":
            mavlink = f"udpout:{LOOPBACK}:{free_udp_port()}"
        else:
            raise ValueError(f"link must be 'udpin' or 'udpout', got {link!r}")
        opts = SimOptions(
            mavlink=mavlink, scenario=scenario or d.get("scenario", "ground"),
            autopilot=autopilot or d.get("autopilot", "px4"),
            speed=float(speed if speed is not None else d.get("speed", DEFAULT_SPEED)),
            seed=seed if seed is not None else d.get("seed"), sysid=sysid,
            realistic=bool(realistic if realistic is not None else d.get("realistic", True)),
            arm_warmup_s=arm_warmup_s if arm_warmup_s is not None else d.get("arm_warmup_s"),
            duration_s=duration_s if duration_s is not None else d.get("duration_s", DEFAULT_DURATION_S),
            signing_key_file=key_file, truth_dir=wd / "truth", tlog_path=(wd / "sim.tlog") if tlog else None,
            extra=tuple(extra_args) or tuple(d.get("extra_args", ())))
        proc = SimProcess(wd / "sim.log", options=opts, cwd=None)
        v = SimVehicle(process=proc, options=opts, workdir=wd, signing_key=key)
        self.vehicles.append(v)  # before start: a failed start is still ended and reported
        if wait:
            proc.start(ready_timeout_s)
        else:
            proc.launch()
        return v

    def close(self) -> None:
        for v in self.vehicles:  # all at once: each writes its truth in parallel
            v.process.send_signal(signal.SIGINT)
        for v in self.vehicles:
            v.stop()


def _marker_options(node: pytest.Item | None, name: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if node is None:
        return out
    for m in reversed(list(node.iter_markers(name))):  # closest marker wins
        out.update(m.kwargs)
    return out


def _defaults(config: pytest.Config) -> dict[str, Any]:
    d: dict[str, Any] = {}
    speed = config.getoption("sim_speed", None)
    if speed is not None:
        d["speed"] = float(speed)
    if config.getoption("sim_fast", False):
        d["realistic"] = False
    return d


# ---------------------------------------------------------------------- fixtures
@pytest.fixture
def sim_vehicle_factory(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory,
                        ) -> Iterator[SimVehicleFactory]:
    """``factory(**options)`` -> a started :class:`SimVehicle`; all of them ended at teardown."""
    workdir = tmp_path_factory.mktemp("sim")
    f = SimVehicleFactory(workdir, _defaults(request.config))
    request.node.stash[_vehicles_key] = f.vehicles
    try:
        yield f
    finally:
        f.close()


@pytest.fixture
def sim_vehicle(request: pytest.FixtureRequest, sim_vehicle_factory: SimVehicleFactory) -> SimVehicle:
    """One simulated vehicle, ready; options from ``@pytest.mark.sim_vehicle(...)`` or indirect params."""
    opts = _marker_options(request.node, "sim_vehicle")
    param = getattr(request, "param", None)
    if isinstance(param, dict):
        opts.update(param)
    elif isinstance(param, str):
        opts["autopilot"] = param
    elif param is not None:
        raise TypeError(f"sim_vehicle params must be a dict of options or an autopilot name, got {param!r}")
    return sim_vehicle_factory.start(**opts)


@pytest.fixture
def companion_daemon(request: pytest.FixtureRequest, sim_vehicle: SimVehicle) -> Iterator[CompanionDaemon]:
    """``companion run --config configs/companion/sim.toml`` on ``sim_vehicle``'s link, connected (its
    ``autopilot_found`` event seen). ``@pytest.mark.companion_daemon(reaction=, mode=, config=, args=[...],
    zenoh=False)``."""
    o = _marker_options(request.node, "companion_daemon")
    v = sim_vehicle
    if not v.listens:
        raise ValueError("companion_daemon needs the vehicle's default link (link='udpin')")
    wd = v.workdir / "daemon"
    wd.mkdir(parents=True, exist_ok=True)
    journal = wd / "events.jsonl"
    config = o.get("config")
    if config is None:
        from companion.config.paths import config_root  # light: paths only

        config = config_root() / "companion" / "sim.toml"
    args = [*cli_args(), "-v", "run", "--config", str(config), "--link", f"udpout:{LOOPBACK}:{v.port}",
            "--journal", str(journal), "--status-json", "--set", f"vehicle.sysid={v.sysid}"]
    if o.get("reaction"):
        args += ["--reaction", str(o["reaction"])]
    if o.get("mode"):
        args += ["--mode", str(o["mode"])]
    endpoint = None
    if o.get("zenoh"):
        endpoint = f"tcp/{LOOPBACK}:{free_tcp_port()}"
        args += ["--zenoh-listen", endpoint]
    if v.signing_key is not None:
        key_file = v.options.signing_key_file
        args += ["--set", f'link.signing_key_file="{key_file}"']
    args += [str(a) for a in o.get("args", ())]
    proc = DaemonProcess(wd / "daemon.log", args)
    d = CompanionDaemon(process=proc, journal_path=journal, vehicle=v, zenoh_endpoint=endpoint)
    daemons = request.node.stash.setdefault(_daemons_key, [])
    daemons.append(d)
    proc.launch()
    try:
        proc.wait_event(lambda e: e.get("type") == "link" and e.get("what") == "autopilot_found",
                        float(o.get("ready_timeout_s", DAEMON_READY_TIMEOUT_S)))
        yield d
    finally:
        d.stop()


# ------------------------------------------------------------------------- hooks
def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("companion_sim", "simulated vehicles (sim_vehicle fixture)")
    g.addoption("--sim-speed", type=float, default=None, metavar="X",
                help="simulated seconds per wall second for every sim_vehicle (default 1)")
    g.addoption("--sim-fast", action="store_true", default=False,
                help="sim_vehicle: arm at once and take off simply instead of the real autopilot's timing")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "sim_vehicle(**options): options of the sim_vehicle fixture "
                                       "(autopilot, scenario, speed, seed, sysid, realistic, signing, link, ...)")
    config.addinivalue_line("markers", "companion_daemon(**options): options of the companion_daemon fixture "
                                       "(reaction, mode, config, args, zenoh)")


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Generator[None, Any, Any]:
    rep = yield
    if not rep.failed:
        return rep
    vehicles = item.stash.get(_vehicles_key, [])
    daemons = item.stash.get(_daemons_key, [])
    if call.when == "call":
        # the test is over: end the flights now, so their truth is written and can be summarised
        for d in daemons:
            with contextlib.suppress(Exception):
                d.stop()
        for v in vehicles:
            with contextlib.suppress(Exception):
                v.stop()
    for v in vehicles:
        label = f"sim_vehicle {v.autopilot} sysid {v.sysid}"
        rep.sections.append((f"{label}: log tail ({v.log_path})", v.log_tail()))
        if not v.running:
            rep.sections.append((f"{label}: truth summary ({v.truth_dir})", v.truth_summary()))
        if call.when == "call":
            item.user_properties.append((f"sim_vehicle_{v.sysid}_log", str(v.log_path)))
            item.user_properties.append((f"sim_vehicle_{v.sysid}_truth", str(v.truth_dir)))
    for d in daemons:
        rep.sections.append((f"companion_daemon: log tail ({d.log_path})", d.log_tail()))
        if call.when == "call":
            item.user_properties.append(("companion_daemon_journal", str(d.journal_path)))
    return rep


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session: pytest.Session) -> None:
    end_all()  # an interrupted session (KeyboardInterrupt) may skip a fixture's teardown


def pytest_unconfigure(config: pytest.Config) -> None:
    end_all()


__all__ = ["CompanionDaemon", "SimTruth", "SimVehicle", "SimVehicleFactory"]
