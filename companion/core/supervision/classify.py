"""Surface classification from the collision force pulse (beyond the paper's scope, its Section V-b).

A Hunt-Crossley impact of effective mass ``m`` at approach speed ``v`` against
stiffness ``k`` lasts ``t_c = 3.22 (m / k)^(2/5) v^(-1/5)`` (Hertz), so the
pulse's duration and the approach speed give a stiffness estimate
``k = m (3.22 / (t_c v^0.2))^2.5``; its impulse against the approach speed gives
the restitution ``e = J / (m v) - 1`` (lossy surfaces rebound less). The pulse
is seen through the IMU's per-sample means, so durations shorter than about one
sample are only bounded from above: such pulses are rigid.

The restitution also gives the Hunt-Crossley damping ``alpha`` exactly: with
``lambda = 1.5 alpha k`` the rebound speed satisfies ``F(-v_out) = F(v_in)``,
``F(v) = v/l - ln(1 + l v)/l^2``, ``l = 1.5 alpha`` (independent of ``k``).
Effective mass at the contact point along the normal:
``1/m_eff = 1/m + (r x n)^T I^-1 (r x n)``.

Decision: soft when the pulse lasts longer than 15 ms; otherwise, with an IMU
fast enough to resolve ~1 ms pulses (period <= 2 ms), rigid when ``k >= 3e7``
(wood, polycarbonate, steel ~2e8-8e8; foam ~1.5e6); with a slower IMU, whose
per-sample means blur a 1 ms and a 9 ms pulse alike, rigid when ``alpha < 0.5``
(rigid surfaces 0.15-0.3 s/m, foam ~0.9, tissue ~1.2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from scipy.optimize import brentq

from companion.core.supervision.events import SurfaceClass

RIGID_MIN_K = 3.0e7  # N/m^1.5: wood, polycarbonate, steel are >= 2e8; foam ~1.5e6
SOFT_MIN_DURATION_S = 0.015  # soft tissue ~50 ms (its long tail makes the estimate ~20 ms), foam ~9 ms
RIGID_MAX_ALPHA_S_M = 0.5
FAST_IMU_MAX_PERIOD_S = 0.002


def hc_restitution(alpha_s_m: float, v_in_m_s: float) -> float:
    """Exact Hunt-Crossley restitution for lambda = 1.5 alpha k."""
    lam = 1.5 * alpha_s_m
    if lam * v_in_m_s < 1e-9:
        return 1.0

    def F(v: float) -> float:
        return v / lam - math.log1p(lam * v) / lam**2

    target = F(v_in_m_s)
    hi = min(v_in_m_s, (1.0 - 1e-12) / lam)
    if F(-hi) < target:
        return hi / v_in_m_s
    return float(brentq(lambda u: F(-u) - target, 0.0, hi)) / v_in_m_s


def alpha_from_restitution(e: float, v_in_m_s: float) -> float:
    """Invert :func:`hc_restitution` for alpha (s/m); nan when e is out of (0, 1)."""
    lo, hi = 1e-6, 50.0
    if not v_in_m_s > 0.0 or not math.isfinite(e):
        return math.nan
    if e >= 1.0:
        return 0.0
    if e <= 0.0:
        return hi  # no rebound at all: as lossy as it gets
    if hc_restitution(hi, v_in_m_s) > e:
        return hi
    return float(brentq(lambda a: hc_restitution(a, v_in_m_s) - e, lo, hi))


@dataclass(frozen=True, slots=True)
class PulseFeatures:
    duration_s: float  # estimated contact time
    impulse_n_s: float
    peak_n: float  # largest per-sample mean force
    n_samples: int
    stiffness_n_m15: float  # nan without an approach speed
    restitution: float  # nan without an approach speed
    alpha_s_m: float  # Hunt-Crossley damping from the restitution (nan without an approach speed)


def pulse_features(force_n: Sequence[float], dt_s: float, mass_kg: float, approach_speed_m_s: float
                   ) -> PulseFeatures:
    """Features of a pulse given as per-sample mean normal forces (N) at period ``dt_s``.

    ``mass_kg`` is the effective mass at the contact point along the normal.
    """
    peak = max(force_n) if force_n else 0.0
    impulse = sum(max(0.0, f) for f in force_n) * dt_s
    n = len(force_n)
    if peak <= 0.0 or impulse <= 0.0:
        return PulseFeatures(0.0, 0.0, 0.0, n, math.nan, math.nan, math.nan)
    # duration: the impulse spread over the peak level gives the width of an equivalent box; a half-sine
    # pulse of duration T has impulse 2/pi T peak, so T = (pi/2) J / peak. Per-sample means flatten the
    # peak of short pulses, so the estimate is an upper bound for pulses shorter than ~2 samples.
    width = impulse / peak
    duration = max(0.0, (math.pi / 2.0) * width - (dt_s if width > 1.5 * dt_s else 0.0))
    if n <= 2 or width <= 1.5 * dt_s:
        duration = min(duration, dt_s)  # within about one sample: only bounded
    stiffness = math.nan
    restitution = math.nan
    alpha = math.nan
    v = approach_speed_m_s
    if math.isfinite(v) and v > 0.05:
        restitution = max(0.0, min(1.0, impulse / (mass_kg * v) - 1.0))
        alpha = alpha_from_restitution(restitution, v)
        m_eff = mass_kg
        if duration > 0:
            stiffness = m_eff * (3.22 / (duration * v**0.2)) ** 2.5
        else:
            stiffness = math.inf
    return PulseFeatures(duration, impulse, peak, n, stiffness, restitution, alpha)


def classify(features: PulseFeatures, dt_s: float) -> SurfaceClass:
    if features.impulse_n_s <= 0.0:
        return SurfaceClass.UNKNOWN
    if features.duration_s > SOFT_MIN_DURATION_S:
        return SurfaceClass.SOFT
    if dt_s <= FAST_IMU_MAX_PERIOD_S:
        k = features.stiffness_n_m15
        if math.isnan(k):  # no approach speed: duration alone
            return SurfaceClass.RIGID if features.duration_s <= 0.003 else SurfaceClass.COMPLIANT
        return SurfaceClass.RIGID if k >= RIGID_MIN_K else SurfaceClass.COMPLIANT
    a = features.alpha_s_m
    if math.isnan(a):
        return SurfaceClass.UNKNOWN
    return SurfaceClass.RIGID if a < RIGID_MAX_ALPHA_S_M else SurfaceClass.COMPLIANT
