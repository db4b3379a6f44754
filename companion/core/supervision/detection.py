"""Collision detection, paper (18), with hysteresis.

``CD = 1`` if any NED axis of the band-passed force ``s = f_det - f_base``
(:class:`~companion.core.supervision.filters.WrenchFilters`) exceeds ``f_c,i``. After a
detection the detector is disarmed; it re-arms once ``max_i |s_i| / f_c,i < 1/2`` has held for
``rearm_s``. The band-passed signal of a hard impact takes tens of milliseconds to decay (its
low-pass holds the impulse), so a second impact within that time is found on the per-sample force
instead: while disarmed, a fresh crossing of ``FRESH_IMPACT_RATIO`` x ``f_c`` by the per-sample
force less the (frozen) baseline, once the previous impact has been measured, is a new collision
(a cartwheel: several impacts on different arms within tens of milliseconds, each its own event).
Optionally a much stronger new impact (``retrigger_ratio`` x ``f_c`` of the band-passed signal)
triggers without re-arming (a strong knock while a contact still chatters).
"""

from __future__ import annotations

import math

from companion.core.frames import Vec3

REARM_RATIO = 0.5  # of f_c: the band-passed force must fall below this to re-arm
# of f_c: a per-sample force (baseline removed) crossing this while disarmed is a new impact. The per-sample
# estimate's noise in flight stays below ~0.3 f_c (ICM-42688 at 250 Hz); an impact at 0.3 m/s on an arm tip
# gives tens of f_c in one sample
FRESH_IMPACT_RATIO = 3.0


def threshold_ratio(s_ned: Vec3, f_c_n: tuple[float, float, float]) -> float:
    """``max_i |s_i| / f_c,i``: (18) fires at 1.

    The ``max`` is written out (twice per airborne sample): like ``max``, it keeps the first of equal
    values and a later value only when strictly larger."""
    ratio = abs(s_ned[0]) / f_c_n[0]
    r = abs(s_ned[1]) / f_c_n[1]
    if r > ratio:
        ratio = r
    r = abs(s_ned[2]) / f_c_n[2]
    if r > ratio:
        ratio = r
    return ratio


class CollisionDetector:
    """The hysteresis of (18): armed / disarmed, re-armed after ``rearm_s`` of quiet."""

    __slots__ = ("_below_since", "_fresh_prev", "_ground_hold", "_last_detect_t", "armed", "rearm_s",
                 "retrigger_ratio")

    def __init__(self, rearm_s: float, retrigger_ratio: float = math.inf) -> None:
        self.rearm_s = rearm_s
        self.retrigger_ratio = retrigger_ratio
        self.reset()

    def reset(self) -> None:
        self.armed = True
        self._below_since = -1.0
        self._last_detect_t = -math.inf
        self._fresh_prev = math.inf  # no crossing counts before a sample below the threshold was seen
        self._ground_hold = False  # after a ground reaction: no fresh crossing until re-armed

    def on_ground_reaction(self) -> None:
        """A sample taken for the ground's reaction (a touchdown, not passed to :meth:`update`). The baseline
        follows the ground's force meanwhile, so when the vehicle bounces off, the per-sample force less the
        baseline stands above ``FRESH_IMPACT_RATIO`` x ``f_c`` for as long as the baseline takes to settle: no
        fresh crossing counts until the detector has re-armed (a quiet ``rearm_s``)."""
        self.armed = False
        self._ground_hold = True

    def update(self, t_s: float, ratio: float, busy: bool, fresh_ratio: float = 0.0) -> bool:
        """One airborne sample with the threshold ratio of (18); True: a new collision starts here.

        ``busy``: an impact is still being measured (no new one starts). ``fresh_ratio``: the per-sample
        force less the baseline, over ``f_c`` (max over the axes)."""
        fresh = (fresh_ratio >= FRESH_IMPACT_RATIO and self._fresh_prev < FRESH_IMPACT_RATIO
                 and not self._ground_hold)
        self._fresh_prev = fresh_ratio
        if ratio < REARM_RATIO:
            if self._below_since < 0.0:
                self._below_since = t_s
            if not self.armed and t_s - self._below_since >= self.rearm_s:
                self.armed = True
                self._ground_hold = False
        else:
            self._below_since = -1.0
        # a strong new impact while a contact still chatters (never quiet long enough to re-arm)
        strong = ratio >= self.retrigger_ratio and t_s - self._last_detect_t >= self.rearm_s
        if not busy and (((self.armed or strong) and ratio >= 1.0) or (not self.armed and fresh)):
            self._last_detect_t = t_s
            self.armed = False
            return True
        return False
