"""One error type for every bad configuration file, with the offending key in its message."""

from __future__ import annotations

from pydantic import ValidationError


class ConfigError(ValueError):
    """A configuration file is missing, unreadable or invalid; ``str()`` names the key."""


def format_validation_error(source: str, err: ValidationError) -> ConfigError:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        lines.append(f"{loc}: {msg}")
    return ConfigError(f"{source}: " + "; ".join(lines))
