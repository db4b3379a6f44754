"""Where the shipped configuration lives: $COMPANION_CONFIG_DIR, else ``configs/`` beside the packages (a
checkout or an editable install), else the copy a wheel installs under ``<prefix>/share/companion-touch``
(the same files, listed as data files in pyproject.toml)."""

from __future__ import annotations

import os
import sys
from pathlib import Path


def config_root() -> Path:
    return _config_root(os.environ.get("COMPANION_CONFIG_DIR"), Path(__file__).resolve().parents[2] / "configs",
                        Path(sys.prefix) / "share" / "companion-touch" / "configs")


def _config_root(env: str | None, beside: Path, installed: Path) -> Path:
    if env:
        return Path(env)
    if beside.is_dir():
        return beside
    return installed if installed.is_dir() else beside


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
