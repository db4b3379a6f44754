"""Exact discretisations shared by the streaming and the batch forms.

First-order low-pass ``x' = K (u - x)`` with ``u`` constant over a sample
interval ``dt``:  ``x_k = x_{k-1} + alpha (u_k - x_{k-1})``,
``alpha = 1 - exp(-K dt)``. Exact at the sample instants for any ``dt`` and
stable for every ``K dt > 0`` (forward Euler, ``alpha = K dt``, diverges for
``K dt > 2``).

Motor lag ``Omega' = (Omega_cmd - Omega) / tau`` with ``tau = tau_up`` while
spinning up and ``tau_down`` while spinning down: over a piece of constant
command the speed is ``Omega_cmd + d e^{-s/tau}`` (``d = Omega_0 - Omega_cmd``,
monotonic, so one ``tau`` holds for the whole piece) and its square integrates
in closed form:

    int_0^h Omega^2 ds = Omega_cmd^2 h + 2 Omega_cmd d tau (1 - e) + d^2 tau/2 (1 - e^2),  e = e^{-h/tau}
"""

from __future__ import annotations

import math

import numpy as np

from companion.core.frames import FloatArray

_SPAN = 200.0  # max accumulated decay K*t inside one vectorised chunk (e^200 ~ 1e87, far from overflow)


def lowpass_alpha(k_rad_s: float, dt_s: float) -> float:
    """``1 - exp(-K dt)`` (via expm1, accurate for small ``K dt``)."""
    return -math.expm1(-k_rad_s * dt_s)


def lag_piece(omega0: float, omega_cmd: float, h_s: float, tau_up_s: float, tau_down_s: float) -> tuple[float, float]:
    """``(int Omega^2 ds over h_s, Omega at the end)`` of the first-order motor model."""
    if h_s <= 0.0:
        return 0.0, omega0
    d = omega0 - omega_cmd
    tau = tau_up_s if d < 0.0 else tau_down_s  # below the command: spinning up
    if tau <= 0.0 or d == 0.0:
        return omega_cmd * omega_cmd * h_s, omega_cmd
    q = -math.expm1(-h_s / tau)  # 1 - e
    e = 1.0 - q
    u_int = omega_cmd * omega_cmd * h_s + 2.0 * omega_cmd * d * tau * q + 0.5 * d * d * tau * q * (1.0 + e)
    return u_int, omega_cmd + d * e


# ---------------------------------------------------------------- vectorised


def linear_recurrence(decay: FloatArray, b: FloatArray, x0: FloatArray) -> FloatArray:
    """``x_k = exp(-decay_k) x_{k-1} + b_k`` for all k, vectorised; ``x_{-1} = x0``.

    ``decay`` (N,) or (N, d), >= 0; ``b`` (N, d); ``x0`` (d,) -> (N, d). Solved in
    chunks by prefix sums: inside a chunk starting at f, with
    ``c_k = sum_{i<=k} decay_i``,
    ``x_k = e^{-(c_k - c_f)} (e^{-decay_f} x_{f-1} + sum_{i=f..k} b_i e^{c_i - c_f})``.
    The rounding error stays ~eps relative to ``|x| / alpha``; the chunk span
    only guards against overflow.
    """
    n = b.shape[0]
    out = np.empty(b.shape)
    if n == 0:
        return out
    dec = decay if decay.ndim == 2 else decay[:, None]
    c = np.cumsum(dec, axis=0)
    span = c.sum(axis=1) if c.shape[1] > 1 else c[:, 0]  # bounds every column's growth in a chunk
    x_prev = np.asarray(x0, dtype=float)
    f = 0
    while f < n:
        last = max(int(np.searchsorted(span, span[f] + _SPAN, side="right")), f + 1)  # exclusive end
        grow = np.exp(c[f:last] - c[f])
        s = np.cumsum(b[f:last] * grow, axis=0)
        s += np.exp(-dec[f]) * x_prev
        out[f:last] = s / grow
        x_prev = out[last - 1]
        f = last
    return out


def lowpass_batch(k_rad_s: float, dt_s: FloatArray, u: FloatArray, x0: FloatArray) -> FloatArray:
    """Exact first-order low-pass of ``u`` (N, d) held over each ``dt_s`` (N,); state before: ``x0``."""
    decay = k_rad_s * dt_s
    alpha = -np.expm1(-decay)
    return linear_recurrence(decay, alpha[:, None] * u, x0)
