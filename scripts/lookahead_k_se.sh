#!/usr/bin/env bash
# Regenerates the k = 1…10 table with standard errors of docs/results/lookahead.md.
# BPP-k with the shipped model, serial MCTS (150 simulations, batch 16), and OnlineBPH
# allowed to place any of the k boxes, on the first 200 RS test sequences at 10×10 under the
# default rule, as 4 chunks of 50 (NAME.cC.json; a stopped script resumes at the first chunk
# not done). Two evaluation processes (one search each) use the two cores.
# Usage: scripts/lookahead_k_se.sh [OUTDIR]   then   scripts/lookahead_table.py OUTDIR
set -euo pipefail
out=${1:-runs/lookahead-k200}
bpp3d=${BPP3D:-.venv/bin/bpp3d}
py=${PYTHON:-.venv/bin/python}
mkdir -p "$out"
[ -f "$out/rs-3.npz" ] || "$py" -c "
from bpp3d.core import datasets as d
s = d.test_set('rs', 10)
for c in range(4):
    d.save(s[50 * c:50 * c + 50], '$out/rs-%d.npz' % c)"
ev() {  # ev NAME [evaluate options]: the four chunks
  local name=$1; shift
  for c in 0 1 2 3; do
    [ -f "$out/$name.c$c.json" ] && continue
    "$bpp3d" evaluate --dataset "$out/rs-$c.npz" --episodes 50 --workers 2 \
      --json "$out/$name.c$c.json" "$@" > /dev/null
  done
}
M=(--policy pretrained:rs-10 --search-batch 16)
ev k1 "${M[@]}"
for k in 2 3 4 5 6 8 10; do
  ev "mcts-k$k" "${M[@]}" --lookahead $k --search mcts --simulations 150
done
for k in 1 2 3 4 5 6 8 10; do ev "bph-reorder-k$k" --policy bph --reorder --lookahead $k; done
