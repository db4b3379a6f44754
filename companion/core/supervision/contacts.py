"""Sustained contacts: a slow push, a lean on a wall, a hand holding the vehicle — apart from the wind.

Input per airborne sample: the contact residual ``r = f_slow - f_aero`` (the slow force of
:class:`~companion.core.supervision.filters.WrenchFilters` minus the aerodynamic force of
:class:`~companion.core.supervision.aero.AeroEstimator`), the slow torque less its tracked bias ``r_m``, and
the spreads of both measured on quiet samples (per axis, ``sigma_i``).

A force stands out when its *normalised size* ``|x|_sigma = sqrt(sum_i (x_i / s_i)^2)`` exceeds
``sigma_ratio``, with ``s_i = max(sigma_i, f_contact_n / sigma_ratio)``: in still air (small spread) that is
``|x| > f_contact_n``; in gusty air the bar rises with the wind's own wander, per axis.

Where the force acts tells touch from wind as well. The wind acts about the airframe's centre of pressure,
which on a symmetric multirotor lies on its body z axis (the rotor hubs' plane, above or below the centre of
mass), so its torque is in roll and pitch, never in yaw; a touch on the hull's rim twists the vehicle about
z unless it points at the centre of mass. So the *yaw* torque residual is sized against its own measured
spread, ``|r_m,z| / s_m`` with ``s_m = max(sigma_m,z, f_contact_n * lever_m / sigma_ratio)`` (a push of
``f_contact_n`` tangential to the rim ``lever_m`` from the centre is at the bar), and a deviation stands out
when its force or its yaw torque does. A push whose force alone is lost in strong gusts (their force wanders
by more than the push on a draggy airframe) is found by its twist; a push along the line through the
centre of mass has none and is found by its force as before. (Roll and pitch torque carry the wind's, and
drift with it while the estimates are held under a contact: they are not used for the decision.)

Open contacts form a stack, each with its own force and torque *level*. The deviation
``d = r - sum(levels)`` (force and torque) is what is new:

- a deviation that stands out, held for ``contact_on_s``, is a step: if it undoes an open contact (what
  would be left of it is below ``off_ratio`` of the bar) that contact ends; if it lowers what the contacts
  push with, or it stands out by its twist alone while a contact is open (a vehicle that yaws under a push
  turns the push's lever arm: its twist changes, the push does not), it changes the newest contact's level;
  otherwise a contact starts (``contact`` event, dated when the deviation first crossed the bar) with the
  step as its force and torque and its contact point from (19) — a contact on top of a sustained one is its
  own event;
- a new contact's level takes the whole deviation while its low-passed force settles
  (``settle_s``: it is confirmed before the slow filter has risen fully, and what it rises by is the same
  contact); afterwards it follows the deviation with the time constant ``level_tau_s`` (a push is not
  constant, and the wind estimate is held under it), once the deviation is below half the bar;
- the newest contact ends when its own level has been below ``off_ratio`` of the bar for ``contact_off_s``;
  one that stood out by its twist (:attr:`OpenContact.by_torque`) ends when the yaw torque the older
  contacts do not explain has been below that bar, and the force they do not explain below the bar itself,
  for ``contact_off_s`` (its force is the part most exposed to the wind's drift while the wind estimate is
  held; a vehicle yawing under a push turns its lever arm, so its twist may vanish while it still pushes);
- every open contact ends (``contact_end`` events) when the whole residual, force and yaw torque, has been
  below ``off_ratio`` of the bar for ``contact_off_s``.

:meth:`ContactTracker.step` returns whether no contact is open after the sample: only such samples teach
the wind estimate, so a contact is not learnt as wind.
"""

from __future__ import annotations

import math

from companion.core.frames import Quat, Vec3, mat_t_vec_f, mat_vec_f, rot_f
from companion.core.supervision.events import ContactEvent, Event, EventType, SupervisorSettings
from companion.core.supervision.isolation import isolate
from companion.core.vehicle import ConvexHullModel

CONTACT_OFF_RATIO = 0.5  # of the bar: the hysteresis of the end of a contact
CANDIDATE_RATIO = 0.5  # of the bar: a deviation this large is not followed by the newest contact's level
# time constants of the slow (contact) filter a confirmed contact's level takes to settle: a step is confirmed
# before its low-passed force has risen fully (by its twist, or a large force, soon after it crosses the bar),
# and what it rises by meanwhile is the same contact, not a new one on top
SETTLE_TIME_CONSTANTS = 3.0
_Z3: Vec3 = (0.0, 0.0, 0.0)


