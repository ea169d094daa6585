#!/usr/bin/env bash
# Regenerates the ablation, action-space and resolution tables of docs/results/agent.md.
# Runs at a fixed, short budget.
# Usage: scripts/ablation.sh [STEPS] [OUTDIR] [VARIANT ...]   then   scripts/ablation_table.py OUTDIR
# Several instances may share OUTDIR (one per core): a variant is claimed by OUTDIR/VARIANT.lock
# (its test run by VARIANT.test.lock);
# after a crash, remove the stale .lock folders and rerun to resume.
# Resolution variants (the resolution table): rR (decomposed heads at R×R, e.g. r30) and
# rR-unified; they are evaluated on the test sequences at their own resolution. From R = 50 on
# the trunk's map is pooled 2×2 (--pool 2): without it its Linear layer has 10,000 inputs and
# a K-FAC step costs 2.6 s, and 35 s every 10th (the 10,001² factor's inverse; idle machine,
# scripts/kfac_cost.py 50 1).
# STABILITY: the rule (default stacking_tree:lp=0,margin=0.05, the plain tree with the
# 0.05-cell margin its tables ran under; plain stacking_tree is the default rule, the tree
# with the LP rescue, lp=2). SEED: the training seed (default 0); one OUTDIR per seed, pooled by
# ablation_table.py DIR_SEED0 DIR_SEED1 ... THREADS: torch threads per run (default 1).
# TEST_STABILITY: the rule of the test-set evaluation (default: STABILITY's); the shipped
# networks' tables train under the plain tree and test under the default rule (stacking_tree).
set -euo pipefail
rule=${STABILITY:-stacking_tree:lp=0,margin=0.05}
test_rule=${TEST_STABILITY:-$rule}
seed=${SEED:-0}
threads=${THREADS:-1}
steps=${1:-150000}
out=${2:-runs/ablation}
shift 2 || true
variants=${*:-"full unified continuous no-cond no-mask no-einf no-entropy beta0"}
bpp3d=${BPP3D:-.venv/bin/bpp3d}
mkdir -p "$out"
for v in $variants; do
  res=10
  case $v in
    r[0-9]*-unified) res=${v%-unified}; res=${res#r}; flags="--resolution $res --action-space unified" ;;
    r[0-9]*) res=${v#r}; flags="--resolution $res" ;;
    full) flags="" ;;
    unified) flags="--action-space unified" ;;
    continuous) flags="--action-space continuous" ;;
    no-cond) flags="--no-cond" ;;
    no-mask) flags="--no-mask" ;;
    no-einf) flags="--no-einf" ;;
    no-entropy) flags="--no-entropy" ;;
    beta0) flags="--reward-beta 0" ;;
    *) echo "unknown variant $v" >&2; exit 2 ;;
  esac
  if [ "$res" -ge 50 ]; then flags="$flags --pool 2"; fi
  if [ ! -f "$out/$v.done" ]; then   # an interrupted run resumes from its checkpoint
    mkdir "$out/$v.lock" 2> /dev/null || continue   # another instance is on it
    resume=""
    [ -f "$out/$v/checkpoint.pt" ] && resume="--resume"
    # shellcheck disable=SC2086
    "$bpp3d" train --algo acktr --stability "$rule" --steps "$steps" --eval-every $((steps / 3)) $flags $resume \
      --seed "$seed" --threads "$threads" \
      --out "$out/$v" >> "$out/$v.log" 2>&1
    touch "$out/$v.done"
    rmdir "$out/$v.lock"
  fi
  # the best checkpoint (by held-out utilization) on the 2000 RS test sequences
  # (claimed by OUTDIR/VARIANT.test.lock, so two instances do not both evaluate it)
  if [ -f "$out/$v.done" ] && [ ! -f "$out/$v.test.json" ] \
      && mkdir "$out/$v.test.lock" 2> /dev/null; then
    "$bpp3d" evaluate --policy "$out/$v/best.pt" --dataset rs --resolution "$res" \
      --stability "$test_rule" --json "$out/$v.test.json" > /dev/null
    rmdir "$out/$v.test.lock"
  fi
done
