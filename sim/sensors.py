"""IMU and state-estimate models.

The IMU integrates specific force and body rate over each sample interval (a
delta-velocity / delta-angle sensor, so a 1 ms impact between two 4 ms samples
is not missed) and reports their averages, plus noise: white noise with per-
sample sigma = density * sqrt(rate), a bias random walk, and a turn-on bias drawn
once. The sample is stamped at the end of its interval (a group delay of half
an interval, as a real ODR-averaged IMU has).

The autopilot's state estimate (attitude, rates, position, velocity) is the
truth plus white noise of the profile's size; the simulated autopilot flies on
it and the MAVLink endpoint reports it.

All randomness from one seeded ``numpy.random.Generator``, drawn in blocks. The arithmetic of a sample
and of an estimate is compiled (``sim.kernel.sensors``) and runs at the end of each kernel block; these
classes hold the constants and serve the draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.kernel import sensors as sensors_kernel
from sim.scenario import Estimate, ImuProfileName


@dataclass(frozen=True, slots=True)
class ImuProfile:
    name: str
    gyro_noise_density: float  # rad/s/sqrt(Hz)
    accel_noise_density: float  # m/s^2/sqrt(Hz)
    gyro_bias_rw: float  # rad/s/sqrt(s)
    accel_bias_rw: float  # m/s^2/sqrt(s)
    gyro_turn_on_sigma: float  # rad/s
    accel_turn_on_sigma: float  # m/s^2
    gyro_vibration_sigma: float = 0.0  # rad/s per sample, broadband vibration when motors spin
    accel_vibration_sigma: float = 0.0  # m/s^2 per sample
    attitude_noise_deg: float = 0.0
    position_noise_m: float = 0.0
    velocity_noise_m_s: float = 0.0


DEG = math.pi / 180.0
IMU_PROFILES: dict[ImuProfileName, ImuProfile] = {
    ImuProfileName.IDEAL: ImuProfile("ideal", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    # TDK ICM-42688-P datasheet: 2.8 mdps/sqrt(Hz), 70 ug/sqrt(Hz). Residual turn-on
    # biases after the autopilot's calibration; bias instability from the datasheet's order.
    ImuProfileName.ICM42688: ImuProfile(
        "icm42688",
        gyro_noise_density=2.8e-3 * DEG,
        accel_noise_density=70e-6 * 9.80665,
        gyro_bias_rw=1.0e-5,
        accel_bias_rw=1.0e-4,
        gyro_turn_on_sigma=0.05 * DEG,
        accel_turn_on_sigma=0.01,
        attitude_noise_deg=0.05,
        position_noise_m=0.01,
        velocity_noise_m_s=0.02,
    ),
    # An older MEMS part (MPU-6000 densities) on a vibrating frame.
    ImuProfileName.NOISY: ImuProfile(
        "noisy",
        gyro_noise_density=5e-3 * DEG,
        accel_noise_density=400e-6 * 9.80665,
        gyro_bias_rw=5.0e-5,
        accel_bias_rw=5.0e-4,
        gyro_turn_on_sigma=0.2 * DEG,
        accel_turn_on_sigma=0.05,
        gyro_vibration_sigma=0.02,
        accel_vibration_sigma=0.3,
        attitude_noise_deg=0.2,
        position_noise_m=0.03,
        velocity_noise_m_s=0.05,
    ),
}


_NO_NOISE4 = np.zeros((4, 3))
_NO_ROWS = np.zeros((0, 3))
_ROWS_OF_PLAN = [bin(p).count("1") for p in range(16)]  # rows of noise an estimate's draw plan takes


class NoiseBlock:
    """Standard normal draws served one 3-vector at a time from pre-drawn blocks."""

    def __init__(self, rng: np.random.Generator, block: int = 4096) -> None:
        self._rng = rng
        self._block = block
        self._buf = rng.standard_normal((block, 3))
        self._i = 0

    def next3(self) -> np.ndarray:
        if self._i >= self._block:
            self._buf = self._rng.standard_normal((self._block, 3))
            self._i = 0
        v = self._buf[self._i]
        self._i += 1
        return v

    def available(self) -> int:
        """Rows left before the next draw from the generator."""
        return self._block - self._i

    def next_rows(self, k: int) -> np.ndarray:
        """The next ``k`` 3-vectors as rows, the same draws as ``k`` calls of :meth:`next3`."""
        i = self._i
        if i + k <= self._block:
            self._i = i + k
            return self._buf[i : i + k]
        return np.stack([self.next3() for _ in range(k)])


class ImuModel:
    """Accumulates the kernel's per-step integrals and emits noisy averaged samples."""

    def __init__(self, profile: ImuProfile, rate_hz: float, physics_dt_s: float, rng: np.random.Generator):
        self.profile = profile
        self.steps_per_sample = max(1, round(1.0 / (rate_hz * physics_dt_s)))
        self.period_s = self.steps_per_sample * physics_dt_s
        self.rate_hz = 1.0 / self.period_s
        self._noise = NoiseBlock(rng)
        p = profile
        self.gyro_bias = rng.standard_normal(3) * p.gyro_turn_on_sigma
        self.accel_bias = rng.standard_normal(3) * p.accel_turn_on_sigma
        self._sig_g = p.gyro_noise_density * math.sqrt(self.rate_hz)
        self._sig_a = p.accel_noise_density * math.sqrt(self.rate_hz)
        self._rw_g = p.gyro_bias_rw * math.sqrt(self.period_s)
        self._rw_a = p.accel_bias_rw * math.sqrt(self.period_s)
        # per-sample sigmas of (accel x3, gyro x3), with the motors still and spinning (vibration added)
        self._sig_still = np.repeat([self._sig_a, self._sig_g], 3)
        self._sig_spinning = np.repeat([math.hypot(self._sig_a, p.accel_vibration_sigma),
                                        math.hypot(self._sig_g, p.gyro_vibration_sigma)], 3)
        self._noisy = any(
            x > 0
            for x in (p.gyro_noise_density, p.accel_noise_density, p.gyro_bias_rw, p.accel_bias_rw,
                      p.gyro_turn_on_sigma, p.accel_turn_on_sigma, p.gyro_vibration_sigma,
                      p.accel_vibration_sigma)
        )
        self.acc6 = np.zeros(6)  # integrals of specific force (0:3) and body rate (3:6) over the sample so far
        self._n = 0

    @property
    def noisy(self) -> bool:
        return self._noisy

    def use_buffers(self, acc6: np.ndarray, gyro_bias: np.ndarray, accel_bias: np.ndarray) -> None:
        """Keep the sample accumulator and the biases in the given arrays (views of the simulator's packed
        kernel state, where the kernel integrates, takes the sample and walks the biases), starting from their
        current values."""
        acc6[:] = self.acc6
        gyro_bias[:] = self.gyro_bias
        accel_bias[:] = self.accel_bias
        self.acc6 = acc6
        self.gyro_bias = gyro_bias
        self.accel_bias = accel_bias

    def kernel_constants(self, S: np.ndarray) -> None:
        """This model's constants into the kernel's sensor block ``S`` (``sim.kernel.sensors.S_*``)."""
        K = sensors_kernel
        S[K.S_IMU_PERIOD] = self.period_s
        S[K.S_IMU_NOISY] = 1.0 if self._noisy else 0.0
        S[K.S_IMU_RW_A] = self._rw_a
        S[K.S_IMU_RW_G] = self._rw_g
        S[K.S_IMU_SIG_STILL : K.S_IMU_SIG_STILL + 6] = self._sig_still
        S[K.S_IMU_SIG_SPIN : K.S_IMU_SIG_SPIN + 6] = self._sig_spinning

    def completes_with(self, n_steps: int) -> bool:
        """Does the sample under way complete after ``n_steps`` more physics steps?"""
        return self._n + n_steps >= self.steps_per_sample

    def noise_rows(self, samples: int = 1) -> np.ndarray:
        """The draws of ``samples`` samples, four rows each: accel noise, gyro noise, accel bias step, gyro
        bias step (zeros and no draw for a noiseless profile)."""
        if not self._noisy:
            return _NO_NOISE4 if samples == 1 else np.zeros((4 * samples, 3))
        return self._noise.next_rows(4 * samples)

    @property
    def pending_steps(self) -> int:
        """Physics steps already integrated into the sample under way."""
        return self._n

    def add_steps(self, n_steps: int) -> int:
        """``n_steps`` more steps have been integrated (by the kernel, which took every sample they completed,
        see :meth:`completes_with`); returns how many samples they completed."""
        done, self._n = divmod(self._n + n_steps, self.steps_per_sample)
        return done


