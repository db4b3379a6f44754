"""Wind: a constant mean plus Dryden turbulence (MIL-F-8785C forms).

Longitudinal gust (along the mean wind), lateral and vertical gusts are white
noise shaped by the Dryden filters

    H_u(s) = sigma sqrt(2 L / (pi V)) / (1 + (L/V) s)
    H_v(s) = H_w(s) = sigma sqrt(L / (pi V)) (1 + sqrt(3) (L/V) s) / (1 + (L/V) s)^2

with V the mean wind speed (at least 1 m/s, for a hovering vehicle), each
discretised exactly (zero-order hold) at the wind update rate.
"""

from __future__ import annotations

import math

import numpy as np

from sim.scenario import GustModel, Wind


class WindModel:
    def __init__(self, spec: Wind, dt_s: float, rng: np.random.Generator) -> None:
        self.mean_ned = np.array(spec.mean_ned_m_s, dtype=float)
        self.enabled = spec.gust_model is GustModel.DRYDEN and spec.gust_sigma_m_s > 0
        self.gust_ned = np.zeros(3)
        self.dt_s = dt_s
        self._rng = rng
        if not self.enabled:
            return
        V = max(1.0, float(np.linalg.norm(self.mean_ned)))
        L = spec.gust_length_m
        s = spec.gust_sigma_m_s
        tau = L / V
        num_u = [s * math.sqrt(2 * L / (math.pi * V))]
        den_u = [tau, 1.0]
        k = s * math.sqrt(L / (math.pi * V))
        num_v = [k * math.sqrt(3) * tau, k]
        den_v = [tau * tau, 2 * tau, 1.0]
        # scipy.signal costs ~1 s to import: only when there are gusts (the simulator starts faster)
        from scipy.signal import cont2discrete, tf2ss

        self._sys = []
        for num, den in ((num_u, den_u), (num_v, den_v), (num_v, den_v)):
            A, B, C, D = tf2ss(num, den)
            Ad, Bd, Cd, Dd, _ = cont2discrete((A, B, C, D), dt_s, method="zoh")
            self._sys.append((Ad, Bd[:, 0], Cd[0], float(Dd[0, 0]), np.zeros(Ad.shape[0])))
        # wind axes: u along the horizontal mean wind (north if calm), v to its right, w down
        h = self.mean_ned[:2]
        u = np.array([h[0], h[1], 0.0]) / np.linalg.norm(h) if np.linalg.norm(h) > 1e-6 else np.array([1.0, 0, 0])
        self._axes = np.stack([u, np.cross([0.0, 0.0, 1.0], u), np.array([0.0, 0.0, 1.0])], axis=1)
        # the Dryden forms are driven by white noise of power spectral density pi (variance pi/dt when sampled)
        self._noise_scale = math.sqrt(math.pi / dt_s)

    def update(self) -> np.ndarray:
        """Advance one wind step; returns the wind velocity, NED (m/s)."""
        if not self.enabled:
            return self.mean_ned
        w = self._rng.standard_normal(3) * self._noise_scale
        g = np.empty(3)
        for i, (Ad, Bd, Cd, Dd, x) in enumerate(self._sys):
            g[i] = Cd @ x + Dd * w[i]
            x[:] = Ad @ x + Bd * w[i]
        self.gust_ned = self._axes @ g
        return self.mean_ned + self.gust_ned
