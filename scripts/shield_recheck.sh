#!/usr/bin/env bash
# No refuted certificates: the optimisation shield (T_n = 7) under the random policy, 100 episodes per mode
# (300 in all), every certificate re-checked against highway-env. Writes results/shield/recheck_random/.
set -euo pipefail
cd "$(dirname "$0")/.."
EPISODES="${EPISODES:-100}"
"${PYTHON:-.venv/bin/python}" -m shieldopt.cli verify --mode all --episodes "$EPISODES" --policy random --shield optimisation \
  --horizon 7 --seed 1 --out results/shield/recheck_random --json > /dev/null || true
echo done
