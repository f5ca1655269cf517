#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the main job: the door training run, learner + 2 workers,
# Zenoh peers on loopback. Extra arguments go to `pigps train`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/pigps train "${TASK:-door}" --workers "${WORKERS:-2}" "$@"
