#!/usr/bin/env bash
# Regenerate every table and figure under results/ from this checkout, in dependency order.
#
#   bash scripts/regenerate_results.sh [PART ...]
#   PART: benchmarks shield scenario floors tables demo notebooks, or ship (not in the default list)
#
# With no PART, all but ship (several hours on 2 cores: the shield's safety and re-check runs and
# the floor rows dominate). The training runs are not remade here: they are the grid under $RUNS
# (default results/runs_issue20, trained by `python -m agents.experiments issue20`). `floors` tests
# the drivers that do not learn into the same folder (cells already done are skipped); `tables`
# rebuilds Tables III and IV, the aggregates and the learning curves from $RUNS; `ship` applies the
# shipped-agent rule on validation seeds and exports the pick (shieldopt/data/safe_sacd.*). Every
# output records its git revision(s). EPISODES=N shortens the shield's runs.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
export PYTHON="$PY"
RUNS="${RUNS:-results/runs_issue20}"
parts=("$@")
[ ${#parts[@]} -gt 0 ] || parts=(benchmarks shield scenario floors tables demo notebooks)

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
      bash scripts/shield_guarantee.sh && "$PY" scripts/guarantee_table.py --headline "$(git rev-parse --short HEAD)"
      "$PY" scripts/shield_tables.py
      "$PY" scripts/refutation_causes.py --episodes 20 --out results/shield/refutation_causes_random.json
      "$PY" scripts/example_decision.py
      "$PY" scripts/family_cut_ins.py
      "$PY" scripts/standing_car.py ;;
    scenario)
      "$PY" scripts/scenario_facts.py ;;
    floors)
      "$PY" -m agents.floors --root "$RUNS" --jobs "${JOBS:-1}" ;;
    tables)
      "$PY" -m agents.report --root "$RUNS" ;;
    ship)
      "$PY" scripts/ship_default_policy.py --root "$RUNS" ;;
    demo)
      "$PY" -m shieldopt.cli demo --out results/demo.gif ;;
    notebooks)
      "$PY" scripts/run_notebooks.py ;;
    *)
      echo "unknown part '$part'; expected benchmarks, shield, scenario, floors, tables, ship, demo or notebooks" >&2
      exit 2 ;;
  esac
done
