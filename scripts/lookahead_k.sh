#!/usr/bin/env bash
# Regenerates the search-variants and node-sampling tables of docs/results/lookahead.md.
# BPP-k for k = 1…10 with the shipped model:
# brute force while it finishes (k ≤ 5), serial MCTS (150 simulations, two evaluation
# processes, one search each) and root-parallel MCTS (2 workers, 300 simulations in all,
# one evaluation), on the first N RS test sequences; and OnlineBPH allowed to place any of
# the k boxes. Under $STABILITY (_ev.sh: the default rule unless set). Nothing else should run
# meanwhile.
# Usage: scripts/lookahead_k.sh [EPISODES] [OUTDIR]   then   scripts/lookahead_table.py OUTDIR
set -euo pipefail
n=${1:-20}
out=${2:-runs/lookahead-k}
mkdir -p "$out"
source "$(dirname "$0")/_ev.sh"
M=(--policy pretrained:rs-10 --search-batch 16)
ev k1 "${M[@]}" --workers 2
for k in 2 3 4 5; do ev "brute-k$k" "${M[@]}" --lookahead $k --search brute --workers 2; done
for k in 2 3 4 5 6 8 10; do
  ev "mcts-k$k" "${M[@]}" --lookahead $k --search mcts --simulations 150 --workers 2
  ev "mcts-k$k-w2" "${M[@]}" --lookahead $k --search mcts --simulations 300 --search-workers 2
done
for k in 1 2 3 4 5 6 8 10; do ev "bph-reorder-k$k" --policy bph --reorder --lookahead $k; done
# the node-sampling table at k = 10 (normal is mcts-k10 above)
for s in fixed random 1/x "(1/5)^x" "5^x"; do
  ev "mcts-k10-$(echo "$s" | tr -d '()/^')" "${M[@]}" --lookahead 10 --search mcts \
    --simulations 150 --node-sampling "$s" --workers 2
done
