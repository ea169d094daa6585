#!/usr/bin/env bash
# Regenerates rows of the cell table of docs/results/cell.md (then scripts/cell_table.py).
# Drift, grid resolution, non-unit items, corrections. Each row: a planning server +
# `bpp3d cell --episodes EP --seed 0`.
#   scripts/cell_results.sh POLICY TAG "GRIDS" [EPISODES]
# e.g. scripts/cell_results.sh pretrained:rs-10 rs10 "10" 50
# Environment: SERVE_ARGS (extra `serve` options, e.g. "--corrections 0"), CELL_ARGS (extra
# `cell` options, e.g. "--slide" or "--corrections 0"), NONUNIT ("unit nonunit"), DRIFTS
# ("0 0,5 0.2": drift cm and probability pairs), OUT (runs/cell). The cell's progress and any
# error go to OUT/cell-TAG.err.
set -euo pipefail
cd "$(dirname "$0")/.."
POLICY=${1:-br}; TAG=${2:-br}; GRIDS=${3:-"10 100"}; EP=${4:-50}
SERVE_ARGS=${SERVE_ARGS:-}; CELL_ARGS=${CELL_ARGS:-}; NONUNIT=${NONUNIT:-"unit nonunit"}
DRIFTS=${DRIFTS:-"0 0,5 0.2"}
OUT=${OUT:-runs/cell}; mkdir -p "$OUT"
BIN=.venv/bin/bpp3d
$BIN serve --policy "$POLICY" --search none --port 0 $SERVE_ARGS > "$OUT/server-$TAG.port" 2> "$OUT/server-$TAG.log" &
SRV=$!
trap 'kill $SRV 2>/dev/null || true' EXIT
for _ in $(seq 800); do grep -q listening "$OUT/server-$TAG.port" && break; sleep 0.5; done
PORT=$(awk '/listening/{print $2}' "$OUT/server-$TAG.port")
IFS=, read -ra DR <<< "$DRIFTS"
for R in $GRIDS; do
  CELL=$(python3 -c "print(100 / $R)")
  for U in $NONUNIT; do
    NU=""; [ "$U" = nonunit ] && NU="--nonunit"
    for DRIFT in "${DR[@]}"; do
      set -- $DRIFT
      name="$TAG-g$R${NU:+-nonunit}-d$1"
      [ -s "$OUT/$name.json" ] && continue
      $BIN cell --server 127.0.0.1:$PORT --episodes "$EP" --cell-cm "$CELL" $NU $CELL_ARGS \
          --drift-cm "$1" --drift-prob "$2" --seed 0 --json "$OUT/$name.json" 2>>"$OUT/cell-$TAG.err" \
          | sed "s/^/$name: /"
    done
  done
done
