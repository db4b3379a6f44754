"""What the simulated autopilot does with each message it receives.

Commands (COMMAND_LONG and COMMAND_INT) are answered with COMMAND_ACK; parameters
with PARAM_VALUE; setpoints are validated and handed to the personality; TIMESYNC
and PING requests are answered. HEARTBEATs from others are noted, never acted on.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from companion.core.frames import quat_to_euler
from companion.link._mav import Message, mav
from companion.link.codec import LinkCounters
from companion.link.modes import FORCE_MAGIC
from companion.link.msgids import MsgId
from companion.link.transport import Peer
from sim.mavlink.params import ParamSetError
from sim.mavlink.personalities import Personality
from sim.mavlink.setpoints import SetpointRejected, decode_attitude_target, decode_position_target
from sim.mavlink.streams import REQUESTABLE, MessageFactory, StreamScheduler
from sim.simulator import Simulator

log = logging.getLogger(__name__)

REJECT_NOTICE_PERIOD_S = 1.0  # wall seconds between STATUSTEXTs about rejected setpoints of one kind

_RELATIVE_FRAMES = (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
_AMSL_FRAMES = (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT)


class Outbox(Protocol):
    def send(self, msg: Message) -> None: ...

    def notify(self, severity: int, text: str) -> None: ...

    def send_status_report(self) -> None: ...


@dataclass(frozen=True, slots=True)
class Command:
    """COMMAND_LONG or COMMAND_INT, normalised: params 5..7 are x, y, z for COMMAND_INT."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    frame: int | None  # COMMAND_INT only
    src_system: int
    src_component: int


def _finite_int(v: float) -> int | None:
    return int(v) if math.isfinite(v) else None


