"""Where the shipped configs are found: a checkout, an installed wheel, or $COMPANION_CONFIG_DIR."""

from __future__ import annotations

import glob
import tomllib
from pathlib import Path

from companion.config.paths import _config_root, config_root

REPO = Path(__file__).resolve().parents[2]


def test_every_shipped_config_is_packaged_as_a_data_file() -> None:
    # GIVEN pyproject's data files WHEN matched against configs/ THEN every shipped TOML travels with a wheel
    data = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["data-files"]
    packaged = {Path(p).resolve() for patterns in data.values() for pat in patterns for p in glob.glob(str(REPO / pat))}
    shipped = {p.resolve() for p in (REPO / "configs").rglob("*.toml")}
    assert shipped and shipped <= packaged, sorted(str(p) for p in shipped - packaged)
    for dest, patterns in data.items():  # installed under share/companion-touch/configs/<kind>, as config_root reads
        assert dest == "share/companion-touch/configs/" + Path(patterns[0]).parent.name


def test_config_root_prefers_env_then_checkout_then_installed(tmp_path: Path) -> None:
    installed = tmp_path / "prefix" / "share" / "companion-touch" / "configs"
    (installed / "scenarios").mkdir(parents=True)
    missing = tmp_path / "no-checkout" / "configs"
    assert _config_root(None, missing, installed) == installed  # a wheel: no checkout beside the packages
    assert _config_root(None, REPO / "configs", installed) == REPO / "configs"
    assert _config_root(str(tmp_path), REPO / "configs", installed) == tmp_path
    assert config_root() == REPO / "configs"
