#!/usr/bin/env bash
# Regenerate every table and figure under results/ from this checkout, in dependency order.
#
#   bash scripts/regenerate_results.sh [PART ...]     PART: benchmarks shield scenario tables demo notebooks
#
# With no PART, all of them (several hours on 2 cores: the shield's safety and re-check runs
# dominate). `tables` rebuilds Tables III and IV and the learning curves from the training runs
# already under results/runs/ (training them is `python -m agents.experiments paper`). Every
# output records its git revision in its provenance. EPISODES=N shortens the shield's runs.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
export PYTHON="$PY"
parts=("$@")
[ ${#parts[@]} -gt 0 ] || parts=(benchmarks shield scenario tables demo notebooks)

for part in "${parts[@]}"; do
  echo "== $part"
  case "$part" in
    benchmarks)
      for bench in env shield model qp training; do
        "$PY" "benchmarks/bench_${bench}.py" --json --out "results/benchmarks/${bench}.json" > /dev/null
      done ;;
    shield)
      "$PY" scripts/predictor_fidelity.py
      bash scripts/shield_safety.sh
      bash scripts/shield_recheck.sh
      bash scripts/shield_guarantee.sh && "$PY" scripts/guarantee_table.py
      "$PY" scripts/shield_tables.py
      "$PY" scripts/refutation_causes.py --episodes 20 --out results/shield/refutation_causes_random.json
      "$PY" scripts/example_decision.py ;;
    scenario)
      "$PY" scripts/scenario_facts.py ;;
    tables)
      "$PY" -m agents.report ;;
    demo)
      "$PY" -m shieldopt.cli demo --out results/demo.gif ;;
    notebooks)
      "$PY" scripts/run_notebooks.py ;;
    *)
      echo "unknown part '$part'; expected benchmarks, shield, scenario, tables, demo or notebooks" >&2
      exit 2 ;;
  esac
done
