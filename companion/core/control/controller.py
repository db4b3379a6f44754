"""The companion's flight controller: reference tracking, interaction modes and
collision reflexes (paper Sections IV and V-d), behind the safety envelope.

States (``ControlState``) and why they change (``Reason``):

    MONITOR ──collision──► REFLEX ──settled──► STABILISED ──► HOLD | MONITOR (resume)
    NORMAL  ──collision──► REFLEX ...                             (NORMAL when flying offboard)
    any     ──interaction on/off──► INTERACTION / back

- MONITOR: the autopilot flies; the companion streams a benign "hold here" setpoint so that
  OFFBOARD can be entered at once (PX4 wants a stream for 1 s before the switch).
- NORMAL: the companion flies the reference (``--offboard``, the paper's set-up).
- REFLEX: none | stop | bounce | admittance (20) | impedance (21) after a collision; a second
  collision during a reflex restarts it from the new contact (counted).
- STABILISED: the reflex has brought the vehicle to rest (speed below ``settle_speed_m_s`` for
  ``settle_time_s``), then HOLD (hold the position) or back to MONITOR/NORMAL (``after_reflex``).
- INTERACTION: admittance (14)/(15) or impedance (22) around the reference, for pushing and guiding
  the vehicle by hand; a collision still triggers the reflex.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from enum import Enum

from companion.core.control.envelope import AttitudeThrustSetpoint, Envelope, EnvelopeParams
from companion.core.control.laws import Reference, VirtualSystem, impedance_force, position_control, wrap_pi
from companion.core.frames import Quat, Vec3, mat_vec_f, rot_f
from companion.core.vehicle import VehicleParams

log = logging.getLogger(__name__)

REFERENCE_SPEED_M_S = 0.5  # a commanded interaction reference is approached at this speed, not stepped to
REFERENCE_YAW_RATE_RAD_S = 0.5


class ReferenceRefused(ValueError):
    """An interaction reference that is not flown; the message says why."""


class ReactionKind(Enum):
    NONE = "none"
    STOP = "stop"
    BOUNCE = "bounce"
    ADMITTANCE = "admittance"
    IMPEDANCE = "impedance"


class InteractionMode(Enum):
    OFF = "off"
    ADMITTANCE = "admittance"
    IMPEDANCE = "impedance"
    # (17) where a quadrotor can realise it: (22) for the position, thrust along body z, and a rotational
    # impedance around the attitude the position loop asks for, sent as body rates
    IMPEDANCE_FULL = "impedance-full"


class AfterReflex(Enum):
    HOLD = "hold"
    RESUME = "resume"


class ControlState(Enum):
    MONITOR = "monitor"
    NORMAL = "normal"
    REFLEX = "reflex"
    STABILISED = "stabilised"
    HOLD = "hold"
    INTERACTION = "interaction"


class Reason(Enum):
    START = "start"
    COLLISION = "collision"
    SECOND_COLLISION = "second_collision"
    SETTLED = "settled"
    REFLEX_TIMEOUT = "reflex_timeout"
    RESUMED = "resumed"
    INTERACTION_ON = "interaction_on"
    INTERACTION_OFF = "interaction_off"


@dataclass(frozen=True, slots=True)
class ControllerParams:
    rate_hz: float = 100.0  # the paper ran its position loop at 60 Hz
    kp_1_s2: Vec3 = (2.25, 2.25, 5.06)  # Table II, per unit mass (m/s^2 per m)
    kd_1_s: Vec3 = (3.0, 3.0, 4.5)  # m/s^2 per m/s
    reaction: ReactionKind = ReactionKind.IMPEDANCE
    bounce_distance_m: float = 0.5  # delta_c
    # the stop reflex holds where it was, but never with the hull's contact point nearer the struck surface
    # than this (the position estimate at a collision can lie a centimetre or more inside it); 0: the paper's hold
    stop_clearance_m: float = 0.02
    m_v_kg: float = 0.25  # virtual mass of the reflexes and interaction modes
    admittance_damping_n_s_m: float = 3.0  # N s/m, the paper's Fig. 8 admittance reflex
    impedance_damping_n_s_m: float = 0.25  # N s/m, the paper's Fig. 8 impedance reflex
    k_r: float = 1.0  # collision-force amplification
    settle_speed_m_s: float = 0.05
    settle_time_s: float = 0.5
    reflex_timeout_s: float = 8.0
    after_reflex: AfterReflex = AfterReflex.HOLD
    min_reflex_height_m: float = 0.3  # a reflex never drives the reference below this height
    ground_z_ned_m: float = 0.0
    # interaction mode (admittance: virtual system; impedance: (22) around the reference)
    interaction: InteractionMode = InteractionMode.OFF
    interaction_m_v_kg: float = 0.25
    interaction_damping_n_s_m: Vec3 = (2.0, 2.0, 2.0)  # N s/m (admittance D_v; impedance d_v)
    interaction_stiffness_n_m: Vec3 = (0.0, 0.0, 2.0)  # N/m (the paper's Fig. 10 keeps altitude with K_v,z = 2)
    # admittance: cancel the estimated external force in the inner position loop, so the vehicle follows
    # the virtual system instead of lagging it by f/(m K_p) (0.8 m for 1 N at Table II gains)
    admittance_force_compensation: bool = False
    interaction_kp_1_s2: Vec3 = (9.0, 9.0, 5.06)  # inner loop in interaction mode: omega_n 3 rad/s horizontally
    interaction_kd_1_s: Vec3 = (6.0, 6.0, 4.5)
    yaw_inertia_kg_m2: float = 0.01  # kg m^2, virtual yaw inertia of the admittance
    yaw_damping_n_m_s_rad: float = 0.05  # N m s/rad
    # rotational impedance of IMPEDANCE_FULL: I_v w~' + D_w w~ + K_R e_R = m_e (body axes), realised through
    # the autopilot's rate loop m = I (-K_w (w - w_d)) + w x I w, whose gain the companion must know
    # roll and pitch default to the autopilot's own stiff attitude loop (I_v = I, D = I K_w, K = I c for the paper
    # quad): a compliant tilt fights the position loop; yaw, decoupled from translation, is compliant
    rot_inertia_kg_m2: Vec3 = (0.003, 0.003, 0.008)
    rot_damping_n_m_s_rad: Vec3 = (0.096, 0.096, 0.08)  # N m s/rad
    rot_stiffness_n_m_rad: Vec3 = (0.768, 0.768, 0.2)  # N m/rad
    autopilot_rate_gain_1_s: Vec3 = (32.0, 32.0, 32.0)  # K_w of the autopilot's rate loop, 1/s
    max_rate_rad_s: float = 4.0
    envelope: EnvelopeParams = field(default_factory=EnvelopeParams)

    def __post_init__(self) -> None:
        """Every field checked: ``ValueError`` names it (a zero inertia or rate gain would divide by zero)."""
        for name in ("rate_hz", "bounce_distance_m", "m_v_kg", "admittance_damping_n_s_m", "impedance_damping_n_s_m",
                     "k_r", "settle_speed_m_s", "settle_time_s", "reflex_timeout_s", "min_reflex_height_m",
                     "interaction_m_v_kg", "yaw_inertia_kg_m2", "yaw_damping_n_m_s_rad", "max_rate_rad_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise ValueError(f"ControllerParams.{name} must be a finite number > 0, got {v!r}")
        if not 20.0 <= self.rate_hz <= 1000.0:
            raise ValueError("ControllerParams.rate_hz must be within [20, 1000]")
        sc = self.stop_clearance_m
        if not (isinstance(sc, int | float) and math.isfinite(sc) and 0.0 <= sc <= 1.0):
            raise ValueError(f"ControllerParams.stop_clearance_m must be within [0, 1] m, got {sc!r}")
        g = self.ground_z_ned_m
        if not (isinstance(g, int | float) and not isinstance(g, bool) and math.isfinite(g)):
            raise ValueError(f"ControllerParams.ground_z_ned_m must be a finite number, got {g!r}")
        for name, strict in (("kp_1_s2", False), ("kd_1_s", False), ("interaction_damping_n_s_m", False),
                             ("interaction_stiffness_n_m", False), ("interaction_kp_1_s2", False),
                             ("interaction_kd_1_s", False), ("rot_inertia_kg_m2", True),
                             ("rot_damping_n_m_s_rad", False), ("rot_stiffness_n_m_rad", False),
                             ("autopilot_rate_gain_1_s", True)):
            v = getattr(self, name)
            if not (isinstance(v, tuple | list) and len(v) == 3
                    and all(isinstance(x, int | float) and math.isfinite(x) and (x > 0 if strict else x >= 0)
                            for x in v)):
                raise ValueError(f"ControllerParams.{name} must be three finite numbers {'> 0' if strict else '>= 0'},"
                                 f" got {v!r}")
        for name, kind in (("reaction", ReactionKind), ("after_reflex", AfterReflex), ("interaction", InteractionMode),
                           ("envelope", EnvelopeParams)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"ControllerParams.{name} must be a {kind.__name__}, got {getattr(self, name)!r}")
        if not isinstance(self.admittance_force_compensation, bool):
            raise ValueError("ControllerParams.admittance_force_compensation must be a bool")


@dataclass(frozen=True, slots=True)
class VehicleState:
    t_s: float
    pos_ned: Vec3
    vel_ned: Vec3
    q_ned_b: Quat
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class Collision:
    """What a reflex needs from the supervisor's detection."""

    t_s: float
    normal_ned: Vec3  # out of the surface
    plane_point_ned: Vec3 | None = None
    # the estimated external force's impulse (N s, NED) from the collision's onset to the reflex's first tick
    # (the detection needs the sample after the pulse): the impedance reflex's target dynamics, had they
    # started at the onset, would have integrated it; companion.core.driver.Driver fills it in
    impulse_ned: Vec3 = (0.0, 0.0, 0.0)
    contact_point_b: Vec3 | None = None  # the isolated contact point on the hull (body axes, from the CoM)


