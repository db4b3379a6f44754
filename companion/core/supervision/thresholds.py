"""Thresholds that follow the vehicle: its weight, and the measured noise of the detection signal.

The paper's thresholds are newtons for one 0.55 kg quadrotor (``f_c = 0.6 N``, a sustained contact at
0.4 N). A heavier vehicle carries larger model errors in absolute terms (they scale with its thrust: a
motor-lag or curve mismatch of 1 % of a 3 kg vehicle's thrust is 0.3 N), and a noisier IMU a larger
wander of the band-passed force. Two rules, both only ever raising the configured values:

- **weight**: ``f_c,i >= collision_weight_frac * m g`` and ``f_contact >= contact_weight_frac * m g``
  (:func:`vehicle_thresholds`, fixed for the vehicle);
- **noise**: ``f_c,i >= collision_noise_ratio * sigma_i``, ``sigma_i`` the RMS of the band-passed
  detection signal (docs/THEORY.md, (18)) on airborne samples no impact is being measured in (the
  detector disarmed or a contact open included: the band-pass does not see a slow force), with exponential
  forgetting (a running mean for its first time constant; :class:`NoiseTracker`). Each
  sample's contribution is clipped at the threshold in force, so an impact's first samples (before it
  is detected) cannot inflate it, while a noise larger than the threshold still raises it.

The sustained-contact bar's noise part is the contact tracker's own (the measured spread of its
residual, :mod:`companion.core.supervision.contacts`); it takes the weight-floored ``f_contact`` from
here as its floor. Plain floats; no I/O.
"""

from __future__ import annotations

import math

from companion.core.frames import Vec3


def vehicle_thresholds(weight_n: float, f_c_n: Vec3, f_contact_n: float, collision_weight_frac: float,
                       contact_weight_frac: float) -> tuple[Vec3, float]:
    """``(f_c_n, f_contact_n)`` raised to the weight fractions (N)."""
    if not (math.isfinite(weight_n) and weight_n > 0.0):
        raise ValueError(f"weight_n must be a finite number > 0, got {weight_n!r}")
    fc = collision_weight_frac * weight_n
    return ((max(f_c_n[0], fc), max(f_c_n[1], fc), max(f_c_n[2], fc)),
            max(f_contact_n, contact_weight_frac * weight_n))


class NoiseTracker:
    """Per-axis RMS of the band-passed detection force on quiet samples, and the threshold it implies."""

    __slots__ = ("_alpha", "_alpha_dt", "_elapsed_s", "_floor", "f_c_n", "ratio", "tau_s", "var_ned")

    def __init__(self, floor_f_c_n: Vec3, ratio: float, tau_s: float) -> None:
        if not (math.isfinite(ratio) and ratio > 0.0 and math.isfinite(tau_s) and tau_s > 0.0):
            raise ValueError(f"NoiseTracker: ratio and tau_s must be finite numbers > 0, got {ratio!r}, {tau_s!r}")
        if len(floor_f_c_n) != 3 or not all(math.isfinite(x) and x > 0.0 for x in floor_f_c_n):
            raise ValueError(f"NoiseTracker: floor_f_c_n must be three finite numbers > 0, got {floor_f_c_n!r}")
        self._floor: Vec3 = (float(floor_f_c_n[0]), float(floor_f_c_n[1]), float(floor_f_c_n[2]))
        self.ratio = ratio
        self.tau_s = tau_s
        self._alpha_dt = math.nan
        self._alpha = 0.0
        self.reset()

    def reset(self) -> None:
        """Forget the measured noise: the threshold is the floor again."""
        self.var_ned: Vec3 = (0.0, 0.0, 0.0)
        self.f_c_n: Vec3 = self._floor  # the collision threshold in force now (N, per NED axis)
        self._elapsed_s = 0.0  # time measured since the reset (a running mean until tau_s)

    @property
    def sigma_ned(self) -> Vec3:
        v = self.var_ned
        return (math.sqrt(v[0]), math.sqrt(v[1]), math.sqrt(v[2]))

    def update(self, dt_s: float, band_ned: Vec3) -> None:
        """One quiet sample of the band-passed detection force (N, NED).

        Unrolled per axis with conditionals in place of ``min``/``max`` calls (the same values: each keeps
        its first argument unless the second is strictly beyond it): this runs on nearly every airborne
        IMU sample."""
        if dt_s != self._alpha_dt:
            self._alpha_dt = dt_s
            self._alpha = -math.expm1(-dt_s / self.tau_s)
        a = self._alpha
        elapsed_s = self._elapsed_s = self._elapsed_s + dt_s
        if elapsed_s < self.tau_s:  # a running mean until the time constant is reached
            a_run = dt_s / elapsed_s
            if a_run > a:
                a = a_run
        fc0, fc1, fc2 = self.f_c_n
        v0, v1, v2 = self.var_ned
        x0 = abs(band_ned[0])
        x1 = abs(band_ned[1])
        x2 = abs(band_ned[2])
        if fc0 < x0:
            x0 = fc0
        if fc1 < x1:
            x1 = fc1
        if fc2 < x2:
            x2 = fc2
        v0 = v0 + a * (x0 * x0 - v0)
        v1 = v1 + a * (x1 * x1 - v1)
        v2 = v2 + a * (x2 * x2 - v2)
        self.var_ned = (v0, v1, v2)
        k = self.ratio
        fl0, fl1, fl2 = self._floor
        s0 = k * math.sqrt(v0)
        s1 = k * math.sqrt(v1)
        s2 = k * math.sqrt(v2)
        self.f_c_n = (s0 if s0 > fl0 else fl0, s1 if s1 > fl1 else fl1, s2 if s2 > fl2 else fl2)
