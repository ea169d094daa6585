#!/usr/bin/env bash
# Serial vs root-parallel MCTS at equal wall time (docs/RESULTS.md, "Serial vs root-parallel at
# equal wall time"):
# k = 10 on the first N RS test sequences, each search stopped by --time-budget B ms.
# Serial: two evaluation processes, one search (one core) each. Parallel: one evaluation,
# its search on 2 root-parallel workers (both cores). Nothing else should run meanwhile.
# Usage: scripts/budget_curve.sh [EPISODES] [OUTDIR] [BUDGETS...]   then   scripts/paired.py
set -euo pipefail
n=${1:-50}
out=${2:-runs/budget}
shift 2 || true
budgets=("$@")
[ ${#budgets[@]} -gt 0 ] || budgets=(400 800 200)
bpp3d=${BPP3D:-.venv/bin/bpp3d}
mkdir -p "$out"
ev() {  # name, then evaluate options
  local name=$1; shift
  [ -f "$out/$name.json" ] && return 0
  "$bpp3d" evaluate --policy pretrained:rs-10 --dataset rs --resolution 10 \
    --stability stacking_tree --episodes "$n" --lookahead 10 --search mcts \
    --simulations 100000 --search-batch 16 --json "$out/$name.json" "$@" > /dev/null
}
for b in "${budgets[@]}"; do
  ev "serial-t$b" --time-budget "$b" --workers 2
  ev "parallel-t$b" --time-budget "$b" --search-workers 2
done
