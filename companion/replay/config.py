"""``companion replay --config FILE``: the estimator and supervisor settings of a replay (TOML).

    [estimator]
    kind = "hybrid"          # hybrid | momentum | acceleration | kalman
    k_force_rad_s = 3.0
    k_torque_rad_s = 12.0
    thrust_scale = 1.1       # optional: fixed, no calibration from the log

    [supervisor]             # any field of SupervisorParams, e.g.
    f_c_n = [2.0, 2.0, 2.0]

Unknown keys and bad values are errors naming the key.
"""

from __future__ import annotations

import tomllib
from dataclasses import fields
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from companion.config.errors import ConfigError, format_validation_error
from companion.core.estimation import EstimatorKind
from companion.core.supervision.supervisor import SupervisorParams


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EstimatorSection(_Strict):
    kind: EstimatorKind = EstimatorKind.HYBRID
    k_force_rad_s: float = Field(3.0, gt=0)
    k_torque_rad_s: float = Field(12.0, gt=0)
    thrust_scale: float | None = Field(None, ge=0.1, le=10.0)


class ReplayConfigFile(_Strict):
    estimator: EstimatorSection = Field(default_factory=EstimatorSection)
    supervisor: dict[str, Any] = Field(default_factory=dict)


def supervisor_overrides(values: dict[str, Any], source: str) -> dict[str, Any]:
    known = {f.name for f in fields(SupervisorParams)}
    out: dict[str, Any] = {}
    for k, v in sorted(values.items()):
        if k not in known:
            raise ConfigError(f"{source}: supervisor.{k}: unknown key")
        out[k] = tuple(float(x) for x in v) if isinstance(v, list) else v
    try:
        SupervisorParams(**out)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source}: supervisor: {e}") from None
    return out


def load_replay_config(path: str | Path) -> ReplayConfigFile:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"config file not found: {p}")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    try:
        cfg = ReplayConfigFile.model_validate(data)
    except ValidationError as e:
        raise format_validation_error(str(p), e) from None
    supervisor_overrides(cfg.supervisor, str(p))
    return cfg
