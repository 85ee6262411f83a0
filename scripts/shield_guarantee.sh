#!/usr/bin/env bash
# Issue 17's table: a shield (by default in hard mode) under the benign and the adversarial policies, every certificate
# re-checked, for nominal drivers and for the driver family (SPEC §6.3).
# Writes results/shield/guarantee/SHIELD-BOUNDS/DRIVERS_POLICY/summary.json (no shield: none/...); the
# table: scripts/guarantee_table.py. Narrow the run with EPISODES (default 100), SEED (default 13, verify's
# stream), SHIELDS (default optimisation; also heuristic, none), BOUNDS (whom the shield's certificates
# hold for, default family-safe; also family-clear, family, the whole box, and nominal, highway-env's
# driver), DRIVERS (default nominal family-safe family-clear family), POLICIES
# and MODE (default hard; another mode's runs go to DRIVERS_POLICY_MODE/, another seed's to ..._seedS/).
# KEEP_CERTIFICATES=1 keeps each run's certificates.jsonl (git-ignored), to trace a collision or a refutation.
# RECHECK=0 skips the re-check (the shield's own outcomes only: collisions, dead ends, speed; no refutations).
set -euo pipefail
cd "$(dirname "$0")/.."
recheck=()
[ "${RECHECK:-1}" = 0 ] && recheck=(--no-recheck)
for shield in ${SHIELDS:-optimisation}; do
  for bounds in ${BOUNDS:-family-safe}; do
    label="${shield}-${bounds}"
    [ "$shield" = none ] && label=none
    for drivers in ${DRIVERS:-nominal family-safe family-clear family}; do
      for policy in ${POLICIES:-idle rule random faster safe-sacd}; do
        mode="${MODE:-hard}"
        out="results/shield/guarantee/${label}/${drivers}_${policy}"
        [ "$mode" = hard ] || out="${out}_${mode}"
        [ "${SEED:-13}" = 13 ] || out="${out}_seed${SEED}"  # another seed's episodes: rows of their own
        "${PYTHON:-.venv/bin/python}" -m shieldopt.cli verify --mode "$mode" --episodes "${EPISODES:-100}" \
          --seed "${SEED:-13}" --policy "$policy" --shield "$shield" --bounds "$bounds" --drivers "$drivers" \
          "${recheck[@]}" --out "$out" --json > /dev/null || [ $? -eq 1 ]  # 1: a certificate was refuted, still a result
        [ "${KEEP_CERTIFICATES:-0}" = 1 ] || rm -f "$out/certificates.jsonl"  # ~10 MB a run; the command remakes it
        echo "done ${label} ${drivers} ${policy} ${mode}"
      done
    done
  done
done
