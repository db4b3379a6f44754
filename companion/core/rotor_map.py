"""The rotor output map, defined once: normalised output <-> rotor speed <-> thrust.

PX4's thrust model (parameter THR_MDL_FAC, documented as "thrust = (1 - factor) PWM +
factor PWM^2" with the output normalised to 0..1): a normalised output ``s`` gives the
relative thrust

    rel(s) = fac s^2 + (1 - fac) s          (rel in 0..1 of the rotor's maximum thrust)

and, as thrust is ``k_f Omega^2``, the rotor speed ``Omega = Omega_max sqrt(rel(s))``.
``fac = 0``: thrust linear in the output; ``fac = 1``: speed linear in the output.
Any positive output spins at least at the idle speed ``Omega_min``; 0 or below (what a
disarmed autopilot reports) is a stopped rotor.

Plain float arithmetic and ``math`` only (no numpy, no numba): one definition serves the
vehicle model (``VehicleParams``), the estimators' input models (streaming and batch) and
the simulator (which reports its rotor speeds as outputs through :func:`output_from_omega`;
its compiled kernel works in rotor speeds and never needs the map). :func:`rel_thrust` is
pure arithmetic, so it also takes numpy arrays (the batch estimators). The test of this map
is against the documented curve, not against another copy of it
(tests/unit/test_rotor_map.py).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import TYPE_CHECKING, overload

if TYPE_CHECKING:
    from companion.core.frames import FloatArray


@overload
def rel_thrust(s: float, fac: float) -> float: ...
@overload
def rel_thrust(s: FloatArray, fac: float) -> FloatArray: ...
def rel_thrust(s: float | FloatArray, fac: float) -> float | FloatArray:
    """Relative thrust (0..1) of a normalised output ``s`` already clipped to [0, 1]."""
    return fac * s * s + (1.0 - fac) * s


def output_from_rel_thrust(rel: float, fac: float) -> float:
    """Inverse of :func:`rel_thrust` on [0, 1] (``rel`` is clipped): the positive root."""
    if rel < 0.0:
        rel = 0.0
    elif rel > 1.0:
        rel = 1.0
    if fac < 1e-9:
        return rel
    # fac s^2 + (1 - fac) s - rel = 0
    return (-(1.0 - fac) + math.sqrt((1.0 - fac) ** 2 + 4.0 * fac * rel)) / (2.0 * fac)


def omega_from_output(s: float, fac: float, omega_min_rad_s: float, omega_max_rad_s: float) -> float:
    """Steady rotor speed (rad/s) of a normalised output: 0 (or less, or NaN) stops the rotor;
    above 1 saturates; any positive output spins at least at ``omega_min_rad_s``."""
    if not s > 0.0:
        return 0.0
    if s > 1.0:
        s = 1.0
    omega = omega_max_rad_s * math.sqrt(rel_thrust(s, fac))
    return omega if omega > omega_min_rad_s else omega_min_rad_s


def omegas_from_outputs(outputs: Iterable[float], fac: float, omega_min_rad_s: float,
                        omega_max_rad_s: float) -> tuple[float, ...]:
    """:func:`omega_from_output` of each output (the per-sample push path: the loop and ``rel_thrust``
    inlined; tests/unit/test_rotor_map.py checks it against PX4's curve as it does the scalar form)."""
    g = 1.0 - fac
    sqrt = math.sqrt
    out = []
    for s in outputs:
        if not s > 0.0:
            out.append(0.0)  # stopped
            continue
        if s > 1.0:
            s = 1.0
        omega = omega_max_rad_s * sqrt(fac * s * s + g * s)
        out.append(omega if omega > omega_min_rad_s else omega_min_rad_s)
    return tuple(out)


def output_from_omega(omega_rad_s: float, fac: float, omega_max_rad_s: float) -> float:
    """Normalised output (0..1) that holds a rotor at ``omega_rad_s`` (idle floor not inverted)."""
    r = omega_rad_s / omega_max_rad_s
    return output_from_rel_thrust(r * r, fac)
