#!/usr/bin/env bash
# Regenerates the heuristic tables of docs/results/heuristics.md (2000-sequence test sets).
# Usage: scripts/heuristics.sh [RULES] [RESOLUTION] [OUTDIR]   then   scripts/table.py OUTDIR
# (POLICIES: the heuristics to run, default all seven)
set -euo pipefail
rules=${1:-"stacking_tree centroid heuristic"}
res=${2:-10}
out=${3:-runs/results}
mkdir -p "$out"
bpp3d=${BPP3D:-.venv/bin/bpp3d}
for rule in $rules; do for ds in rs cut1 cut2; do for p in ${POLICIES:-dblf hm br brf bph lsah random}; do
  "$bpp3d" evaluate --policy "$p" --dataset "$ds" --resolution "$res" --stability "$rule" \
    --json "$out/$p-$ds-$res-$rule.json" > /dev/null
done; done; done
