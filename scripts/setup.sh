#!/usr/bin/env bash
# Create .venv (if missing) and install pigps with its dev extras into it. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
# torch is pinned to the CPU wheel (2.13.0); anything newer pulls a multi-GB CUDA build.
.venv/bin/python -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
# constraints.txt: the library builds the docs' figures came from (set PIGPS_CONSTRAINTS=
# to install the newest versions pyproject allows instead).
CONSTRAINTS=${PIGPS_CONSTRAINTS-constraints.txt}
.venv/bin/python -m pip install --quiet --disable-pip-version-check \
  ${CONSTRAINTS:+-c "$CONSTRAINTS"} -e ".[dev]"
