"""Where the shipped configuration lives (``configs/`` beside the packages, or $COMPANION_CONFIG_DIR)."""

from __future__ import annotations

import os
from pathlib import Path


def config_root() -> Path:
    env = os.environ.get("COMPANION_CONFIG_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "configs"


def resolve_named(kind: str, name_or_path: str | os.PathLike[str]) -> Path:
    """A file path as given, or ``configs/<kind>/<name>.toml`` for a bare name."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or os.sep in str(name_or_path):
        if not p.exists():
            raise FileNotFoundError(f"{kind[:-1]} file not found: {p}")
        return p
    candidate = config_root() / kind / f"{name_or_path}.toml"
    if not candidate.exists():
        known = sorted(q.stem for q in (config_root() / kind).glob("*.toml"))
        raise FileNotFoundError(f"unknown {kind[:-1]} {str(name_or_path)!r}; known: {', '.join(known)}")
    return candidate
