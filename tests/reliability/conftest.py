"""Reliability tests: bounded in CI; ``--long`` (or ``COMPANION_SOAK=1``) is the soak mode.

``--long`` is registered here, so it is known when pytest is started on ``tests/reliability``
(``pytest tests/reliability --long``); started from the repository root, use the environment
variable (``COMPANION_SOAK=1 pytest tests/reliability``).
"""

from __future__ import annotations

import os

import pytest

CI_FRAMES = 100_000
SOAK_FRAMES = 1_000_000


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--long", action="store_true", default=False,
                     help="reliability soak mode: 10^6 fuzzed MAVLink frames instead of 10^5")


def soak(config: pytest.Config) -> bool:
    return bool(config.getoption("--long", default=False)) or os.environ.get("COMPANION_SOAK", "") not in ("", "0")


@pytest.fixture
def fuzz_frames(request: pytest.FixtureRequest) -> int:
    """How many fuzzed frames the direct-feed fuzz sends (10^5, or 10^6 in soak mode)."""
    return SOAK_FRAMES if soak(request.config) else CI_FRAMES


@pytest.fixture
def long_mode(request: pytest.FixtureRequest) -> bool:
    """True in soak mode (``--long`` / ``COMPANION_SOAK=1``): the full sweeps instead of the CI sets."""
    return soak(request.config)
