#!/usr/bin/env bash
# Helper for the docs/results/lookahead.md tables: sourced by lookahead_k.sh and budget_curve.sh.
# ev NAME [evaluate options]: the first $n RS test sequences at 10×10 under $STABILITY
# (default stacking_tree, the default rule: the tree with the LP rescue, lp=2),
# JSON to $out/NAME.json; skipped when that file exists (a stopped script resumes).
bpp3d=${BPP3D:-.venv/bin/bpp3d}
ev() {
  local name=$1; shift
  [ -f "$out/$name.json" ] && return 0
  "$bpp3d" evaluate --dataset rs --resolution 10 --stability "${STABILITY:-stacking_tree}" --episodes "$n" \
    --json "$out/$name.json" "$@" > /dev/null
}
