#!/usr/bin/env bash
# The main job: set-up, then fly the paper's wall scenario and print a readable summary.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/companion sim --scenario wall --truth out/wall "$@"
