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

All randomness from seeded ``numpy.random.Generator``s, drawn ahead (``NoiseSource``, ``sim.kernel.noise``).
The arithmetic of a sample and of an estimate is compiled (``sim.kernel.sensors``) and runs at the end of
each kernel block, which takes its draws from the sources; these classes hold the constants and the
sources.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.kernel import noise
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


class NoiseSource:
    """One generator's standard normal draws, drawn ahead into the array ``src`` the compiled kernel reads
    (``sim.kernel.noise``: a stream and a window of rows), in the generator's order."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self.src = np.zeros(noise.SOURCE_LEN)
        self.top_up()
        noise.refill_window(self.src)  # the first window is drawn at construction, before any other draw

    def top_up(self) -> None:
        """Fill the stream: its unread numbers move to the front, the generator's next ones follow them."""
        src = self.src
        r, e = int(src[noise.N_READ]), int(src[noise.N_END])
        left = e - r
        stream = src[noise.N_STREAM : noise.N_WINDOW]
        stream[:left] = stream[r:e].copy()
        stream[left:] = self._rng.standard_normal(noise.STREAM_LEN - left)
        src[noise.N_READ] = 0
        src[noise.N_END] = noise.STREAM_LEN

    def ensure(self, n: int) -> None:
        """At least ``n`` unread numbers in the stream."""
        if noise.available(self.src) < n:
            self.top_up()

    def take(self, n: int) -> np.ndarray:
        """The generator's next ``n`` numbers (a copy), as ``rng.standard_normal(n)`` would give them."""
        self.ensure(n)
        return noise.take(self.src, n).copy()

    def rows(self, k: int, out: np.ndarray) -> None:
        """The window's next ``k`` rows into ``out[:k]``."""
        self.ensure(noise.window_need(self.src, k))
        noise.window_rows(self.src, k, out)


class ImuModel:
    """Accumulates the kernel's per-step integrals and emits noisy averaged samples."""

    def __init__(self, profile: ImuProfile, rate_hz: float, physics_dt_s: float, rng: np.random.Generator):
        self.profile = profile
        self.steps_per_sample = max(1, round(1.0 / (rate_hz * physics_dt_s)))
        self.period_s = self.steps_per_sample * physics_dt_s
        self.rate_hz = 1.0 / self.period_s
        self.noise = NoiseSource(rng)  # rows of 4 per sample: accel noise, gyro noise, accel and gyro bias steps
        p = profile
        self.gyro_bias = self.noise.take(3) * p.gyro_turn_on_sigma
        self.accel_bias = self.noise.take(3) * p.accel_turn_on_sigma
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

    @property
    def pending_steps(self) -> int:
        """Physics steps already integrated into the sample under way."""
        return self._n

    def add_steps(self, n_steps: int) -> int:
        """``n_steps`` more steps have been integrated (by the kernel, which took every sample they completed);
        returns how many samples they completed."""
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
        # one generator: the attitude loop's noise straight from its stream, the estimate's rows from its window
        self.noise = NoiseSource(rng)

    def kernel_constants(self, S: np.ndarray) -> None:
        """This model's sigmas into the kernel's sensor block ``S`` (``sim.kernel.sensors.S_*``)."""
        K = sensors_kernel
        S[K.S_EST_POS] = self.pos_sigma_m
        S[K.S_EST_VEL] = self.vel_sigma_m_s
        S[K.S_EST_ATT_HALF] = self.att_sigma_rad / 2.0
        S[K.S_EST_RATE] = self.rate_sigma
        S[K.S_EST_ATT] = self.att_sigma_rad
