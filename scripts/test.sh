#!/usr/bin/env bash
# Set up (scripts/setup.sh), lint, and run the whole test suite on two processes
# (pytest-xdist; the suite is CPU-bound: 698 s on one process, 554 s on two on the
# 2-core machine). `PIGPS_TEST_PROCESSES=0` runs it in this process.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check .
.venv/bin/ruff format --check .
# One OpenMP thread a process: two processes of two spinning torch threads each on two
# cores made single tests 50x slower now and then (past pytest-timeout's 300 s).
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
exec .venv/bin/python -m pytest -q -n "${PIGPS_TEST_PROCESSES:-2}" --dist worksteal "$@"
