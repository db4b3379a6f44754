"""Sustained contacts: a slow push, a lean on a wall, a hand holding the vehicle.

On the contact low-pass of the force (``f_slow``, :class:`~companion.core.supervision.filters.WrenchFilters`):
a contact starts when ``|f_slow| > f_contact_n`` has held for ``contact_on_s`` (the event is
dated at its onset, with the contact point from (19) on the slow force and torque) and ends
when ``|f_slow| < f_contact_n / 2`` has held for ``contact_off_s``.
"""

from __future__ import annotations

import math

from companion.core.frames import Quat, Vec3, mat_t_vec_f, mat_vec_f, rot_f
from companion.core.supervision.events import ContactEvent, Event, EventType, SupervisorSettings
from companion.core.supervision.isolation import isolate
from companion.core.vehicle import ConvexHullModel

CONTACT_OFF_RATIO = 0.5  # of f_contact_n: the hysteresis of the end of a contact


class ContactTracker:
    __slots__ = ("_off_since", "_on_since", "_start_t", "contact_off_s", "contact_on_s", "f_contact_n", "hull",
                 "in_contact", "settings")

    def __init__(self, hull: ConvexHullModel, settings: SupervisorSettings, *, f_contact_n: float,
                 contact_on_s: float, contact_off_s: float) -> None:
        self.hull = hull
        self.settings = settings
        self.f_contact_n = f_contact_n
        self.contact_on_s = contact_on_s
        self.contact_off_s = contact_off_s
        self.reset()

    def reset(self) -> None:
        self.in_contact = False
        self._on_since = -1.0
        self._off_since = -1.0
        self._start_t = -1.0

    def step(self, t_s: float, f_slow_ned: Vec3, m_slow_b: Vec3, q_ned_b: Quat, out: list[Event]) -> None:
        """One airborne sample of the slow wrench; ``q_ned_b`` rotates it (the previous sample's attitude)."""
        f = f_slow_ned
        mag = math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)
        if not self.in_contact:
            if mag > self.f_contact_n:
                if self._on_since < 0.0:
                    self._on_since = t_s
                if t_s - self._on_since >= self.contact_on_s:
                    self.in_contact = True
                    self._start_t = self._on_since
                    self._off_since = -1.0
                    R = rot_f(q_ned_b)
                    iso = isolate(mat_t_vec_f(R, f), m_slow_b, self.hull)
                    out.append(ContactEvent(self._on_since, f, mat_vec_f(R, m_slow_b), iso.contact_point_b
                                            if iso is not None else None, 0.0, self.settings))
            else:
                self._on_since = -1.0
        else:
            if mag < CONTACT_OFF_RATIO * self.f_contact_n:
                if self._off_since < 0.0:
                    self._off_since = t_s
                if t_s - self._off_since >= self.contact_off_s:
                    self.end(t_s, f_slow_ned, m_slow_b, q_ned_b, out)
            else:
                self._off_since = -1.0

    def end(self, t_s: float, f_slow_ned: Vec3, m_slow_b: Vec3, q_ned_b: Quat, out: list[Event]) -> None:
        """End a contact in progress (its end dated when the force fell, if it had); idempotent."""
        if self.in_contact:
            end = self._off_since if self._off_since >= 0.0 else t_s
            out.append(ContactEvent(end, f_slow_ned, mat_vec_f(rot_f(q_ned_b), m_slow_b), None, end - self._start_t,
                                    self.settings, type=EventType.CONTACT_END))
        self.in_contact = False
        self._on_since = -1.0
        self._off_since = -1.0
