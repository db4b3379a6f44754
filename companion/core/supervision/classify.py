"""Surface classification from the collision force pulse (beyond the paper's scope, its Section V-b).

A Hunt-Crossley impact of effective mass ``m`` at approach speed ``v`` against
stiffness ``k`` lasts ``t_c = 3.22 (m / k)^(2/5) v^(-1/5)`` (Hertz), so the
pulse's duration and the approach speed give a stiffness estimate
``k = m (3.22 / (t_c v^0.2))^2.5``; its impulse against the approach speed gives
the restitution ``e = J / (m v) - 1`` (lossy surfaces rebound less). The pulse
is seen through the IMU's per-sample means, so durations shorter than about one
sample are only bounded from above: such pulses are rigid.

Decision (log-stiffness thresholds between the material families, a restitution
tie-break where the duration is ambiguous at low IMU rates):
rigid ``k >= 3e7``, soft ``k < 2e5``, compliant between.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from companion.core.supervision.events import SurfaceClass

RIGID_MIN_K = 3.0e7  # N/m^1.5: wood, polycarbonate, steel are >= 2e8; foam ~1.5e6
SOFT_MAX_K = 2.0e5  # soft tissue ~2e4


@dataclass(frozen=True, slots=True)
class PulseFeatures:
    duration_s: float  # estimated contact time
    impulse_n_s: float
    peak_n: float  # largest per-sample mean force
    n_samples: int
    stiffness_n_m15: float  # nan without an approach speed
    restitution: float  # nan without an approach speed


def pulse_features(force_n: Sequence[float], dt_s: float, mass_kg: float, approach_speed_m_s: float) -> PulseFeatures:
    """Features of a pulse given as per-sample mean normal forces (N) at period ``dt_s``."""
    peak = max(force_n) if force_n else 0.0
    impulse = sum(max(0.0, f) for f in force_n) * dt_s
    n = len(force_n)
    if peak <= 0.0 or impulse <= 0.0:
        return PulseFeatures(0.0, 0.0, 0.0, n, math.nan, math.nan)
    # duration: the impulse spread over the peak level gives the width of an equivalent box; a half-sine
    # pulse of duration T has impulse 2/pi T peak, so T = (pi/2) J / peak. Per-sample means flatten the
    # peak of short pulses, so the estimate is an upper bound for pulses shorter than ~2 samples.
    width = impulse / peak
    duration = max(0.0, (math.pi / 2.0) * width - (dt_s if width > 1.5 * dt_s else 0.0))
    if n <= 2 or width <= 1.5 * dt_s:
        duration = min(duration, dt_s)  # within about one sample: only bounded
    stiffness = math.nan
    restitution = math.nan
    v = approach_speed_m_s
    if math.isfinite(v) and v > 0.05:
        restitution = max(0.0, min(1.0, impulse / (mass_kg * v) - 1.0))
        m_eff = mass_kg
        if duration > 0:
            stiffness = m_eff * (3.22 / (duration * v**0.2)) ** 2.5
        else:
            stiffness = math.inf
    return PulseFeatures(duration, impulse, peak, n, stiffness, restitution)


def classify(features: PulseFeatures, dt_s: float) -> SurfaceClass:
    k = features.stiffness_n_m15
    if features.impulse_n_s <= 0.0:
        return SurfaceClass.UNKNOWN
    if not math.isfinite(k):
        if math.isinf(k):
            return SurfaceClass.RIGID
        # no approach speed: duration alone
        if features.duration_s <= 1.5 * dt_s and features.duration_s < 0.004:
            return SurfaceClass.RIGID
        return SurfaceClass.SOFT if features.duration_s > 0.025 else SurfaceClass.COMPLIANT
    if features.duration_s <= dt_s and dt_s > 0.002:
        # shorter than one sample at a low IMU rate: the stiffness is only a lower bound; a lossy
        # rebound (foam) still tells a compliant surface from a rigid one
        if math.isfinite(features.restitution) and features.restitution < 0.35:
            return SurfaceClass.COMPLIANT
        return SurfaceClass.RIGID
    if k >= RIGID_MIN_K:
        return SurfaceClass.RIGID
    if k < SOFT_MAX_K:
        return SurfaceClass.SOFT
    return SurfaceClass.COMPLIANT
