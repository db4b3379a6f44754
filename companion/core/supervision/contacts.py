"""Sustained contacts: a slow push, a lean on a wall, a hand holding the vehicle — apart from the wind.

Input per airborne sample: the contact residual ``r = f_slow - f_aero`` (the slow force of
:class:`~companion.core.supervision.filters.WrenchFilters` minus the aerodynamic force of
:class:`~companion.core.supervision.aero.AeroEstimator`), the slow torque, and the spread of the residual
measured on quiet samples (per NED axis, ``sigma_i``).

A force stands out when its *normalised size* ``|x|_sigma = sqrt(sum_i (x_i / s_i)^2)`` exceeds
``sigma_ratio``, with ``s_i = max(sigma_i, f_contact_n / sigma_ratio)``: in still air (small spread) that is
``|x| > f_contact_n``; in gusty air the bar rises with the wind's own wander, per axis.

Open contacts form a stack, each with its own force and torque *level*. The deviation
``d = r - sum(levels)`` is what is new:

- ``|d|_sigma > sigma_ratio`` held for ``contact_on_s`` is a step: if it undoes an open contact
  (``|d + level_i|_sigma < off_ratio * sigma_ratio``: what would be left of it is below the end bar) that
  contact ends; if it lowers the total force it changes the newest contact's level; otherwise a contact
  starts (``contact`` event, dated when the deviation first crossed the bar) with the step as its force and
  its contact point from (19) on the step's force and torque — a contact on top of a sustained one is its
  own event;
- otherwise the newest contact's level follows the deviation with the time constant ``level_tau_s``
  (a push is not constant, and the wind estimate is held under it), once the deviation is below half the
  bar;
- the newest contact ends when its own level has been below ``off_ratio`` of the bar for
  ``contact_off_s``;
- every open contact ends (``contact_end`` events) when ``|r|_sigma < off_ratio * sigma_ratio`` has held
  for ``contact_off_s``.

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
_Z3: Vec3 = (0.0, 0.0, 0.0)


class OpenContact:
    """One contact in progress: its id, start and force / torque level (NED force, body torque)."""

    __slots__ = ("contact_id", "force_ned", "t_start_s", "torque_b")

    def __init__(self, contact_id: int, t_start_s: float, force_ned: Vec3, torque_b: Vec3) -> None:
        self.contact_id = contact_id
        self.t_start_s = t_start_s
        self.force_ned = force_ned
        self.torque_b = torque_b


class ContactTracker:
    __slots__ = ("_dev_since", "_low_since", "_next_id", "_off_since", "_scale", "contact_off_s", "contact_on_s",
                 "f_contact_n", "hull", "level_tau_s", "open", "settings", "sigma_ratio")

    def __init__(self, hull: ConvexHullModel, settings: SupervisorSettings, *, f_contact_n: float,
                 contact_on_s: float, contact_off_s: float, sigma_ratio: float, level_tau_s: float) -> None:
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

    def size(self, x: Vec3) -> float:
        """``|x|_sigma`` in units of the per-axis bar scale of the last sample."""
        s = self._scale
        return math.sqrt((x[0] / s[0]) ** 2 + (x[1] / s[1]) ** 2 + (x[2] / s[2]) ** 2)

    def step(self, t_s: float, dt_s: float, r_ned: Vec3, m_slow_b: Vec3, q_ned_b: Quat, spread_ned: Vec3,
             aero_force_ned: Vec3, out: list[Event]) -> bool:
        """One airborne sample; ``q_ned_b`` rotates the slow wrench (the previous sample's attitude). Returns
        whether no contact is open after it (see the module's doc)."""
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
            dm = (m_slow_b[0] - mx, m_slow_b[1] - my, m_slow_b[2] - mz)
        else:  # nothing open: the deviation is the residual itself (x - 0.0 is x)
            fx = fy = fz = 0.0
            d = r_ned
            dm = m_slow_b
        nd = math.sqrt((d[0] / s0) ** 2 + (d[1] / s1) ** 2 + (d[2] / s2) ** 2)
        if nd > k:
            if self._dev_since < 0.0:
                self._dev_since = t_s
            if t_s - self._dev_since >= self.contact_on_s:
                self._step_change(t_s, d, dm, (fx, fy, fz), q_ned_b, aero_force_ned, out)
                self._dev_since = -1.0
        else:
            self._dev_since = -1.0
        candidate = nd > CANDIDATE_RATIO * k
        if opened:
            if self.size(r_ned) < CONTACT_OFF_RATIO * k:
                if self._off_since < 0.0:
                    self._off_since = t_s
                if t_s - self._off_since >= self.contact_off_s:
                    self.end(t_s, q_ned_b, out, aero_force_ned)
                    return True
            else:
                self._off_since = -1.0
            top = self.open[-1]
            if not candidate:  # the newest contact's level follows a slowly changing push
                a = -math.expm1(-dt_s / self.level_tau_s)
                f, m = top.force_ned, top.torque_b
                top.force_ned = (f[0] + a * d[0], f[1] + a * d[1], f[2] + a * d[2])
                top.torque_b = (m[0] + a * dm[0], m[1] + a * dm[1], m[2] + a * dm[2])
            if self.size(top.force_ned) < CONTACT_OFF_RATIO * k:  # what is left of it is below the end bar
                if self._low_since < 0.0:
                    self._low_since = t_s
                if t_s - self._low_since >= self.contact_off_s:
                    self.open.pop()
                    out.append(ContactEvent(self._low_since, top.force_ned, mat_vec_f(rot_f(q_ned_b), top.torque_b),
                                            None, self._low_since - top.t_start_s, self.settings,
                                            EventType.CONTACT_END, top.contact_id, len(self.open), aero_force_ned))
                    self._low_since = -1.0
            else:
                self._low_since = -1.0
            return not self.open
        return True

    def _step_change(self, t_s: float, d: Vec3, dm: Vec3, total: Vec3, q_ned_b: Quat, aero_force_ned: Vec3,
                     out: list[Event]) -> None:
        """A held step ``d`` (force NED) / ``dm`` (torque body) of the contact residual."""
        R = rot_f(q_ned_b)
        for i, c in enumerate(self.open):
            f = c.force_ned
            # this contact was let go: what would be left of it is below the end bar
            if self.size((d[0] + f[0], d[1] + f[1], d[2] + f[2])) < CONTACT_OFF_RATIO * self.sigma_ratio:
                del self.open[i]
                out.append(ContactEvent(self._dev_since, f, mat_vec_f(R, c.torque_b), None,
                                        self._dev_since - c.t_start_s, self.settings, EventType.CONTACT_END,
                                        c.contact_id, len(self.open), aero_force_ned))
                return
        if self.open and d[0] * total[0] + d[1] * total[1] + d[2] * total[2] < 0.0:
            # the total force fell without undoing a contact: the newest one pushes less
            top = self.open[-1]
            f, m = top.force_ned, top.torque_b
            top.force_ned = (f[0] + d[0], f[1] + d[1], f[2] + d[2])
            top.torque_b = (m[0] + dm[0], m[1] + dm[1], m[2] + dm[2])
            return
        iso = isolate(mat_t_vec_f(R, d), dm, self.hull)
        c = OpenContact(self._next_id, self._dev_since, d, dm)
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
