"""``companion replay --config FILE``: the daemon's own configuration file (docs/CONFIG.md,
``companion.config.service``), so a log replays with the settings the vehicle flies with.

Replay reads ``[vehicle]``, ``[estimator]`` (with ``[estimator.gating]``) and ``[supervisor]``;
the other tables are validated and ignored. Only the keys the file *sets* replace the
replay's own choices: a vehicle left out is the replay's default vehicle (not the daemon's
paper-quad), a ``thrust_scale`` left out is calibrated from the log, thresholds left out
follow the vehicle (docs/REPLAY.md, "Vehicle and thrust scale").
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.config.errors import ConfigError
from companion.config.service import ServiceConfig, load_service_config


@dataclass(frozen=True, slots=True)
class ReplayConfig:
    source: str
    service: ServiceConfig
    set_keys: frozenset[str] = field(default_factory=frozenset)  # dotted keys the file sets

    def sets(self, key: str) -> bool:
        return key in self.set_keys

    def set_under(self, prefix: str) -> list[str]:
        """The keys set directly under ``prefix`` (e.g. ``supervisor``), without the prefix."""
        n = len(prefix) + 1
        return sorted(k[n:] for k in self.set_keys if k.startswith(prefix + ".") and "." not in k[n:])

    @property
    def vehicle_path(self) -> Path | None:
        if self.sets("vehicle.name") or self.sets("vehicle.file"):
            return self.service.vehicle_settings().path
        return None


def _keys(d: dict[str, Any], prefix: str = "") -> set[str]:
    out: set[str] = set()
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out |= _keys(v, key + ".")
        else:
            out.add(key)
    return out


def load_replay_config(path: str | Path) -> ReplayConfig:
    p = Path(path)
    service = load_service_config(p)  # validates everything, names the key on errors
    try:
        raw = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:  # pragma: no cover - load_service_config read it already
        raise ConfigError(f"{p}: {e}") from None
    return ReplayConfig(str(p), service, frozenset(_keys(raw)))
