#!/usr/bin/env bash
# Issue 20's grid, resumed in a worktree of the revision it runs at (the shield frozen for it), in order of value.
#   bash scripts/issue20_grid.sh [REV] [WORKTREE]      (defaults: 3b136d3, ../g2)
# The worktree gets main's committed runs first (stages with test.json are skipped, checkpoints resume);
# copy its results/runs_issue20 back into main to commit them.
set -euo pipefail
cd "$(dirname "$0")/.."
main=$(pwd)
rev=${1:-3b136d3}
tree=${2:-../g2}
if [ ! -d "$tree" ]; then
  git worktree add --detach "$tree" "$rev"
  ln -s "$main/.venv" "$tree/.venv"
  rm -rf "$tree/results/runs_issue20" && cp -r results/runs_issue20 "$tree/results/"
fi
cd "$tree"
export PYTHONPATH=.
py=.venv/bin/python
$py -m agents.floors --root results/runs_issue20 --jobs 1 --drivers rule --shields optimisation
$py -m agents.experiments issue20 --jobs 1 --runs sacd_opt_T7_s0
$py -m agents.floors --root results/runs_issue20 --jobs 1 --drivers rule idle faster --shields optimisation heuristic
$py -m agents.experiments issue20 --jobs 1 --runs sacd_heur_T7_s0 sacd_opt_T7_s1 sacd_opt_T7_s2 sacd_heur_T7_s1 \
  sacd_heur_T7_s2 sacd_none_s1 sacd_none_s2
$py -m agents.experiments issue20 --jobs 1
