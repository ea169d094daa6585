#!/usr/bin/env bash
# Regenerates the k = 1…10 table with standard errors of docs/results/lookahead.md.
# BPP-k with the shipped model, serial MCTS (150 simulations, batch 16), on the first RS test
# sequences at 10×10 under the default rule, in chunks of 50 (NAME.cC.json; a stopped script
# resumes at the first chunk not done). Two evaluation processes (one search each) use the
# two cores. CHUNKS (default "0 1": the first 100 sequences; "0 1 2 3": 200) and KS (the k
# searched, default "2 3 4 5 6 10") choose the runs; VIRTUAL=tree judges the virtual items by
# the plain tree (--virtual-rule tree; runs named mcts-kK-vtree).
# Usage: scripts/lookahead_k_se.sh [OUTDIR]   then   scripts/lookahead_table.py OUTDIR
set -euo pipefail
out=${1:-runs/lookahead-k-se}
bpp3d=${BPP3D:-.venv/bin/bpp3d}
py=${PYTHON:-.venv/bin/python}
chunks=${CHUNKS-0 1}
mkdir -p "$out"
[ -f "$out/rs-3.npz" ] || "$py" -c "
from bpp3d.core import datasets as d
s = d.test_set('rs', 10)
for c in range(4):
    d.save(s[50 * c:50 * c + 50], '$out/rs-%d.npz' % c)"
ev() {  # ev NAME [evaluate options]: each chunk
  local name=$1; shift
  for c in $chunks; do
    [ -f "$out/$name.c$c.json" ] && continue
    "$bpp3d" evaluate --dataset "$out/rs-$c.npz" --episodes 50 --workers 2 \
      --policy pretrained:rs-10 --search-batch 16 --json "$out/$name.c$c.json" "$@" > /dev/null
  done
}
ev k1
virtual=${VIRTUAL:-same}
suffix=$([ "$virtual" = same ] || echo "-v$virtual")
for k in ${KS-2 3 4 5 6 10}; do
  ev "mcts-k$k$suffix" --lookahead "$k" --search mcts --simulations 150 --virtual-rule "$virtual"
done
