#!/usr/bin/env bash
# BPP-k for k = 1…10 with the shipped model (docs/RESULTS.md, "k = 1…10 with pretrained:rs-10"):
# brute force while it finishes (k ≤ 5), serial MCTS (150 simulations, two evaluation
# processes, one search each) and root-parallel MCTS (2 workers, 300 simulations in all,
# one evaluation), on the first N RS test sequences. Nothing else should run meanwhile.
# Usage: scripts/lookahead_k.sh [EPISODES] [OUTDIR]   then   scripts/lookahead_table.py OUTDIR
set -euo pipefail
n=${1:-20}
out=${2:-runs/lookahead-k}
bpp3d=${BPP3D:-.venv/bin/bpp3d}
mkdir -p "$out"
ev() {  # name, then evaluate options
  local name=$1; shift
  [ -f "$out/$name.json" ] && return 0
  "$bpp3d" evaluate --policy pretrained:rs-10 --dataset rs --resolution 10 \
    --stability stacking_tree --episodes "$n" --search-batch 16 --json "$out/$name.json" "$@" > /dev/null
}
ev k1 --workers 2
for k in 2 3 4 5; do ev "brute-k$k" --lookahead $k --search brute --workers 2; done
for k in 2 3 4 5 6 8 10; do
  ev "mcts-k$k" --lookahead $k --search mcts --simulations 150 --workers 2
  ev "mcts-k$k-w2" --lookahead $k --search mcts --simulations 300 --search-workers 2
done
