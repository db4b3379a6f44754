"""Ground truth: the true state and external wrench at every physics step, and
one record per contact episode. This is what every accuracy claim is scored
against (docs/SCENARIOS.md, "Truth output").

The external wrench is everything that is not gravity, rotor thrust/torque or
the vehicle file's linear body drag evaluated on the ground velocity: contacts
(ground included), applied forces, and the unmodelled aerodynamics (the wind's
share of the drag, rotor drag). Forces and torques are averaged over each
physics step (impulse / dt), so a sub-millisecond impact keeps its impulse.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sim.kernel.contacts import E_IMPULSE, E_PB, E_PEAK, E_PN, E_SN, E_SP, E_T_LAST, E_T_START, E_VIMP

TRUTH_COLUMNS = [
    "t_s",
    "pos_ned_x", "pos_ned_y", "pos_ned_z",
    "vel_ned_x", "vel_ned_y", "vel_ned_z",
    "q_w", "q_x", "q_y", "q_z",
    "omega_b_x", "omega_b_y", "omega_b_z",
    "force_ext_ned_x", "force_ext_ned_y", "force_ext_ned_z",
    "torque_ext_b_x", "torque_ext_b_y", "torque_ext_b_z",
    "force_drag_ned_x", "force_drag_ned_y", "force_drag_ned_z",
]


class TruthRecorder:
    """Pre-allocated rows, grown in chunks; ``columns`` names each one."""

    def __init__(self, n_rotors: int, capacity: int = 10000) -> None:
        self.n_rotors = n_rotors
        self.columns = TRUTH_COLUMNS + [f"rotor_{i}_rad_s" for i in range(n_rotors)] + [
            f"rotor_{i}_cmd_rad_s" for i in range(n_rotors)]
        self._data = np.zeros((max(capacity, 16), len(self.columns)))
        self.n = 0

    def reserve(self, n: int) -> None:
        """Room for ``n`` more rows (the compiled kernel writes them in place)."""
        while self.n + n > self._data.shape[0]:
            self._data = np.concatenate([self._data, np.zeros_like(self._data)])

    def block(self, n: int) -> tuple[np.ndarray, int]:
        """The buffer the compiled kernel writes the next ``n`` rows into, and the index of the first of them;
        :meth:`commit` them once written."""
        self.reserve(n)
        return self._data, self.n

    def commit(self, n: int) -> None:
        """``n`` rows written after the last committed one (by the kernel, through :meth:`block`)."""
        self.n += n

    @property
    def data(self) -> np.ndarray:
        return self._data[: self.n]

    def column(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]

    def write_csv(self, path: Path) -> None:
        header = ",".join(self.columns)
        # fixed formatting so the same seed gives byte-identical files
        np.savetxt(path, self.data, delimiter=",", header=header, comments="", fmt="%.9g")


@dataclass(frozen=True, slots=True)
class ContactEpisode:
    obstacle: str
    t_start_s: float
    t_end_s: float
    point_b: tuple[float, float, float]
    point_ned: tuple[float, float, float]
    surface_point_ned: tuple[float, float, float]
    surface_normal_ned: tuple[float, float, float]
    impact_speed_m_s: float
    peak_force_n: float
    impulse_n_s: float
    open_at_end: bool = False

    @staticmethod
    def from_row(name: str, e: np.ndarray, open_at_end: bool = False) -> ContactEpisode:
        def v3(i: int) -> tuple[float, float, float]:
            return (float(e[i]), float(e[i + 1]), float(e[i + 2]))

        return ContactEpisode(
            obstacle=name,
            t_start_s=float(e[E_T_START]),
            t_end_s=float(e[E_T_LAST]),
            point_b=v3(E_PB),
            point_ned=v3(E_PN),
            surface_point_ned=v3(E_SP),
            surface_normal_ned=v3(E_SN),
            impact_speed_m_s=float(e[E_VIMP]),
            peak_force_n=float(e[E_PEAK]),
            impulse_n_s=float(e[E_IMPULSE]),
            open_at_end=open_at_end,
        )

    def to_json(self) -> str:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, float):
                d[k] = float(f"{v:.9g}")
            elif isinstance(v, tuple | list):
                d[k] = [float(f"{x:.9g}") for x in v]
        return json.dumps(d, sort_keys=False)


def write_contacts(path: Path, episodes: list[ContactEpisode]) -> None:
    with path.open("w") as f:
        for ep in episodes:
            f.write(ep.to_json() + "\n")
