#!/usr/bin/env bash
# The whole test job: set-up, lint, types, architecture contracts, then the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MAVLINK20=1
echo "== ruff"; .venv/bin/ruff check .
echo "== mypy (companion/core)"; .venv/bin/mypy
echo "== import contracts"; .venv/bin/lint-imports
echo "== pytest"; .venv/bin/python -m pytest -n 2 --dist loadgroup -q "$@"
