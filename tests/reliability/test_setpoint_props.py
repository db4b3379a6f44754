"""Property: every setpoint that leaves, over every send path, is finite and inside the envelope
(docs/RELIABILITY.md, "Setpoints").

The pure Driver + InteractionController are fed synthetic pipeline outputs: a flight at a random
velocity and attitude, a collision at a random normal (one reflex, sometimes a second during it),
then the estimated collision force and random pushes, now and then a non-finite estimate. Every
resulting SetpointCommand goes out through the daemon's ``_send_setpoint`` with the encoder the
daemon configures (PX4; ArduPilot with GUID_OPTIONS bit 3, thrust as thrust; ArduPilot with it
clear, thrust as a climb rate; the attitude form, and the body-rate form of impedance-full); the
bytes sent are decoded again by pymavlink (CRC checked) and their fields checked: all finite, the
quaternion unit, the tilt within the envelope, body rates within their limit, thrust in [0, 1],
and between consecutive attitude setpoints the thrust axis turning no faster than the tilt-rate limit.
"""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.control.controller import AfterReflex, ControllerParams, InteractionMode, ReactionKind
from companion.core.driver import Driver, DriverParams
from companion.core.estimation import CalibrationStatus, EstimatorKind, WrenchEstimate
from companion.core.pipeline import PipelineOutput
from companion.core.samples import LocalPosition
from companion.core.supervision.supervisor import Detection
from companion.io.encode import TYPE_MASK_ATTITUDE, TYPE_MASK_RATES, SetpointEncoder
from companion.link._mav import MAVLink
from companion.link.modes import AutopilotKind
from companion.runtime.app import TILT_ENCODER_MARGIN_DEG
from tests.reliability.harness import Autopilot, FakeLink, make_daemon, tilt_deg, udp_peer

DT = 0.004  # a 250 Hz IMU
FLOAT32_TILT_DEG = 1e-3  # the quaternion travels as float32
REFLEXES = {"n": 0}

DAEMON = make_daemon()
VEH = DAEMON.vehicle
AP = Autopilot()
LINK = FakeLink(DAEMON, udp_peer(DAEMON, 14550), AP.mav)
DAEMON.link = LINK  # type: ignore[assignment]


def encoder(kind: str, params: ControllerParams, up: float, down: float) -> SetpointEncoder:
    """As the daemon's _configure_autopilot builds it."""
    ap = AutopilotKind.PX4 if kind == "px4" else AutopilotKind.ARDUPILOT
    return SetpointEncoder(ap, 1, 1, params.envelope.tilt_max_deg + TILT_ENCODER_MARGIN_DEG,
                           thrust_is_climb_rate=kind == "ardupilot-climb", climb_up_m_s=up, climb_down_m_s=down,
                           max_rate_rad_s=params.max_rate_rad_s + 1e-6)


def unit(v: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.sqrt(sum(x * x for x in v))
    return (0.0, 0.0, -1.0) if n < 1e-6 else (v[0] / n, v[1] / n, v[2] / n)


def quat(axis: tuple[float, float, float], ang: float, yaw: float) -> tuple[float, float, float, float]:
    """Tilt ``ang`` about a horizontal axis, after yaw (body-to-NED)."""
    ax = unit((axis[0], axis[1], 0.0))
    s = math.sin(ang / 2)
    qt = (math.cos(ang / 2), ax[0] * s, ax[1] * s, 0.0)
    qy = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    w1, x1, y1, z1 = qt
    w2, x2, y2, z2 = qy
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def estimate(t: float, f: tuple[float, float, float], q: tuple[float, float, float, float]) -> WrenchEstimate:
    return WrenchEstimate(t, f, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), f, q, DT, True, True, False,
                          CalibrationStatus.OK, EstimatorKind.HYBRID)


vec = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))


