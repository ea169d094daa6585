# Sourced by scripts/budget_curve.sh and scripts/lookahead_k.sh.
# ev NAME [evaluate options]: the first $n RS test sequences at 10×10 under $STABILITY
# (default stacking_tree:lp=0,margin=0.05, the plain tree the RESULTS rows ran under; plain stacking_tree
# has meant the tree with the LP rescue, lp=2, since session 10),
# JSON to $out/NAME.json; skipped when that file exists (a stopped script resumes).
bpp3d=${BPP3D:-.venv/bin/bpp3d}
ev() {
  local name=$1; shift
  [ -f "$out/$name.json" ] && return 0
  "$bpp3d" evaluate --dataset rs --resolution 10 --stability "${STABILITY:-stacking_tree:lp=0,margin=0.05}" --episodes "$n" \
    --json "$out/$name.json" "$@" > /dev/null
}
