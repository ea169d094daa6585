#!/usr/bin/env bash
# Regenerates the equal-wall-time table of docs/results/lookahead.md (serial vs root-parallel).
# MCTS at k = 10 on the first N RS test sequences, each search stopped by
# --time-budget B ms. Serial: two evaluation processes, one search (one core) each. Parallel:
# one evaluation, its search on 2 root-parallel workers (both cores). Nothing else should
# run meanwhile.
# Usage: scripts/budget_curve.sh [EPISODES] [OUTDIR] [BUDGETS...]   then   scripts/paired.py
set -euo pipefail
n=${1:-50}
out=${2:-runs/budget}
shift 2 || true
budgets=("$@")
[ ${#budgets[@]} -gt 0 ] || budgets=(400 800 200)
mkdir -p "$out"
source "$(dirname "$0")/_ev.sh"
LA=(--policy pretrained:rs-10 --lookahead 10 --search mcts --simulations 100000 --search-batch 16)
for b in "${budgets[@]}"; do
  ev "serial-t$b" "${LA[@]}" --time-budget "$b" --workers 2
  ev "parallel-t$b" "${LA[@]}" --time-budget "$b" --search-workers 2
done
