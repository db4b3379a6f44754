#!/usr/bin/env bash
# The main job: set-up, then the simulator (PX4 personality, the paper's wall) and the companion daemon in two
# processes over UDP loopback, with a live view and a summary. Extra arguments go to `companion demo`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MAVLINK20=1
.venv/bin/companion demo --scenario wall --reaction bounce --out out/demo "$@"
