#!/usr/bin/env bash
# BPP-k lookahead results (docs/RESULTS.md, "Lookahead"): the first N RS test sequences
# (the node-sampling rows on the first N/2).
# Usage: scripts/lookahead.sh MODEL [EPISODES] [OUTDIR]   then   scripts/lookahead_table.py OUTDIR
# BATCH (default 1: serial UCT, as the rows in RESULTS were run) sets --search-batch.
# STABILITY: the rule (default stacking_tree:lp=0,margin=0.05, the plain tree with the
# 0.05-cell margin its RESULTS rows ran under;
# plain stacking_tree has meant the tree with the LP rescue, lp=2, since session 10)
set -euo pipefail
model=$1
n=${2:-20}
out=${3:-runs/lookahead}
bpp3d=${BPP3D:-.venv/bin/bpp3d}
mkdir -p "$out"
ev() {  # name, episodes, then evaluate options
  local name=$1 eps=$2; shift 2
  [ -f "$out/$name.json" ] && return 0
  "$bpp3d" evaluate --policy "$model" --dataset rs --resolution 10 --stability "${STABILITY:-stacking_tree:lp=0,margin=0.05}" \
    --episodes "$eps" --json "$out/$name.json" --search-batch "${BATCH:-1}" "$@" > /dev/null
}
ev k1 "$n"
for k in 2 3; do ev "brute-k$k" "$n" --lookahead $k --search brute; done
ev mcts-k5 "$n" --lookahead 5 --search mcts --simulations 100
ev mcts-k10 "$n" --lookahead 10 --search mcts --simulations 100
ev mcts-k10-w2 "$n" --lookahead 10 --search mcts --simulations 100 --search-workers 2
half=$(( (n + 1) / 2 ))
ev mcts-k10-normal-half "$half" --lookahead 10 --search mcts --simulations 100
for s in fixed random 1/x "(1/5)^x" "5^x"; do
  ev "mcts-k10-$(echo "$s" | tr -d '()/^')-half" "$half" --lookahead 10 --search mcts \
    --simulations 100 --node-sampling "$s"
done
for k in 4 5; do ev "brute-k$k" "$n" --lookahead $k --search brute; done
for k in 2 3; do ev "mcts-k$k" "$n" --lookahead $k --search mcts --simulations 100; done