class OpenContact:
    """One contact in progress: its id, start and force / torque level (NED force, body torque)."""

    __slots__ = ("by_torque", "contact_id", "force_ned", "settle_until_s", "t_start_s", "torque_b")

    def __init__(self, contact_id: int, t_start_s: float, force_ned: Vec3, torque_b: Vec3,
                 settle_until_s: float = -math.inf, by_torque: bool = False) -> None:
        self.contact_id = contact_id
        self.t_start_s = t_start_s
        self.force_ned = force_ned
        self.torque_b = torque_b
        self.settle_until_s = settle_until_s  # until then its level takes the whole deviation
        self.by_torque = by_torque  # it stood out by its yaw torque more than by its force


class ContactTracker:
    __slots__ = ("_dev_since", "_low_since", "_next_id", "_off_since", "_scale", "_scale_m", "contact_off_s",
                 "contact_on_s", "f_contact_n", "hull", "level_tau_s", "lever_m", "open", "settings", "settle_s",
                 "sigma_ratio")

    def __init__(self, hull: ConvexHullModel, settings: SupervisorSettings, *, f_contact_n: float,
                 contact_on_s: float, contact_off_s: float, sigma_ratio: float, level_tau_s: float,
                 lever_m: float, settle_s: float = 0.0) -> None:
        if not (math.isfinite(lever_m) and lever_m > 0.0):
            raise ValueError(f"ContactTracker: lever_m must be a finite number > 0, got {lever_m!r}")
        if not (math.isfinite(settle_s) and settle_s >= 0.0):
            raise ValueError(f"ContactTracker: settle_s must be a finite number >= 0, got {settle_s!r}")
        self.lever_m = lever_m
        self.settle_s = settle_s
        self.hull = hull
        self.settings = settings
        self.f_contact_n = f_contact_n
        self.contact_on_s = contact_on_s
        self.contact_off_s = contact_off_s
        self.sigma_ratio = sigma_ratio
        self.level_tau_s = level_tau_s
        self._next_id = 1
        self.reset()

    def reset(self) -> None:
        self.open: list[OpenContact] = []
        self._dev_since = -1.0  # the deviation has exceeded the bar since (< 0: it has not)
        self._off_since = -1.0  # the whole residual has been below the end bar since
        self._low_since = -1.0  # the newest contact's own level has been below the end bar since
        self._scale: Vec3 = (1.0, 1.0, 1.0)  # s_i of the last sample
        self._scale_m = 1.0  # s_m (yaw torque) of the last sample

    @property
    def in_contact(self) -> bool:
        return bool(self.open)

    @property
    def pending(self) -> bool:
        """A deviation above the bar is being timed (a contact, or its end, may be confirmed shortly)."""
        return self._dev_since >= 0.0

    @property
    def force_ned(self) -> Vec3:
        """The open contacts' forces together (N, NED; zero without a contact)."""
        x = y = z = 0.0
        for c in self.open:
            x += c.force_ned[0]
            y += c.force_ned[1]
            z += c.force_ned[2]
        return (x, y, z)

    @property
    def scale_ned(self) -> Vec3:
        """The per-axis scale ``s_i`` of the bar at the last sample (N)."""
        return self._scale

    @property
    def scale_m(self) -> float:
        """The scale ``s_m`` of the yaw-torque bar at the last sample (N m)."""
        return self._scale_m

    def size(self, x: Vec3, m_z: float = 0.0) -> float:
        """``|x|_sigma`` in units of the per-axis bar scale of the last sample, or ``|m_z| / s_m`` (a yaw
        torque, N m) when that is larger."""
        s = self._scale
        n = math.sqrt((x[0] / s[0]) ** 2 + (x[1] / s[1]) ** 2 + (x[2] / s[2]) ** 2)
        nm = abs(m_z) / self._scale_m
        return nm if nm > n else n

    def step(self, t_s: float, dt_s: float, r_ned: Vec3, r_m_b: Vec3, q_ned_b: Quat, spread_ned: Vec3,
             spread_m_z: float, aero_force_ned: Vec3, out: list[Event]) -> bool:
        """One airborne sample: the force residual ``r_ned`` and the torque residual ``r_m_b`` (body), the
        measured spreads of the force (per NED axis) and of the yaw torque; ``q_ned_b`` rotates the slow
        wrench (the previous sample's attitude). Returns whether no contact is open after it (see the
        module's doc)."""
        k = self.sigma_ratio
        floor = self.f_contact_n / k
        # unrolled (this runs on every airborne sample): max() and size() written out, the same values
        s0, s1, s2 = spread_ned
        if floor > s0:
            s0 = floor
        if floor > s1:
            s1 = floor
        if floor > s2:
            s2 = floor
        self._scale = (s0, s1, s2)
        floor *= self.lever_m
        u = spread_m_z if spread_m_z > floor else floor
        self._scale_m = u
        opened = self.open
        if opened:
            fx = fy = fz = mx = my = mz = 0.0
            for c in opened:
                fx += c.force_ned[0]
                fy += c.force_ned[1]
                fz += c.force_ned[2]
                mx += c.torque_b[0]
                my += c.torque_b[1]
                mz += c.torque_b[2]
            d = (r_ned[0] - fx, r_ned[1] - fy, r_ned[2] - fz)
            dm = (r_m_b[0] - mx, r_m_b[1] - my, r_m_b[2] - mz)
            top = opened[-1]
            if t_s < top.settle_until_s:
                # the newest contact is settling: its level is the residual less the older contacts' levels
                f, m = top.force_ned, top.torque_b
                top.force_ned = (f[0] + d[0], f[1] + d[1], f[2] + d[2])
                top.torque_b = (m[0] + dm[0], m[1] + dm[1], m[2] + dm[2])
                d = dm = _Z3
        else:  # nothing open: the deviation is the residual itself (x - 0.0 is x)
            fx = fy = fz = 0.0
            d = r_ned
            dm = r_m_b
        nf = math.sqrt((d[0] / s0) ** 2 + (d[1] / s1) ** 2 + (d[2] / s2) ** 2)
        nm = abs(dm[2]) / u
        nd = nm if nm > nf else nf
        if nd > k:
            if self._dev_since < 0.0:
                self._dev_since = t_s
            if t_s - self._dev_since >= self.contact_on_s:
                self._step_change(t_s, d, dm, nf > k, nm > nf, (fx, fy, fz), q_ned_b, aero_force_ned, out)
                self._dev_since = -1.0
        else:
            self._dev_since = -1.0
        if not opened:
            return True
        top = opened[-1]
        if top.by_torque:
            if t_s >= top.settle_until_s:
                # its end: the yaw torque the older contacts do not explain below the end bar, and their force
                # no longer standing out (a vehicle yawing under a push turns the push's lever arm: its twist
                # may vanish while it still pushes)
                left = r_m_b[2]
                gx, gy, gz = r_ned
                for c in opened[:-1]:
                    left -= c.torque_b[2]
                    gx -= c.force_ned[0]
                    gy -= c.force_ned[1]
                    gz -= c.force_ned[2]
                self._newest_below(abs(left) / u < CONTACT_OFF_RATIO * k
                                   and math.sqrt((gx / s0) ** 2 + (gy / s1) ** 2 + (gz / s2) ** 2) < k,
                                   t_s, top, q_ned_b, aero_force_ned, out)
            if not opened:
                self._off_since = -1.0
            return not opened
        if self.size(r_ned, r_m_b[2]) < CONTACT_OFF_RATIO * k:
            if self._off_since < 0.0:
                self._off_since = t_s
            if t_s - self._off_since >= self.contact_off_s:
                self.end(t_s, q_ned_b, out, aero_force_ned)
                return True
        else:
            self._off_since = -1.0
        if not nd > CANDIDATE_RATIO * k and t_s >= top.settle_until_s:
            # the newest contact's level follows a slowly changing push
            a = -math.expm1(-dt_s / self.level_tau_s)
            f, m = top.force_ned, top.torque_b
            top.force_ned = (f[0] + a * d[0], f[1] + a * d[1], f[2] + a * d[2])
            top.torque_b = (m[0] + a * dm[0], m[1] + a * dm[1], m[2] + a * dm[2])
        # what is left of it is below the end bar
        self._newest_below(self.size(top.force_ned, top.torque_b[2]) < CONTACT_OFF_RATIO * k, t_s, top, q_ned_b,
                           aero_force_ned, out)
        return not self.open

    def _newest_below(self, below: bool, t_s: float, top: OpenContact, q_ned_b: Quat, aero_force_ned: Vec3,
                      out: list[Event]) -> None:
        """The newest contact's end: ``below`` the end bar for ``contact_off_s`` ends it (dated when it fell)."""
        if not below:
            self._low_since = -1.0
            return
        if self._low_since < 0.0:
            self._low_since = t_s
        if t_s - self._low_since < self.contact_off_s:
            return
        self.open.pop()
        out.append(ContactEvent(self._low_since, top.force_ned, mat_vec_f(rot_f(q_ned_b), top.torque_b), None,
                                self._low_since - top.t_start_s, self.settings, EventType.CONTACT_END,
                                top.contact_id, len(self.open), aero_force_ned))
        self._low_since = -1.0

    def _step_change(self, t_s: float, d: Vec3, dm: Vec3, by_force: bool, twist: bool, total: Vec3,
                     q_ned_b: Quat, aero_force_ned: Vec3, out: list[Event]) -> None:
        """A held step ``d`` (force NED) / ``dm`` (torque body) of the contact residual; ``by_force``: its force
        stands out; ``twist``: it stands out by its yaw torque more than by its force."""
        R = rot_f(q_ned_b)
        off = CONTACT_OFF_RATIO * self.sigma_ratio
        for i, c in enumerate(self.open):
            f, m = c.force_ned, c.torque_b
            # this contact was let go: what would be left of it is below the end bar (for one that stood out by
            # its twist: its yaw torque, with its force no longer standing out)
            left_f = (d[0] + f[0], d[1] + f[1], d[2] + f[2])
            if c.by_torque:
                gone = abs(dm[2] + m[2]) / self._scale_m < off and self.size(left_f) < self.sigma_ratio
            else:
                gone = self.size(left_f, dm[2] + m[2]) < off
            if gone:
                del self.open[i]
                out.append(ContactEvent(self._dev_since, f, mat_vec_f(R, c.torque_b), None,
                                        self._dev_since - c.t_start_s, self.settings, EventType.CONTACT_END,
                                        c.contact_id, len(self.open), aero_force_ned))
                return
        if self.open:
            top = self.open[-1]
            tz = sum(c.torque_b[2] for c in self.open)
            falls = dm[2] * tz < 0.0 if twist else d[0] * total[0] + d[1] * total[1] + d[2] * total[2] < 0.0
            if falls or not by_force:
                # the contacts push with less, or the push's twist changed (its lever arm turned with the
                # vehicle): the newest contact's level changes
                f, m = top.force_ned, top.torque_b
                top.force_ned = (f[0] + d[0], f[1] + d[1], f[2] + d[2])
                top.torque_b = (m[0] + dm[0], m[1] + dm[1], m[2] + dm[2])
                return
        iso = isolate(mat_t_vec_f(R, d), dm, self.hull)
        c = OpenContact(self._next_id, self._dev_since, d, dm, t_s + self.settle_s, twist)
        self._next_id += 1
        self.open.append(c)
        self._off_since = -1.0
        out.append(ContactEvent(c.t_start_s, d, mat_vec_f(R, dm), iso.contact_point_b if iso is not None else None,
                                0.0, self.settings, EventType.CONTACT_START, c.contact_id, len(self.open),
                                aero_force_ned))

    def end(self, t_s: float, q_ned_b: Quat, out: list[Event], aero_force_ned: Vec3 = _Z3) -> None:
        """End every contact in progress, newest first (dated when the force fell, if it had); idempotent."""
        if self.open:
            end = self._off_since if self._off_since >= 0.0 else t_s
            R = rot_f(q_ned_b)
            while self.open:
                c = self.open.pop()
                out.append(ContactEvent(end, c.force_ned, mat_vec_f(R, c.torque_b), None, end - c.t_start_s,
                                        self.settings, EventType.CONTACT_END, c.contact_id, len(self.open),
                                        aero_force_ned))
        self._dev_since = -1.0
        self._off_since = -1.0
        self._low_since = -1.0
