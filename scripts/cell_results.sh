#!/usr/bin/env bash
# The simulated-cell results of docs/RESULTS.md (issue 6): drift, grid resolution, non-unit
# items, collision rate, detection error. Each row: a planning server + `bpp3d cell`.
#   scripts/cell_results.sh POLICY TAG "GRIDS" [EPISODES]
# e.g. scripts/cell_results.sh br br "10 100" 50 ; scripts/cell_results.sh models/rs-10.pt rs10 "10"
set -euo pipefail
cd "$(dirname "$0")/.."
POLICY=${1:-br}; TAG=${2:-br}; GRIDS=${3:-"10 100"}; EP=${4:-50}
# STABILITY / EDGE_CM: the server's rule and hull margin as a length, default stacking_tree:lp=0
# and 0.5 cm (the plain tree and 5 mm edge the RESULTS rows ran under; plain stacking_tree has
# meant lp=2, with a 6 mm edge, since session 10)
SERVE_ARGS=${SERVE_ARGS:-}; NONUNIT=${NONUNIT:-"unit nonunit"}
OUT=${OUT:-runs/cell}; mkdir -p "$OUT"
BIN=.venv/bin/bpp3d
$BIN serve --policy "$POLICY" --search none --port 0 --stability "${STABILITY:-stacking_tree:lp=0}" --edge-cm "${EDGE_CM:-0.5}" $SERVE_ARGS > "$OUT/server-$TAG.port" 2> "$OUT/server-$TAG.log" &
SRV=$!
trap 'kill $SRV 2>/dev/null || true' EXIT
for _ in $(seq 100); do grep -q listening "$OUT/server-$TAG.port" && break; sleep 0.5; done
PORT=$(awk '/listening/{print $2}' "$OUT/server-$TAG.port")
for R in $GRIDS; do
  CELL=$(python3 -c "print(100 / $R)")
  for U in $NONUNIT; do
    NU=""; [ "$U" = nonunit ] && NU="--nonunit"
    for DRIFT in "0 0" "5 0.2"; do
      set -- $DRIFT
      name="$TAG-g$R${NU:+-nonunit}-d$1"
      [ -s "$OUT/$name.json" ] && continue
      $BIN cell --server 127.0.0.1:$PORT --episodes "$EP" --cell-cm "$CELL" $NU \
          --drift-cm "$1" --drift-prob "$2" --seed 0 --json "$OUT/$name.json" 2>/dev/null \
          | sed "s/^/$name: /"
    done
  done
done
