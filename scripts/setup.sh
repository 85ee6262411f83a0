#!/usr/bin/env bash
# Create .venv and install shieldopt with its agents and dev extras.
# The CPU build of torch goes in first, so that the agents extra does not pull a CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install --quiet "torch==2.13.0"
.venv/bin/python -m pip install --quiet -e ".[agents,dev]"