@settings(max_examples=150, deadline=None)
@given(
    kind=st.sampled_from(["px4", "ardupilot", "ardupilot-climb"]),
    reaction=st.sampled_from([ReactionKind.STOP, ReactionKind.BOUNCE, ReactionKind.ADMITTANCE, ReactionKind.IMPEDANCE]),
    interaction=st.sampled_from(list(InteractionMode)),
    after=st.sampled_from(list(AfterReflex)),
    speed=st.floats(0.0, 6.0), heading=vec, normal=vec,
    tilt=st.floats(0.0, math.radians(60.0)), tilt_axis=vec, yaw=st.floats(-math.pi, math.pi),
    impact_n=st.floats(0.0, 80.0), push=st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-20, 20)),
    second=st.booleans(), poison=st.integers(0, 3), up=st.floats(0.5, 5.0), down=st.floats(0.5, 3.0),
    height=st.floats(0.05, 20.0),
)
def test_every_setpoint_sent_is_finite_and_inside_the_envelope(kind, reaction, interaction, after, speed,  # type: ignore[no-untyped-def]
                                                              heading, normal, tilt, tilt_axis, yaw, impact_n,
                                                              push, second, poison, up, down, height) -> None:
    p = ControllerParams(reaction=reaction, interaction=interaction, after_reflex=after)
    drv = Driver(VEH, p, DriverParams(prestream_s=0.0))
    DAEMON.encoder = encoder(kind, p, up, down)
    DAEMON.params = p
    n0 = len(LINK.setpoint_frames)
    unsafe0 = DAEMON.stats.unsafe_setpoints
    v = tuple(speed * c for c in unit(heading))
    nrm = unit(normal)
    q = quat(tilt_axis, tilt, yaw)
    pos = [0.0, 0.0, -height]
    t = 1.0
    t_hit = 1.2
    cmds = []
    for k in range(200):  # 0.8 s: 0.2 s of flight, the collision, 0.6 s of reflex
        t = 1.0 + k * DT
        for i in range(3):
            pos[i] += v[i] * DT
        dets = []
        f = (0.0, 0.0, 0.0)
        if abs(t - t_hit) < DT / 2 or (second and abs(t - t_hit - 0.1) < DT / 2):
            dets = [Detection(t, nrm, tuple(pos), (0.27, 0.0, 0.0))]
        if t >= t_hit:
            f = tuple(impact_n * c for c in nrm) if t < t_hit + 0.02 else push
            if poison and k % (7 * poison) == 0:
                f = (math.nan, math.inf, f[2])  # an estimate gone bad (the controller must not pass it on)
        out = PipelineOutput(t, estimate(t, f, q), estimate(t, f, q), [], [], dets,
                             LocalPosition(t, tuple(pos), v), True)
        tick = drv.on_output(out)
        if tick is None:
            continue
        cmds.append(tick.command)
        assert DAEMON._send_setpoint(tick.command)  # the encoder never refuses the controller's setpoint
    REFLEXES["n"] += drv.controller.reflexes
    assert drv.controller.reflexes >= 1
    assert DAEMON.stats.unsafe_setpoints == unsafe0
    frames = LINK.setpoint_frames[n0:]
    assert len(frames) == len(cmds) > 50
    rx = MAVLink(None, srcSystem=1, srcComponent=1)
    env = p.envelope
    prev = None
    for f_bytes, cmd in zip(frames, cmds):
        m = rx.decode(bytearray(f_bytes))  # the CRC is checked here
        fields = (*m.q, m.thrust, m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate)
        assert all(math.isfinite(x) for x in fields), m
        assert 0.0 <= m.thrust <= 1.0
        assert m.target_system == 1 and m.target_component == 1
        if m.type_mask == TYPE_MASK_RATES:
            assert interaction is InteractionMode.IMPEDANCE_FULL
            assert list(m.q) == [0.0, 0.0, 0.0, 0.0]
            assert all(abs(r) <= p.max_rate_rad_s + 1e-5 for r in (m.body_roll_rate, m.body_pitch_rate,
                                                                     m.body_yaw_rate))
            prev = None
            continue
        assert m.type_mask == TYPE_MASK_ATTITUDE
        assert abs(math.sqrt(sum(c * c for c in m.q)) - 1.0) < 1e-6 and m.q[0] >= 0.0
        assert tilt_deg(tuple(m.q)) <= env.tilt_max_deg + FLOAT32_TILT_DEG, (tilt_deg(tuple(m.q)), cmd)
        if kind == "ardupilot-climb":
            assert m.thrust == min(1.0, max(0.0, DAEMON.encoder.thrust_field(cmd))) or math.isclose(
                m.thrust, DAEMON.encoder.thrust_field(cmd), rel_tol=1e-6)
        if prev is not None:
            dt = cmd.t_s - prev[1]
            if cmd.engaged and not prev[2]:  # the first flown setpoint after an unflown one: one period's change
                dt = max(dt, 1.0 / p.rate_hz)  # (Envelope.not_flown)
            a, b = body_z(prev[0]), body_z(tuple(m.q))
            ang = math.degrees(math.acos(max(-1.0, min(1.0, sum(x * y for x, y in zip(a, b))))))
            assert ang <= env.tilt_rate_max_deg_s * dt + 2 * FLOAT32_TILT_DEG, (ang, dt)
        prev = (tuple(m.q), cmd.t_s, cmd.engaged)


def body_z(q: tuple[float, ...]) -> tuple[float, float, float]:
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def test_the_property_covered_at_least_100_reflexes() -> None:
    """Runs after the property (file order): the examples flew at least 100 reflexes in all."""
    if REFLEXES["n"] == 0:
        test_every_setpoint_sent_is_finite_and_inside_the_envelope()
    print(f"\n[setpoint_props] reflexes {REFLEXES['n']}, setpoints sent {len(LINK.setpoint_frames)}")
    assert REFLEXES["n"] >= 100, REFLEXES
