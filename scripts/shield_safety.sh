#!/usr/bin/env bash
# Safety of the shields: random and always-FASTER policies, 100 episodes per mode, under no shield,
# the heuristic shield and the optimisation shield (T_n = 7). Writes results/shield/safety/POLICY_SHIELD/.
# Certificates are not re-checked here (see scripts/shield_recheck.sh); tables: scripts/shield_tables.py.
# SHIELDS="optimisation" bash scripts/shield_safety.sh re-runs one shield only.
set -euo pipefail
cd "$(dirname "$0")/.."
EPISODES="${EPISODES:-100}"
for policy in random faster; do
  for shield in ${SHIELDS:-none heuristic optimisation}; do
    "${PYTHON:-.venv/bin/python}" -m shieldopt.cli verify --mode all --episodes "$EPISODES" --policy "$policy" --shield "$shield" \
      --horizon 7 --seed 0 --no-recheck --out "results/shield/safety/${policy}_${shield}" --json > /dev/null
    echo "done ${policy} ${shield}"
  done
done