class EstimateModel:
    """The autopilot's estimate: truth plus white noise (attitude as a small random rotation)."""

    def __init__(self, profile: ImuProfile, override: Estimate, physics_dt_s: float, rng: np.random.Generator):
        att = override.attitude_noise_deg if override.attitude_noise_deg is not None else profile.attitude_noise_deg
        pos = override.position_noise_m if override.position_noise_m is not None else profile.position_noise_m
        vel = override.velocity_noise_m_s if override.velocity_noise_m_s is not None else profile.velocity_noise_m_s
        self.att_sigma_rad = att * DEG
        self.pos_sigma_m = pos
        self.vel_sigma_m_s = vel
        # the rate loop sees the gyro at the physics rate
        self.rate_sigma = profile.gyro_noise_density * math.sqrt(1.0 / physics_dt_s)
        self._noise = NoiseBlock(rng)
        self._rng = rng
        self._zero = np.zeros((32, 3))
        # the estimate's draw plan is fixed unless the rates draw only because of a gyro bias that may appear
        bias_may_change = profile.gyro_turn_on_sigma > 0.0 or profile.gyro_bias_rw > 0.0
        self._fixed_plan = self._plan(np.zeros(3)) if self.rate_sigma != 0.0 or not bias_may_change else -1

    def att_noise_block(self, n: int) -> np.ndarray:
        """Small-rotation vectors (rad) for the attitude loop's estimate at each of ``n`` steps."""
        if self.att_sigma_rad == 0.0:
            return self._zeros(n)
        return self._rng.standard_normal((n, 3)) * self.att_sigma_rad

    def rate_noise_block(self, n: int) -> np.ndarray:
        """Rate noise (rad/s) the attitude loop sees at each of ``n`` steps (bias added in the kernel)."""
        if self.rate_sigma == 0.0:
            return self._zeros(n)
        return self._rng.standard_normal((n, 3)) * self.rate_sigma

    def noise_blocks(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``att_noise_block(n), rate_noise_block(n)`` (the same draws, in one call when both are noisy)."""
        if self.att_sigma_rad != 0.0 and self.rate_sigma != 0.0:
            z = self._rng.standard_normal((2 * n, 3))
            return z[:n] * self.att_sigma_rad, z[n:] * self.rate_sigma
        return self.att_noise_block(n), self.rate_noise_block(n)

    def kernel_constants(self, S: np.ndarray) -> None:
        """This model's sigmas into the kernel's sensor block ``S`` (``sim.kernel.sensors.S_*``)."""
        K = sensors_kernel
        S[K.S_EST_POS] = self.pos_sigma_m
        S[K.S_EST_VEL] = self.vel_sigma_m_s
        S[K.S_EST_ATT_HALF] = self.att_sigma_rad / 2.0
        S[K.S_EST_RATE] = self.rate_sigma

    @property
    def plan_is_fixed(self) -> bool:
        """Is the draw plan the same for every estimate of the run?"""
        return self._fixed_plan >= 0

    def plan(self, gyro_bias: np.ndarray) -> int:
        """Which parts of the next estimate take a row of noise (``sim.kernel.sensors.EST_*``): those with a
        nonzero sigma; the rates also when the gyro has a bias (which they then carry)."""
        return self._fixed_plan if self._fixed_plan >= 0 else self._plan(gyro_bias)

    def _plan(self, gyro_bias: np.ndarray) -> int:
        K = sensors_kernel
        plan = K.EST_POS if self.pos_sigma_m != 0.0 else 0
        if self.vel_sigma_m_s != 0.0:
            plan |= K.EST_VEL
        if self.att_sigma_rad != 0.0:
            plan |= K.EST_ATT
        if self.rate_sigma != 0.0 or gyro_bias.any():
            plan |= K.EST_RATES
        return plan

    def draws_for_blocks(self, blocks: list[int], plan: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The attitude loop's noise (stacked) and the estimates' rows (``plan``'s rows per block) for
        consecutive blocks of ``blocks`` steps: the same draws as :meth:`noise_blocks` then :meth:`noise_rows`
        block after block (in one generator call when that gives the same numbers)."""
        k = _ROWS_OF_PLAN[plan]
        rows = k * len(blocks)
        if self.att_sigma_rad == 0.0 and self.rate_sigma == 0.0:  # no direct draws: nothing to interleave
            n = sum(blocks)
            return self._zeros(n)[:n], self._zeros(n)[:n], self._noise.next_rows(rows) if rows else _NO_ROWS
        if (self.att_sigma_rad != 0.0 and self.rate_sigma != 0.0 and self._noise.available() >= rows
                and all(b == 1 for b in blocks)):
            # one step per block, no refill of the estimate's rows in between: the stream is att, rate, att, ...
            z = self._rng.standard_normal((2 * len(blocks), 3))
            return z[0::2] * self.att_sigma_rad, z[1::2] * self.rate_sigma, (
                self._noise.next_rows(rows) if rows else _NO_ROWS)
        atts, rates, ests = [], [], []
        for nb in blocks:
            a, r = self.noise_blocks(nb)
            atts.append(a[:nb])
            rates.append(r[:nb])
            ests.append(self.noise_rows(plan))
        return np.concatenate(atts), np.concatenate(rates), np.concatenate(ests)

    def noise_rows(self, plan: int) -> np.ndarray:
        """The draws of one estimate with this plan, one row per part that takes noise, in X's order."""
        k = _ROWS_OF_PLAN[plan]
        return self._noise.next_rows(k) if k else _NO_ROWS

    def _zeros(self, n: int) -> np.ndarray:
        if self._zero.shape[0] < n:
            self._zero = np.zeros((n, 3))
        return self._zero
