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
from scipy.signal import lfilter

from companion.core.frames import FloatArray

_SPAN = 500.0  # max accumulated decay K*t inside one vectorised chunk (e^500 ~ 1e217: no overflow)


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


def linear_recurrence(
    decay: FloatArray,
    b: FloatArray,
    x0: FloatArray,
    a: FloatArray | None = None,
    span_decay: FloatArray | None = None,
    out: FloatArray | None = None,
) -> FloatArray:
    """``x_k = a_k x_{k-1} + b_k`` with ``a_k = exp(-decay_k)``, vectorised; ``x_{-1} = x0``.

    ``decay`` (N,) or (N, d), >= 0; ``b`` (N, d); ``x0`` (d,) -> (N, d). ``a`` may
    be passed precomputed (broadcastable to ``b``; ``decay`` is then only used
    when ``span_decay`` is not given), ``span_decay`` (N,) an upper bound of
    every column's decay (default: the row maximum), ``out`` an (N, d) array to
    write into. Solved in chunks by prefix products: inside a chunk [f, l),
    ``P_k = prod_{i=f+1..k} a_i`` and ``x_k = P_k (x_f + sum_{i=f+1..k} b_i / P_i)``.
    The rounding error stays ~eps relative to ``|x| / alpha``; a chunk ends
    before its accumulated decay exceeds _SPAN so that ``P`` never underflows.
    """
    n = b.shape[0]
    res = np.empty(b.shape) if out is None else out
    if n == 0:
        return res
    dec = decay if decay.ndim == 2 else decay[:, None]
    av = np.exp(-dec) if a is None else (a if a.ndim == 2 else a[:, None])
    av = np.broadcast_to(av, b.shape)
    # cumulative max-over-columns decay bounds every column's decay inside a chunk
    if span_decay is not None:
        span = np.cumsum(span_decay)
    elif dec.shape[1] > 1:
        span = np.cumsum(dec.max(axis=1))
    else:
        span = np.cumsum(dec[:, 0])
    x_prev = np.asarray(x0, dtype=float)
    f = 0
    while f < n:
        last = max(int(np.searchsorted(span, span[f] + _SPAN, side="right")), f + 1)  # exclusive end
        seg = res[f:last]
        seg[0] = av[f] * x_prev + b[f]
        if last - f > 1:
            P = np.cumprod(av[f + 1 : last], axis=0)
            tail = seg[1:]
            np.divide(b[f + 1 : last], P, out=tail)
            np.cumsum(tail, axis=0, out=tail)
            tail += seg[0]
            tail *= P
        x_prev = seg[-1]
        f = last
    return res


def _uniform(dt_s: FloatArray) -> bool:
    """All periods equal to within rounding (timestamps k*dt differ in their last bits)."""
    return bool(dt_s.size and float(dt_s.max() - dt_s.min()) <= 1e-12 * float(dt_s.max()))


def lowpass_batch(k_rad_s: float, dt_s: FloatArray, u: FloatArray, x0: FloatArray) -> FloatArray:
    """Exact first-order low-pass of ``u`` (N, d) held over each ``dt_s`` (N,); state before: ``x0``."""
    if _uniform(dt_s):  # one coefficient: scipy's C filter (the last-bit spread of dt changes ~1e-16)
        alpha = -math.expm1(-k_rad_s * float(dt_s.mean()))
        y, _ = lfilter(
            [alpha], [1.0, alpha - 1.0], u, axis=0, zi=((1.0 - alpha) * np.asarray(x0, dtype=float))[None, :]
        )
        return np.asarray(y)
    decay = k_rad_s * dt_s
    alpha_v = -np.expm1(-decay)
    return linear_recurrence(decay, alpha_v[:, None] * u, x0, 1.0 - alpha_v)