class Dispatcher:
    def __init__(self, sim: Simulator, personality: Personality, scheduler: StreamScheduler,
                 factory: MessageFactory, counters: LinkCounters, out: Outbox, sysid: int = 1, compid: int = 1) -> None:
        self.sim = sim
        self.p = personality
        self.sched = scheduler
        self.f = factory
        self.counters = counters
        self.out = out
        self.sysid = sysid
        self.compid = compid
        self.m = factory.m
        self._last_notice: dict[str, float] = {}
        self._handlers: dict[int, Callable[[Message, Peer], None]] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mav.MAVLINK_MSG_ID_COMMAND_LONG: self._command_long,
            mav.MAVLINK_MSG_ID_COMMAND_INT: self._command_int,
            mav.MAVLINK_MSG_ID_SET_MODE: self._set_mode,
            mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._param_request_list,
            mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._param_request_read,
            mav.MAVLINK_MSG_ID_PARAM_SET: self._param_set,
            mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._set_attitude_target,
            mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._set_position_target,
            mav.MAVLINK_MSG_ID_TIMESYNC: self._timesync,
            mav.MAVLINK_MSG_ID_PING: self._ping,
        }

    def handle(self, msg: Message, peer: Peer) -> None:
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid:
            self.counters.rx_own_echo += 1  # our own frames looped back by a router: never act on them
            return
        h = self._handlers.get(msg.get_msgId())
        if h is not None:
            h(msg, peer)

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.sysid) or (target_component is not None
                                                   and target_component not in (0, self.compid)):
            self.counters.rx_not_for_us += 1
            return False
        return True

    # ---------------------------------------------------------------- others
    def _heartbeat(self, msg: Message, peer: Peer) -> None:
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if (peer.sysid, peer.compid, peer.mav_type) != (sysid, compid, msg.type):
            peer.sysid, peer.compid, peer.mav_type = sysid, compid, msg.type
            log.info("MAVLink: %s is system %d component %d (type %d, autopilot %d)", peer.name, sysid, compid,
                     msg.type, msg.autopilot)

    def _timesync(self, msg: Message, peer: Peer) -> None:
        now_ns = round(self.sim.t_s * 1e9)
        if msg.tc1 == 0:
            self.out.send(self.m.timesync_encode(now_ns, msg.ts1))
            return
        sent = self.f.timesync_sent_ns.pop(msg.ts1, None)
        if sent is not None:
            log.debug("timesync with %s: round trip %.3f ms (sim clock)", peer.name, (self.sim.t_s - sent) * 1e3)

    def _ping(self, msg: Message, peer: Peer) -> None:
        if msg.target_system == 0:
            self.out.send(self.m.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    # -------------------------------------------------------------- commands
    def _command_long(self, msg: Message, peer: Peer) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(Command(msg.command, p, None, msg.get_srcSystem(), msg.get_srcComponent()))

    def _command_int(self, msg: Message, peer: Peer) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(Command(msg.command, p, msg.frame, msg.get_srcSystem(), msg.get_srcComponent()))

    def _ack(self, cmd: Command, result: int) -> None:
        self.out.send(self.m.command_ack_encode(cmd.command, result, 0, 0, cmd.src_system, cmd.src_component))

    def _command(self, cmd: Command) -> None:
        c, p = cmd.command, cmd.params
        follow: Callable[[], None] | None = None
        t = self.sim.t_s
        if c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            force = p[1] in FORCE_MAGIC
            if p[0] == 1.0:
                r = self.p.arm(force)
            elif p[0] == 0.0:
                r = self.p.disarm(force)
            else:
                r = mav.MAV_RESULT_DENIED
        elif c == mav.MAV_CMD_NAV_TAKEOFF:
            relative = None
            if cmd.frame in _RELATIVE_FRAMES:
                relative = True
            elif cmd.frame in _AMSL_FRAMES:
                relative = False
            r = self.p.takeoff(p[6], relative)
        elif c == mav.MAV_CMD_NAV_LAND:
            r = self.p.land()
        elif c == mav.MAV_CMD_DO_SET_MODE:
            r = self.p.do_set_mode(p[0], p[1], p[2])
        elif c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid = _finite_int(p[0])
            r = mav.MAV_RESULT_DENIED if mid is None else self.sched.set_interval(mid, p[1], t)
        elif c == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = _finite_int(p[0])
            if mid is None:
                r = mav.MAV_RESULT_DENIED
            else:
                r = mav.MAV_RESULT_ACCEPTED
                follow = lambda: self.out.send(self.m.message_interval_encode(mid, self.sched.interval_us(mid)))  # noqa: E731
        elif c == mav.MAV_CMD_REQUEST_MESSAGE:
            r, follow = self._request_message(p)
        elif c == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if p[0] == 1.0:
                r = mav.MAV_RESULT_ACCEPTED
                follow = lambda: self.out.send(self.f.autopilot_version())  # noqa: E731
            else:
                r = mav.MAV_RESULT_DENIED
        else:
            r = mav.MAV_RESULT_UNSUPPORTED
        log.debug("t=%.3f command %d from %d/%d: result %d", t, c, cmd.src_system, cmd.src_component, r)
        self._ack(cmd, r)
        if follow is not None:
            follow()

    def _request_message(self, p: tuple[float, ...]) -> tuple[int, Callable[[], None] | None]:
        mid = _finite_int(p[0])
        if mid is None or mid not in REQUESTABLE:
            return self.p.unknown_request_result, None  # PX4 DENIED, ArduPilot FAILED
        if mid == MsgId.STATUSTEXT:
            return mav.MAV_RESULT_ACCEPTED, self.out.send_status_report
        msg = self.f.build(mid)
        if msg is None:
            return mav.MAV_RESULT_FAILED, None  # e.g. HIGHRES_IMU before the first sample
        return mav.MAV_RESULT_ACCEPTED, lambda: self.out.send(msg)

    def _set_mode(self, msg: Message, peer: Peer) -> None:
        if not self._for_us(msg.target_system):
            return
        r = self.p.set_mode_message(msg.base_mode, msg.custom_mode)
        self.out.send(self.m.command_ack_encode(mav.MAV_CMD_DO_SET_MODE, r, 0, 0, msg.get_srcSystem(),
                                                msg.get_srcComponent()))

    # ------------------------------------------------------------ parameters
    def _param_value(self, name: str) -> Message:
        ps = self.p.params
        d = ps.definition(name)
        return self.m.param_value_encode(name.encode("ascii"), ps.wire_value(name), int(d.ptype), len(ps),
                                         ps.index_of(name))

    def _param_request_list(self, msg: Message, peer: Peer) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        for name in self.p.params.names:
            self.out.send(self._param_value(name))

    def _param_request_read(self, msg: Message, peer: Peer) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        ps = self.p.params
        name = ps.name_at(msg.param_index) if msg.param_index >= 0 else str(msg.param_id)
        if name is None or name not in ps:
            log.debug("PARAM_REQUEST_READ for unknown parameter %r / index %d", msg.param_id, msg.param_index)
            return
        self.out.send(self._param_value(name))

    def _param_set(self, msg: Message, peer: Peer) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        ps = self.p.params
        name = str(msg.param_id)
        if name not in ps:
            log.debug("PARAM_SET for unknown parameter %r", name)
            return
        try:
            ps.set(name, ps.from_wire(name, msg.param_value, msg.param_type))
        except ParamSetError as e:
            self.out.notify(mav.MAV_SEVERITY_WARNING, f"{name}: set rejected, {e}")
        self.out.send(self._param_value(name))  # the value now in force, changed or not

    # ------------------------------------------------------------- setpoints
    def _rejected(self, what: str, reason: str) -> None:
        self.counters.rx_rejected_setpoints += 1
        key = f"{what}:{reason}"
        now = time.monotonic()
        if now - self._last_notice.get(key, -math.inf) >= REJECT_NOTICE_PERIOD_S:
            self._last_notice[key] = now
            self.out.notify(mav.MAV_SEVERITY_WARNING, f"{what} rejected: {reason}")
        log.debug("t=%.3f %s rejected: %s", self.sim.t_s, what, reason)

    def _set_attitude_target(self, msg: Message, peer: Peer) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        try:
            target = decode_attitude_target(msg.type_mask, msg.q, msg.body_roll_rate, msg.body_pitch_rate,
                                            msg.body_yaw_rate, msg.thrust)
            sp = self.p.attitude_setpoint(target)
        except SetpointRejected as e:
            self._rejected("SET_ATTITUDE_TARGET", str(e))
            return
        if sp is not None:
            self.p.apply_setpoint(sp)

    def _set_position_target(self, msg: Message, peer: Peer) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        yaw = float(quat_to_euler(self.sim.est.q_ned_b)[2])
        try:
            target = decode_position_target(msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                                            (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw, yaw)
            sp = self.p.position_setpoint(target)
        except SetpointRejected as e:
            self._rejected("SET_POSITION_TARGET", str(e))
            return
        if sp is not None:
            self.p.apply_setpoint(sp)
