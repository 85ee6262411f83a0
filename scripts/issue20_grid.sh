#!/usr/bin/env bash
# Issue 20's grid, resumed in a worktree of the revision it runs at, in order of value.
#   bash scripts/issue20_grid.sh [REV] [WORKTREE]      (defaults: main's HEAD, ../grid_<REV>)
# The shield and the simulation are as at 3b136d3, where the grid started: later revisions change
# neither, and train bit for bit as 3b136d3 does without a teacher (results/runs_issue20_tuning/README.md).
# The worktree gets main's committed runs first (stages with test.json are skipped, checkpoints resume);
# copy its results/runs_issue20/<run> folders back into main to commit them.
set -euo pipefail
cd "$(dirname "$0")/.."
main=$(pwd)
rev=$(git rev-parse --short "${1:-HEAD}")
tree=${2:-../grid_$rev}
if [ ! -d "$tree" ]; then
  git worktree add --detach "$tree" "$rev"
  ln -s "$main/.venv" "$tree/.venv"
  rm -rf "$tree/results/runs_issue20" && cp -r results/runs_issue20 "$tree/results/"
fi
cd "$tree"
export PYTHONPATH=.
py=.venv/bin/python
$py -m agents.floors --root results/runs_issue20 --jobs 1 --drivers rule idle faster --shields optimisation heuristic
# The tuned setting (kickstarted Safe SACD) and the paper setting's seed 0 first, then the other seeds.
$py -m agents.experiments issue20 --jobs 1 --runs sacd_opt_T7_ks_s0 sacd_heur_T7_s0 sacd_opt_T7_ks_s1 \
  sacd_opt_T7_ks_s2 sacd_opt_T7_s1 sacd_opt_T7_s2 sacd_heur_T7_s1 sacd_heur_T7_s2 sacd_none_s1 sacd_none_s2
$py -m agents.experiments issue20 --jobs 1
