#!/usr/bin/env bash
# Issue 17's table: the optimisation shield (T_n = 7) in hard mode under the benign and the adversarial
# policies, every certificate re-checked, for nominal drivers and for the driver family (SPEC §6.3).
# Writes results/shield/guarantee/DRIVERS_POLICY/summary.json; the table: scripts/guarantee_table.py.
# EPISODES (default 100), POLICIES and DRIVERS narrow the run; SEED (default 13) picks verify's stream.
set -euo pipefail
cd "$(dirname "$0")/.."
for drivers in ${DRIVERS:-nominal family}; do
  for policy in ${POLICIES:-idle rule random faster safe-sacd}; do
    "${PYTHON:-.venv/bin/python}" -m shieldopt.cli verify --mode hard --episodes "${EPISODES:-100}" --seed "${SEED:-13}" \
      --policy "$policy" --shield optimisation --drivers "$drivers" \
      --out "results/shield/guarantee/${drivers}_${policy}" --json > /dev/null || [ $? -eq 1 ]  # 1: a certificate was refuted, still a result
    rm -f "results/shield/guarantee/${drivers}_${policy}/certificates.jsonl"  # ~10 MB a run; the command remakes it
    echo "done ${drivers} ${policy}"
  done
done