@dataclass(frozen=True, slots=True)
class Transition:
    t_s: float
    old: ControlState
    new: ControlState
    reason: Reason


@dataclass(frozen=True, slots=True)
class ControlOutput:
    setpoint: AttitudeThrustSetpoint
    state: ControlState
    engaged: bool  # the companion must be in control (OFFBOARD / GUIDED)
    transitions: tuple[Transition, ...]
    reference: Reference
    rates_b: Vec3 | None = None  # IMPEDANCE_FULL: send body rates + thrust instead of the attitude


class InteractionController:
    def __init__(self, vehicle: VehicleParams, params: ControllerParams | None = None, *, offboard: bool = False
                 ) -> None:
        self.vehicle = vehicle
        self.p = params or ControllerParams()
        self.envelope = Envelope(vehicle, self.p.envelope)
        self.offboard = offboard
        base = ControlState.NORMAL if offboard else ControlState.MONITOR
        if self.p.interaction is not InteractionMode.OFF:
            base = ControlState.INTERACTION
        self.state = base
        self._base_state = base
        self.reflexes = 0
        self.second_collisions = 0
        self._ref = Reference((0.0, 0.0, 0.0))
        self._reflex_t0 = -1.0
        self._imp_v0: tuple[float, float] = (0.0, 0.0)  # impedance reflex: the onset impulse's target velocity
        self._still_since = -1.0
        self._hold_ref: Reference | None = None
        self._ref_target: Reference | None = None  # a commanded interaction reference, approached by _glide
        self._ref_speed_m_s = REFERENCE_SPEED_M_S
        p = self.p
        self._vs = VirtualSystem((p.m_v_kg,) * 3 + (p.yaw_inertia_kg_m2,),
                                 (p.admittance_damping_n_s_m,) * 3 + (p.yaw_damping_n_m_s_rad,), (0.0, 0.0, 0.0, 0.0))
        im = p.interaction_m_v_kg
        self._ivs = VirtualSystem((im, im, im, p.yaw_inertia_kg_m2),
                                  (*p.interaction_damping_n_s_m, p.yaw_damping_n_m_s_rad),
                                  (*p.interaction_stiffness_n_m, 0.0))
        self._ivs_started = False
        self._pending: list[Transition] = []
        self._speed_t = -1.0
        self._speed_f = 0.0

    # ------------------------------------------------------------- transitions
    def _go(self, t_s: float, new: ControlState, reason: Reason) -> None:
        if new is not self.state:
            log.info("t=%.3f control %s -> %s (%s)", t_s, self.state.value, new.value, reason.value)
            self._pending.append(Transition(t_s, self.state, new, reason))
            self.state = new

    def collide(self, c: Collision, s: VehicleState) -> None:
        """A collision was detected: start (or restart) the reflex."""
        if self.p.reaction is ReactionKind.NONE:
            return
        self._ref_target = None  # a reflex ends any commanded interaction reference
        if self.state is ControlState.MONITOR:  # the hold-here stream was not flown (Envelope.not_flown)
            self.envelope.not_flown(1.0 / self.p.rate_hz)
        second = self.state is ControlState.REFLEX
        if second:
            self.second_collisions += 1
        self.reflexes += 1
        self._reflex_t0 = s.t_s
        self._still_since = -1.0
        self._speed_t = -1.0
        self._speed_f = math.sqrt(sum(v * v for v in s.vel_ned))
        r = s.pos_ned
        kind = self.p.reaction
        if kind is ReactionKind.STOP:
            self._ref = Reference(self._clear_of_surface(r, c, s), yaw_rad=s.yaw_rad)
        elif kind is ReactionKind.BOUNCE:
            n = c.normal_ned
            d = self.p.bounce_distance_m
            self._ref = Reference(self._floor((r[0] + d * n[0], r[1] + d * n[1], r[2] + d * n[2])), yaw_rad=s.yaw_rad)
        elif kind is ReactionKind.ADMITTANCE:
            self._vs.reset([r[0], r[1], r[2], s.yaw_rad])
            self._ref = Reference(r, yaw_rad=s.yaw_rad)
        else:  # IMPEDANCE: damping around the collision point; altitude kept by a z stiffness
            self._ref = Reference(r, yaw_rad=s.yaw_rad)
            # the velocity m_v e'' + D_v e' = K_r f_e gives the impulse between the onset and now: the reference
            # velocity of the target dynamics, decaying with D_v / m_v (_reflex_force)
            g = self.p.k_r / self.p.m_v_kg
            self._imp_v0 = (g * c.impulse_ned[0], g * c.impulse_ned[1])
        self._go(s.t_s, ControlState.REFLEX, Reason.SECOND_COLLISION if second else Reason.COLLISION)

    def _clear_of_surface(self, r: Vec3, c: Collision, s: VehicleState) -> Vec3:
        """``r`` moved out along the surface normal until the hull's contact point (at the attitude of ``s``)
        lies ``stop_clearance_m`` outside the struck plane; ``r`` itself when it already does, or when the
        collision was not located."""
        if c.plane_point_ned is None or c.contact_point_b is None or self.p.stop_clearance_m <= 0.0:
            return r
        n, pp = c.normal_ned, c.plane_point_ned
        lever = mat_vec_f(rot_f(s.q_ned_b), c.contact_point_b)
        gap = sum(n[i] * (r[i] + lever[i] - pp[i]) for i in range(3))
        push = self.p.stop_clearance_m - gap
        if not (push > 0.0 and math.isfinite(push)):
            return r
        return self._floor((r[0] + push * n[0], r[1] + push * n[1], r[2] + push * n[2]))

    def _floor(self, p: Vec3) -> Vec3:
        zmax = self.p.ground_z_ned_m - self.p.min_reflex_height_m
        return (p[0], p[1], min(p[2], zmax))

    def set_interaction(self, mode: InteractionMode, s: VehicleState) -> None:
        self._ref_target = None
        if mode is InteractionMode.OFF:
            if self.state is ControlState.INTERACTION:
                self._go(s.t_s, ControlState.HOLD, Reason.INTERACTION_OFF)
                self._hold_ref = Reference(s.pos_ned, yaw_rad=s.yaw_rad)
            self.p = _replace(self.p, interaction=mode)
            return
        self.p = _replace(self.p, interaction=mode)
        self._ivs_started = False
        self._hold_ref = None  # interact around where the vehicle is now, not an old hold point
        self._go(s.t_s, ControlState.INTERACTION, Reason.INTERACTION_ON)

    @property
    def reflex_reference(self) -> Reference | None:
        """The running reflex's reference (None outside a reflex)."""
        return self._ref if self.state is ControlState.REFLEX else None

    @property
    def interaction_reference(self) -> Reference | None:
        """Where the interaction is anchored now (None before its first step or outside interaction)."""
        return self._hold_ref if self.state is ControlState.INTERACTION else None

    @property
    def interaction_target(self) -> Reference | None:
        """A commanded interaction reference not reached yet (the anchor glides towards it)."""
        return self._ref_target

    def set_interaction_reference(self, pos_ned: Vec3, yaw_rad: float | None, s: VehicleState, *,
                                  max_step_m: float, speed_m_s: float = REFERENCE_SPEED_M_S) -> Reference:
        """Move the reference the interaction flies around (admittance's rest point, impedance's home) to
        ``pos_ned`` (and ``yaw_rad``; None keeps the current yaw). The anchor then glides there at
        ``speed_m_s`` (yaw at ``REFERENCE_YAW_RATE_RAD_S``) rather than stepping. In admittance, axes
        without stiffness rest where the virtual system is, so that is where the glide starts: the
        vehicle comes to rest at ``pos_ned``.

        Refused (:class:`ReferenceRefused`, the reason) outside interaction mode, for a non-finite value,
        farther than ``max_step_m`` from the vehicle's position ``s``, or lower than ``min_reflex_height_m``
        above the ground. Returns the target."""
        p = self.p
        if self.state is not ControlState.INTERACTION or p.interaction is InteractionMode.OFF:
            raise ReferenceRefused(f"not in interaction mode (control state {self.state.value}, interaction "
                                   f"{p.interaction.value})")
        if len(pos_ned) != 3 or not all(isinstance(x, int | float) and math.isfinite(x) for x in pos_ned):
            raise ReferenceRefused(f"pos_ned must be three finite numbers (m, NED), got {pos_ned!r}")
        if yaw_rad is not None and not math.isfinite(yaw_rad):
            raise ReferenceRefused(f"yaw_rad must be finite, got {yaw_rad!r}")
        if not (math.isfinite(speed_m_s) and speed_m_s > 0.0):
            raise ReferenceRefused(f"speed_m_s must be finite and > 0, got {speed_m_s!r}")
        target = (float(pos_ned[0]), float(pos_ned[1]), float(pos_ned[2]))
        step = math.dist(target, s.pos_ned)
        if not step <= max_step_m:
            raise ReferenceRefused(f"{step:.2f} m from the vehicle's position, more than the limit of {max_step_m:g} m")
        zmax = p.ground_z_ned_m - p.min_reflex_height_m
        if target[2] > zmax:
            raise ReferenceRefused(f"z = {target[2]:.2f} m is lower than {p.min_reflex_height_m:g} m above the ground "
                                   f"(z <= {zmax:.2f} m NED)")
        anchor = self._interaction_anchor(s)
        self._hold_ref = anchor
        yaw = wrap_pi(yaw_rad) if yaw_rad is not None else anchor.yaw_rad
        self._ref_target = Reference(target, yaw_rad=yaw)
        self._ref_speed_m_s = speed_m_s
        log.info("t=%.3f interaction reference -> %s yaw %.2f (from %s)", s.t_s, target, yaw, anchor.pos_ned)
        return self._ref_target

    def _interaction_anchor(self, s: VehicleState) -> Reference:
        """Where the interaction rests now: admittance's virtual system on its axes without stiffness (the
        spring's anchor on the others), impedance's home."""
        home = self._hold_ref or Reference(s.pos_ned, yaw_rad=s.yaw_rad)
        if self.p.interaction is not InteractionMode.ADMITTANCE or not self._ivs_started:
            return home
        vs = self._ivs
        x = [vs.x[i] if vs.k_v[i] == 0.0 else vs.x_star[i] for i in range(4)]
        return Reference((x[0], x[1], x[2]), yaw_rad=wrap_pi(x[3]))

    def _glide(self, dt: float) -> tuple[float, float, float, float]:
        """Move the anchor (and admittance's virtual system with it) towards the commanded reference; the
        anchor's velocity (m/s NED, yaw rad/s)."""
        tgt, h = self._ref_target, self._hold_ref
        if tgt is None or h is None or not dt > 0.0:
            return (0.0, 0.0, 0.0, 0.0)
        d = [tgt.pos_ned[i] - h.pos_ned[i] for i in range(3)]
        dist = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        move = min(dist, self._ref_speed_m_s * dt)
        k = move / dist if dist > 0.0 else 0.0
        dp = [k * x for x in d]
        dyaw_all = wrap_pi(tgt.yaw_rad - h.yaw_rad)
        lim = REFERENCE_YAW_RATE_RAD_S * dt
        dyaw = max(-lim, min(lim, dyaw_all))
        done = move >= dist and abs(dyaw_all) <= lim
        pos = tgt.pos_ned if done else (h.pos_ned[0] + dp[0], h.pos_ned[1] + dp[1], h.pos_ned[2] + dp[2])
        self._hold_ref = Reference(pos, yaw_rad=tgt.yaw_rad if done else wrap_pi(h.yaw_rad + dyaw))
        if self.p.interaction is InteractionMode.ADMITTANCE and self._ivs_started:
            vs = self._ivs
            for i, delta in enumerate((*dp, dyaw)):
                vs.x[i] += delta
                vs.x_star[i] += delta
        if done:
            self._ref_target = None
        return (dp[0] / dt, dp[1] / dt, dp[2] / dt, dyaw / dt)

    # ------------------------------------------------------------------ step
    def step(self, s: VehicleState, f_hat_ned: Vec3, m_hat_ned_z: float, ref: Reference | None, dt_s: float,
             m_hat_b: Vec3 = (0.0, 0.0, 0.0), rates_b: Vec3 = (0.0, 0.0, 0.0)) -> ControlOutput:
        """One control step. ``ref`` is the mission reference (NORMAL / INTERACTION), if any; ``m_hat_b`` and
        ``rates_b`` (the estimated torque and the gyro, body axes) are used by IMPEDANCE_FULL only."""
        m_b_hat = m_hat_b if all(math.isfinite(x) and abs(x) < 1e3 for x in m_hat_b) else (0.0, 0.0, 0.0)
        self._rates_b = rates_b if all(math.isfinite(x) and abs(x) < 1e3 for x in rates_b) else (0.0, 0.0, 0.0)
        m = self.vehicle.mass_kg
        p = self.p
        state = self.state
        f_hat = f_hat_ned if all(math.isfinite(x) for x in f_hat_ned) else (0.0, 0.0, 0.0)
        mz = m_hat_ned_z if math.isfinite(m_hat_ned_z) else 0.0
        if state is ControlState.REFLEX:
            f_i = self._reflex_force(s, f_hat, dt_s)
            self._check_settled(s)
        elif state in (ControlState.HOLD, ControlState.STABILISED):
            hr = self._hold_ref or Reference(s.pos_ned, yaw_rad=s.yaw_rad)
            self._hold_ref = hr
            self._ref = hr
            f_i = position_control(m, p.kp_1_s2, p.kd_1_s, hr, s.pos_ned, s.vel_ned)
            if state is ControlState.STABILISED:
                if p.after_reflex is AfterReflex.HOLD:
                    self._go(s.t_s, ControlState.HOLD, Reason.SETTLED)
                else:
                    self._hold_ref = None
                    self._ivs_started = False
                    self._go(s.t_s, self._base_state, Reason.RESUMED)
        elif state is ControlState.INTERACTION:
            f_i = self._interaction_force(s, f_hat, mz, ref, dt_s)
        elif state is ControlState.NORMAL:
            r = ref or Reference(s.pos_ned, yaw_rad=s.yaw_rad)
            self._ref = r
            f_i = position_control(m, p.kp_1_s2, p.kd_1_s, r, s.pos_ned, s.vel_ned)
        else:  # MONITOR: hold-here setpoint (tracks the vehicle; harmless until OFFBOARD is entered)
            self._ref = Reference(s.pos_ned, s.vel_ned, yaw_rad=s.yaw_rad)
            f_i = position_control(m, p.kp_1_s2, p.kd_1_s, self._ref, s.pos_ned, s.vel_ned)
        sp = self.envelope.apply(s.t_s, f_i, self._ref.yaw_rad, s.q_ned_b)
        engaged = self.state not in (ControlState.MONITOR,)
        transitions, self._pending = tuple(self._pending), []
        rates = None
        if self.state is ControlState.INTERACTION and p.interaction is InteractionMode.IMPEDANCE_FULL:
            rates = self._rotational_impedance(s, sp.q_ned_b, m_b_hat)
        return ControlOutput(sp, self.state, engaged, transitions, self._ref, rates)

    def _rotational_impedance(self, s: VehicleState, q_d: Quat, m_hat_b: Vec3) -> Vec3:
        """(17), rotational part: m_b = (I I_v^-1 - 1) m_hat - I I_v^-1 (D w + K_R e_R) + w x I w, around the
        envelope-limited attitude ``q_d``; returned as the body-rate setpoint the autopilot's rate loop turns
        into that torque: w_d = w + I^-1 (m_b - w x I w) / K_w (with w the latest gyro rate)."""
        from companion.core.frames import quat_to_rot

        p = self.p
        R = quat_to_rot(s.q_ned_b)
        Rd = quat_to_rot(q_d)
        E = Rd.T @ R - R.T @ Rd
        e = (0.5 * E[2, 1], 0.5 * E[0, 2], 0.5 * E[1, 0])
        w = self._rates_b
        I = self.vehicle.inertia_kg_m2
        out = []
        for i in range(3):
            Iv = p.rot_inertia_kg_m2[i]
            Ii = float(I[i, i])
            # angular acceleration the target dynamics ask for (diagonal inertia)
            alpha = ((m_hat_b[i] - p.rot_damping_n_m_s_rad[i] * w[i] - p.rot_stiffness_n_m_rad[i] * e[i]) / Iv
                     - m_hat_b[i] / Ii)
            wd = w[i] + alpha / p.autopilot_rate_gain_1_s[i]
            out.append(max(-p.max_rate_rad_s, min(p.max_rate_rad_s, wd)) if math.isfinite(wd) else 0.0)
        return (out[0], out[1], out[2])

    def _reflex_force(self, s: VehicleState, f_hat: Vec3, dt: float) -> Vec3:
        m = self.vehicle.mass_kg
        p = self.p
        kind = p.reaction
        if kind is ReactionKind.ADMITTANCE:
            # (20): M_v x'' + D_v x' = K_r tau_hat; z keeps a spring to the collision height
            tau = (p.k_r * f_hat[0], p.k_r * f_hat[1], 0.0, 0.0)
            self._vs.step(tau, dt)
            x, v, a = self._vs.x, self._vs.v, self._vs.a
            self._ref = Reference(self._floor((x[0], x[1], self._ref.pos_ned[2])), (v[0], v[1], 0.0), (a[0], a[1], 0.0),
                                  self._ref.yaw_rad)
            return position_control(m, p.kp_1_s2, p.kd_1_s, self._ref, s.pos_ned, s.vel_ned)
        if kind is ReactionKind.IMPEDANCE:
            # (21): impedance damping (K_v = 0) on x, y driven by K_r f_hat; z regulated as (5) does
            mv = p.m_v_kg
            d = (p.impedance_damping_n_s_m, p.impedance_damping_n_s_m, mv * p.kd_1_s[2])
            k = (0.0, 0.0, mv * p.kp_1_s2[2])
            zref = self._floor(self._ref.pos_ned)
            # the onset impulse I (x, y) as a damping reference v_d = (K_r I / m_v) e^{-(D_v/m_v)(t - t0)}, without
            # its acceleration: m_v e'' + D_v (e' - v_d) = K_r f_e then moves by K_r I / D_v more, as the target
            # dynamics started at the onset would have (with a_d = v_d' the law would not change at all: v_d
            # is their free motion)
            decay = math.exp(-p.impedance_damping_n_s_m / mv * (s.t_s - self._reflex_t0))
            ref = Reference(zref, (self._imp_v0[0] * decay, self._imp_v0[1] * decay, 0.0), yaw_rad=self._ref.yaw_rad)
            self._ref = ref
            f = impedance_force(m, mv, d, k, ref, s.pos_ned, s.vel_ned, (f_hat[0], f_hat[1], 0.0), p.k_r)
            fd = self._drag_ned(s)
            return (f[0] - fd[0], f[1] - fd[1], f[2] - fd[2])
        return position_control(m, p.kp_1_s2, p.kd_1_s, self._ref, s.pos_ned, s.vel_ned)

    def _check_settled(self, s: VehicleState) -> None:
        p = self.p
        # speed low-passed at ~2 Hz: the autopilot's velocity estimate is noisy
        raw = math.sqrt(sum(v * v for v in s.vel_ned))
        dt = s.t_s - self._speed_t if self._speed_t >= 0.0 else 0.0
        self._speed_t = s.t_s
        a = -math.expm1(-12.0 * dt) if dt > 0.0 else 1.0
        self._speed_f += a * (raw - self._speed_f)
        speed = self._speed_f
        ref_speed = math.sqrt(sum(v * v for v in self._ref.vel_ned))
        if speed < p.settle_speed_m_s and ref_speed < p.settle_speed_m_s:
            if self._still_since < 0.0:
                self._still_since = s.t_s
            if s.t_s - self._still_since >= p.settle_time_s:
                # stop / bounce keep their target; the interaction reflexes hold where they came to rest
                keep = p.reaction in (ReactionKind.STOP, ReactionKind.BOUNCE)
                self._hold_ref = self._ref if keep else Reference(s.pos_ned, yaw_rad=s.yaw_rad)
                self._go(s.t_s, ControlState.STABILISED, Reason.SETTLED)
        else:
            self._still_since = -1.0
        if s.t_s - self._reflex_t0 > p.reflex_timeout_s and self.state is ControlState.REFLEX:
            self._hold_ref = Reference(s.pos_ned, yaw_rad=s.yaw_rad)
            self._go(s.t_s, ControlState.STABILISED, Reason.REFLEX_TIMEOUT)

    def _interaction_force(self, s: VehicleState, f_hat: Vec3, mz: float, ref: Reference | None, dt: float) -> Vec3:
        m = self.vehicle.mass_kg
        p = self.p
        home = ref or self._hold_ref or Reference(s.pos_ned, yaw_rad=s.yaw_rad)
        if self._hold_ref is None:
            self._hold_ref = home
        if p.interaction is InteractionMode.ADMITTANCE:
            if not self._ivs_started:
                self._ivs.reset([s.pos_ned[0], s.pos_ned[1], s.pos_ned[2], s.yaw_rad],
                                x_star=[home.pos_ned[0], home.pos_ned[1], home.pos_ned[2], home.yaw_rad])
                self._ivs_started = True
            gv = self._glide(dt) if ref is None else (0.0, 0.0, 0.0, 0.0)  # a commanded reference: the system moves
            # (14): the virtual system driven by the estimated force and yaw torque
            self._ivs.step((f_hat[0], f_hat[1], f_hat[2], mz), dt)
            x, v, a = self._ivs.x, self._ivs.v, self._ivs.a
            self._ref = Reference((x[0], x[1], x[2]), (v[0] + gv[0], v[1] + gv[1], v[2] + gv[2]),
                                  (a[0], a[1], a[2]), wrap_pi(x[3]))
            f = position_control(m, p.interaction_kp_1_s2, p.interaction_kd_1_s, self._ref, s.pos_ned, s.vel_ned)
            if p.admittance_force_compensation:
                f = (f[0] - f_hat[0], f[1] - f_hat[1], f[2] - f_hat[2])
            return f
        # impedance (22) around the home reference (IMPEDANCE and IMPEDANCE_FULL), plus the vehicle file's drag
        # model as feed-forward so
        # the closed loop is m_v e'' + D_v e' + K_v e = f_e rather than having the airframe's drag added
        if ref is None and self._ref_target is not None:
            gv = self._glide(dt)
            assert self._hold_ref is not None
            home = Reference(self._hold_ref.pos_ned, (gv[0], gv[1], gv[2]), yaw_rad=self._hold_ref.yaw_rad)
        self._ref = home
        f = impedance_force(m, p.interaction_m_v_kg, p.interaction_damping_n_s_m, p.interaction_stiffness_n_m, home,
                            s.pos_ned, s.vel_ned, f_hat, 1.0)
        fd = self._drag_ned(s)
        return (f[0] - fd[0], f[1] - fd[1], f[2] - fd[2])

    def _drag_ned(self, s: VehicleState) -> Vec3:
        """The modelled drag force f = -R diag(d) R^T v (NED)."""
        from companion.core.frames import mat_t_vec_f, mat_vec_f, rot_f

        R = rot_f(s.q_ned_b)
        vb = mat_t_vec_f(R, s.vel_ned)
        d = self.vehicle.drag_lin_b
        return mat_vec_f(R, (-float(d[0]) * vb[0], -float(d[1]) * vb[1], -float(d[2]) * vb[2]))


def _replace(p: ControllerParams, **kw: object) -> ControllerParams:
    from dataclasses import replace

    return replace(p, **kw)  # type: ignore[arg-type]
