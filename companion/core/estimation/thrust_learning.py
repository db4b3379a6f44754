"""The rotor output curve learned in flight: scale and shape of thrust against normalised output.

The vehicle file's curve (``companion.core.rotor_map``, PX4's THR_MDL_FAC) gives each rotor
``T_i = T_max_rot * scale * (fac s_i^2 + (1 - fac) s_i)``. Written as two coefficients,

    T = T_max_rot * sum_i (c2 s_i^2 + c1 s_i),      c2 = scale fac,  c1 = scale (1 - fac),

the total thrust is linear in ``theta = (c2, c1)``, and in flight free of contact the accelerometer
measures it: ``T = -m a_b_z + f_drag_b_z + c`` (``c`` the landed accelerometer offset of the
calibrator, docs/ESTIMATION.md). Both sides divided by the weight and low-passed with the same first
order filter (linear, so the relation holds between the filtered values; it also narrows the
mismatch of the motor lag), the learner keeps the information form of recursive least squares with
exponential forgetting

    A <- lambda A + w phi phi^T,   b <- lambda b + w phi y,   lambda = exp(-dt / forget_s),

each sample weighted by ``w = dt / lowpass_s`` (one independent sample per filter time constant) and
entering the fit ``commit_delay_s`` after it was taken (samples still waiting when the caller's gate
closes, the moments before a contact is detected or a touchdown, are dropped),
and solves ``(A / sigma^2 + A0) theta = b / sigma^2 + A0 theta0`` with the vehicle file's curve as a
prior ``theta0`` that is never forgotten (``A0`` the inverse of the prior covariance of scale and fac,
independent, carried to ``theta`` by the Jacobian): a direction the flight has not excited (hover only:
the shape) stays at the file's value instead of winding up. ``sigma`` is the
larger of the nominal fit noise and the measured residual. Its result, :class:`ThrustModelFit`,
maps back onto the file's two parameters: ``scale = c1 + c2``, ``fac = c2 / (c1 + c2)``.

Plain floats; no I/O. The caller gates the samples (airborne, no contact, thrust near hover).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from companion.core import rotor_map
from companion.core.estimation.params import ThrustLearningParams
from companion.core.frames import G_M_S2


@dataclass(frozen=True, slots=True)
class ThrustModelFit:
    """The learned curve: ``T_i = T_max_rot * scale * rel_thrust(s_i, fac)`` (true = learned)."""

    scale: float  # absolute, relative to the vehicle file's k_f omega_max^2
    fac: float  # THR_MDL_FAC, clipped to [0, 1]
    scale_sigma: float  # 1-sigma of scale
    fac_sigma: float  # 1-sigma of fac
    hover_sigma: float  # 1-sigma of the predicted thrust at the recent operating point, fraction of it
    residual_frac: float  # RMS of the low-passed fit residual, fraction of the weight
    data_s: float  # time of data fitted (not discounted)
    n_samples: int

    def thrust_frac(self, s: float) -> float:
        """Relative thrust (of ``T_max_rot``) of one rotor at output ``s`` (clipped to [0, 1])."""
        return self.scale * rotor_map.rel_thrust(min(1.0, max(0.0, s)), self.fac)


class ThrustModelLearner:
    """Recursive least squares (information form, forgetting, fixed prior) on the rotor curve."""

    def __init__(self, params: ThrustLearningParams, mass_kg: float, thrust_max_per_rotor_n: float,
                 prior_scale: float, prior_fac: float) -> None:
        if not (math.isfinite(mass_kg) and mass_kg > 0.0):
            raise ValueError(f"mass_kg must be a finite number > 0, got {mass_kg!r}")
        if not (math.isfinite(thrust_max_per_rotor_n) and thrust_max_per_rotor_n > 0.0):
            raise ValueError(f"thrust_max_per_rotor_n must be a finite number > 0, got {thrust_max_per_rotor_n!r}")
        if not (math.isfinite(prior_scale) and prior_scale > 0.0 and 0.0 <= prior_fac <= 1.0):
            raise ValueError(f"prior scale must be > 0 and fac in [0, 1], got {prior_scale!r}, {prior_fac!r}")
        self.params = params
        self._weight = mass_kg * G_M_S2
        self._t_rot_w = thrust_max_per_rotor_n / self._weight  # one rotor's maximum thrust / weight
        self._th0 = (prior_scale * prior_fac, prior_scale * (1.0 - prior_fac))
        # prior covariance of theta = J diag(s_scale^2, s_fac^2) J^T, J = d(c2, c1)/d(scale, fac)
        ss, sf = params.prior_scale_sigma**2, params.prior_fac_sigma**2
        j11, j12, j21, j22 = prior_fac, prior_scale, 1.0 - prior_fac, -prior_scale
        c11 = j11 * j11 * ss + j12 * j12 * sf
        c12 = j11 * j21 * ss + j12 * j22 * sf
        c22 = j21 * j21 * ss + j22 * j22 * sf
        det = c11 * c22 - c12 * c12
        self._p0 = (c11, c12, c22)
        self._a0 = (c22 / det, -c12 / det, c11 / det)  # its inverse
        self.reset()

    def reset(self) -> None:
        """Forget all data (the prior stays)."""
        self._a11 = self._a12 = self._a22 = 0.0
        self._b1 = self._b2 = 0.0
        self._lp: list[float] | None = None  # low-passed y, phi2, phi1
        self._pending: deque[tuple[float, float, float, float]] = deque()  # (dt, y, phi2, phi1) not yet fitted
        self._pending_s = 0.0
        self._syy = 0.0  # discounted sum of w y^2 (with A and b: the fit's residual sum of squares)
        self._res_w = 0.0  # discounted sum of w
        self._data_s = 0.0
        self._n = 0
        self._theta = self._th0
        self._op = (0.0, 0.0, 0.0)  # the last low-passed (phi2, phi1, y): the operating point
        self._P = self._p0

    def restart_filter(self) -> None:
        """The gate closed: the samples not yet committed are dropped, the low-pass starts again from the next
        sample (the fit stays)."""
        self._lp = None
        self._pending.clear()
        self._pending_s = 0.0

    def update(self, dt_s: float, thrust_meas_n: float, outputs: Sequence[float]) -> None:
        """One gated sample: the measured total thrust (N) and the normalised outputs in effect."""
        p = self.params
        s2 = s1 = 0.0
        for s in outputs:
            if s > 1.0:
                s = 1.0
            elif not s > 0.0:
                s = 0.0
            s2 += s * s
            s1 += s
        k = self._t_rot_w
        y = thrust_meas_n / self._weight
        f2 = k * s2
        f1 = k * s1
        if not math.isfinite(y + f2 + f1) or not dt_s > 0.0:
            return
        lp = self._lp
        if lp is None:
            self._lp = [y, f2, f1]
            return
        al = -math.expm1(-dt_s / p.lowpass_s)
        lp[0] += al * (y - lp[0])
        lp[1] += al * (f2 - lp[1])
        lp[2] += al * (f1 - lp[2])
        # a sample enters the fit commit_delay_s later (restart_filter drops it before): the last moments
        # before the gate closes (a contact not yet detected, a touchdown's ground effect) are not learnt
        pend = self._pending
        pend.append((dt_s, lp[0], lp[1], lp[2]))
        self._pending_s += dt_s
        while self._pending_s > p.commit_delay_s:
            d, yy, g2, g1 = pend.popleft()
            self._pending_s -= d
            self._commit(d, yy, g2, g1)

    def _commit(self, dt_s: float, y: float, f2: float, f1: float) -> None:
        p = self.params
        lam = math.exp(-dt_s / p.forget_s)
        w = dt_s / p.lowpass_s
        self._syy = lam * self._syy + w * y * y
        self._res_w = lam * self._res_w + w
        self._a11 = lam * self._a11 + w * f2 * f2
        self._a12 = lam * self._a12 + w * f2 * f1
        self._a22 = lam * self._a22 + w * f1 * f1
        self._b1 = lam * self._b1 + w * f2 * y
        self._b2 = lam * self._b2 + w * f1 * y
        self._data_s += dt_s
        self._n += 1
        self._solve()
        self._op = (f2, f1, y)

    def _residual(self) -> float:
        """RMS of the fit's residual over the discounted data: ``(S_yy - 2 theta.b + theta.A.theta) / S_w``."""
        if not self._res_w > 0.0:
            return 0.0
        c2, c1 = self._theta
        rss = (self._syy - 2.0 * (c2 * self._b1 + c1 * self._b2)
               + c2 * c2 * self._a11 + 2.0 * c2 * c1 * self._a12 + c1 * c1 * self._a22)
        return math.sqrt(max(rss, 0.0) / self._res_w)

    def _sigma(self) -> float:
        return max(self.params.fit_noise_frac, self._residual())

    def _solve(self) -> None:
        inv_s2 = 1.0 / self._sigma() ** 2
        p11, p12, p22 = self._a0
        t1, t2 = self._th0
        m11 = self._a11 * inv_s2 + p11
        m12 = self._a12 * inv_s2 + p12
        m22 = self._a22 * inv_s2 + p22
        r1 = self._b1 * inv_s2 + p11 * t1 + p12 * t2
        r2 = self._b2 * inv_s2 + p12 * t1 + p22 * t2
        det = m11 * m22 - m12 * m12
        if not det > 0.0:
            return
        self._theta = ((m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det)
        self._P = (m22 / det, -m12 / det, m11 / det)

    @property
    def data_s(self) -> float:
        return self._data_s

    def fit(self) -> ThrustModelFit | None:
        """The current estimate (None before any data)."""
        if self._n == 0:
            return None
        c2, c1 = self._theta
        p11, p12, p22 = self._P
        scale = c1 + c2
        if not scale > 0.0:
            return None
        var_scale = p11 + 2.0 * p12 + p22
        # fac = c2 / (c1 + c2): gradient (c1, -c2) / scale^2
        g1, g2 = c1 / scale**2, -c2 / scale**2
        var_fac = g1 * g1 * p11 + 2.0 * g1 * g2 * p12 + g2 * g2 * p22
        f2, f1, _y = self._op
        pred = c2 * f2 + c1 * f1
        var_pred = f2 * f2 * p11 + 2.0 * f2 * f1 * p12 + f1 * f1 * p22
        hover_sigma = math.sqrt(max(var_pred, 0.0)) / pred if pred > 0.0 else math.inf
        res = self._residual()
        fac = c2 / scale
        if not 0.0 <= fac <= 1.0:
            # outside the family rotor_map can apply: the nearest shape, scaled to the same thrust at the
            # operating point (the direction the data determine)
            fac = min(1.0, max(0.0, fac))
            den = fac * f2 + (1.0 - fac) * f1
            if den > 0.0 and pred > 0.0:
                scale = pred / den
        return ThrustModelFit(scale=scale, fac=fac,
                              scale_sigma=math.sqrt(max(var_scale, 0.0)), fac_sigma=math.sqrt(max(var_fac, 0.0)),
                              hover_sigma=hover_sigma, residual_frac=res, data_s=self._data_s, n_samples=self._n)


def curve_mismatch(a_scale: float, a_fac: float, b_scale: float, b_fac: float, s_lo: float, s_hi: float) -> float:
    """Largest relative thrust difference of two curves on outputs ``[s_lo, s_hi]`` (both within (0, 1]).

    The difference of two curves of this family is a quadratic in ``s`` through the origin, and so is
    its ratio to ``b``'s thrust a monotonic function of ``s``: the ends of the interval suffice.
    """
    worst = 0.0
    for s in (s_lo, s_hi):
        tb = b_scale * rotor_map.rel_thrust(s, b_fac)
        if tb > 0.0:
            worst = max(worst, abs(a_scale * rotor_map.rel_thrust(s, a_fac) - tb) / tb)
    return worst
