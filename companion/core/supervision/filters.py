"""The supervisor's own filters of the per-sample external wrench, one IMU sample at a time.

Force and torque go through the SAME dynamics (isolation (19) needs matched filters):

- detection: ``f_det = LPF_{K_det}(f)``, the estimate the detector (18) looks at;
- baseline: ``f_base = LPF_{K_base}(f)`` and ``m_base = LPF_{K_base}(m)``, frozen while an
  impact is being measured (at most ``freeze_max_s``) so the impact's own force does not leak
  into it; the two previous baselines are kept, since an impact may have begun one sample
  before it was detected;
- contact: ``f_slow = LPF_{K_contact}(f)``, ``m_slow`` likewise, for sustained contacts and
  landings.

The band-passed force ``f_det - f_base`` (a high-pass at ``K_base`` of the estimate filtered at
``K_det``) is what (18) compares with ``f_c``. Every filter is discretised exactly:
``alpha = 1 - e^{-K dt}`` from the sample period.
"""

from __future__ import annotations

import math

from companion.core.frames import Vec3

_Z3: Vec3 = (0.0, 0.0, 0.0)


class WrenchFilters:
    """Detection, baseline and contact low-passes of the per-sample wrench (force NED, torque body)."""

    __slots__ = ("_alphas", "_dt_alpha", "_k_base", "_k_contact", "_k_det", "base_hist", "f_base", "f_det",
                 "f_slow", "freeze_max_s", "frozen_since", "m_base", "m_slow")

    def __init__(self, k_detect_rad_s: float, k_baseline_rad_s: float, k_contact_rad_s: float,
                 freeze_max_s: float) -> None:
        self._k_det = k_detect_rad_s
        self._k_base = k_baseline_rad_s
        self._k_contact = k_contact_rad_s
        self.freeze_max_s = freeze_max_s
        self.reset()

    def reset(self) -> None:
        self.f_det: Vec3 = _Z3
        self.f_base: Vec3 = _Z3
        self.m_base: Vec3 = _Z3
        self.f_slow: Vec3 = _Z3
        self.m_slow: Vec3 = _Z3
        # the baselines before the previous sample and before this one (an impact's onset sample must not leak
        # into the baseline it is measured against)
        self.base_hist: tuple[tuple[Vec3, Vec3], tuple[Vec3, Vec3]] = ((_Z3, _Z3), (_Z3, _Z3))
        self.frozen_since = -1.0  # < 0: the baseline follows the wrench
        self._dt_alpha = math.nan  # the sample period self._alphas were computed for
        self._alphas = (0.0, 0.0, 0.0)  # 1 - e^{-K dt} of the detection, baseline and contact filters

    def start(self, force_ned: Vec3, torque_b: Vec3) -> None:
        """Every filter starts settled on the first sample."""
        self.f_det = self.f_base = self.f_slow = force_ned
        self.m_base = self.m_slow = torque_b
        self.base_hist = ((force_ned, torque_b), (force_ned, torque_b))

    def restart_from_detection(self) -> None:
        """Baseline and contact filters restart from the detection filter's force (after a take-off: the
        ground's load is gone, and its disappearance must not be taken for a force)."""
        self.f_base = self.f_slow = self.f_det
        self.m_base = self.m_slow
        self.base_hist = ((self.f_det, self.m_base), (self.f_det, self.m_base))

    def freeze(self, t_s: float) -> None:
        self.frozen_since = t_s

    def unfreeze(self) -> None:
        self.frozen_since = -1.0

    def set_baseline(self, f_ned: Vec3, m_b: Vec3) -> None:
        self.f_base, self.m_base = f_ned, m_b

    def update(self, t_s: float, dt_s: float, force_ned: Vec3, torque_b: Vec3) -> Vec3:
        """One sample (``dt_s > 0``); returns the band-passed force ``f_det - f_base`` (N, NED)."""
        if dt_s != self._dt_alpha:  # the filter coefficients of this sample period (usually the last one's)
            self._dt_alpha = dt_s
            self._alphas = (-math.expm1(-self._k_det * dt_s), -math.expm1(-self._k_base * dt_s),
                            -math.expm1(-self._k_contact * dt_s))
        a_det, a_base, a_slow = self._alphas
        fx, fy, fz = force_ned
        mx, my, mz = torque_b
        fd = self.f_det
        fd = self.f_det = (fd[0] + a_det * (fx - fd[0]), fd[1] + a_det * (fy - fd[1]), fd[2] + a_det * (fz - fd[2]))
        x = self.f_slow  # first-order low-pass, inlined (the per-sample path)
        self.f_slow = (x[0] + a_slow * (fx - x[0]), x[1] + a_slow * (fy - x[1]), x[2] + a_slow * (fz - x[2]))
        x = self.m_slow
        self.m_slow = (x[0] + a_slow * (mx - x[0]), x[1] + a_slow * (my - x[1]), x[2] + a_slow * (mz - x[2]))
        frozen = self.frozen_since >= 0.0
        if frozen and t_s - self.frozen_since > self.freeze_max_s:
            self.frozen_since = -1.0
            frozen = False
        if not frozen:
            fb, mb = self.f_base, self.m_base
            self.base_hist = (self.base_hist[1], (fb, mb))
            self.f_base = (fb[0] + a_base * (fx - fb[0]), fb[1] + a_base * (fy - fb[1]), fb[2] + a_base * (fz - fb[2]))
            self.m_base = (mb[0] + a_base * (mx - mb[0]), mb[1] + a_base * (my - mb[1]), mb[2] + a_base * (mz - mb[2]))
        fb = self.f_base
        return (fd[0] - fb[0], fd[1] - fb[1], fd[2] - fb[2])

    @property
    def band_passed_force_ned(self) -> Vec3:
        """``f_det - f_base`` (N, NED): the signal of (18)."""
        fd, fb = self.f_det, self.f_base
        return (fd[0] - fb[0], fd[1] - fb[1], fd[2] - fb[2])
