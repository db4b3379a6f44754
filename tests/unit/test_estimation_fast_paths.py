"""The estimators' per-sample fast paths give what the general paths give, bit for bit."""

from __future__ import annotations

import math

import numpy as np

from companion.config.vehicle import load_vehicle
from companion.core.estimation import EstimatorParams, HybridEstimator
from companion.core.estimation.params import GatingParams
from companion.core.frames import G_M_S2, euler_to_quat
from companion.core.samples import AttitudeSample, ImuSample, LocalPosition, MotorOutputs

QUAD = load_vehicle("paper-quad")


def _pair(fast: bool) -> tuple[HybridEstimator, HybridEstimator]:
    # the pipeline's pair: the user's estimator (drag on) leading the per-sample one (no drag, a wider gate)
    lead = HybridEstimator(QUAD, EstimatorParams(k_i_force_rad_s=3.0, k_i_torque_rad_s=12.0))
    raw = HybridEstimator(QUAD, EstimatorParams(k_i_force_rad_s=1e6, k_i_torque_rad_s=1e6, drag=False,
                                                warmup_s=0.0, gating=GatingParams(max_accel_m_s2=5e4)))
    assert lead.share_front_end(raw)
    if not fast:
        lead._fused = raw._fused = False  # both take StreamingEstimator.step_pair
    return lead, raw


def test_the_fused_pair_step_is_the_general_pair() -> None:
    # GIVEN two pipeline-like pairs on the same streams, one forced onto the general path, with gaps, stale and
    # rejected samples, impacts beyond the leader's gate only, late and duplicate inputs, a NaN
    rng = np.random.default_rng(5)
    fast, slow = _pair(True), _pair(False)
    assert fast[0]._fused and fast[1]._fused
    t = 0.0
    taken = 0
    for k in range(4000):
        dt = float(rng.choice([4e-3] * 12 + [1e-3, 0.0, 0.2]))
        t += dt
        q = euler_to_quat(*rng.normal(0.0, 0.1, 3))
        outs = tuple(float(x) for x in np.clip(QUAD.hover_thrust_norm + rng.normal(0, 0.05, 4), 0, 1))
        t_in = t + float(rng.choice([0.0, 0.0, 0.0, -dt, -0.5 * dt, 1e-3]))
        samples: list[object] = []
        if rng.random() < 0.9:
            samples.append(AttitudeSample(t_in, tuple(q)))  # type: ignore[arg-type]
        if rng.random() < 0.9:
            samples.append(MotorOutputs(t_in, outs))
        if k % 3 == 0:
            samples.append(LocalPosition(t, (0.0, 0.0, -1.0), tuple(rng.normal(0, 0.5, 3))))  # type: ignore[arg-type]
        acc = rng.normal(0.0, 0.3, 3) + np.array([0.0, 0.0, -G_M_S2])
        if rng.random() < 0.01:
            acc[0] += 3000.0  # an impact: inside the per-sample gate only (the pair parts)
        if rng.random() < 0.002:
            acc[1] = math.nan
        imu = ImuSample(t, tuple(float(x) for x in acc), tuple(float(x) for x in rng.normal(0.0, 0.05, 3)))
        outs_pair = []
        for lead, raw in (fast, slow):
            if k == 2000:  # after a reset both are paired again (as Pipeline.reset does)
                lead.reset()
                raw.reset()
                assert lead.share_front_end(raw)
            for smp in samples:
                lead.push(smp, raw)  # type: ignore[arg-type]
            outs_pair.append(lead.step_pair(imu, raw))
        # WHEN both pairs step THEN the same estimates (bit for bit) or the same rejections
        assert outs_pair[0] == outs_pair[1], k
        assert fast[0].last_reject is slow[0].last_reject and fast[1].last_reject is slow[1].last_reject
        taken += outs_pair[0][1] is not None
    for a, b in zip(fast, slow):
        assert a.stats == b.stats
    assert taken > 2500 and fast[0].stats.resets > 20
