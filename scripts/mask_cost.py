#!/usr/bin/env python
"""Regenerates the mask-while-packing table of docs/results/speed.md.

Cost of each rule's mask *while packing* (every state a policy meets, not one bench scene),
and how many HiGHS solves the equilibrium LP needed:

    scripts/mask_cost.py --rules stacking_tree,stacking_tree:lp=2 --policy br --episodes 200

Prints one line per rule: masks timed, median / mean / p99 ms, HiGHS solves per mask and the
share of them that found the LP feasible, utilization.
"""

import argparse
import time

import numpy as np

from bpp3d.agents.registry import get_policy
from bpp3d.cli import _rule_list  # NAME:k=v,k=v stays one rule
from bpp3d.core import datasets
from bpp3d.core.bin import Bin
from bpp3d.stability import equilibrium as eq
from bpp3d.stability.rules import get_rule

ap = argparse.ArgumentParser()
ap.add_argument("--rules", default="stacking_tree,stacking_tree:lp=2")
ap.add_argument("--policy", default="br")
ap.add_argument("--dataset", default="rs")
ap.add_argument("--resolution", type=int, default=10)
ap.add_argument("--episodes", type=int, default=200)
ap.add_argument("--seed", type=int, default=5)
args = ap.parse_args()

solves = [0, 0]  # solves, of which feasible
_exists = eq.WholeBinEquilibrium.exists


def counted(self, *a, **k):
    before = self.lp_solves
    r = _exists(self, *a, **k)
    if self.lp_solves > before:
        solves[0] += 1
        solves[1] += bool(r)
    return r


eq.WholeBinEquilibrium.exists = counted
R = args.resolution
seqs = datasets.generate(args.dataset, args.episodes, R, args.seed)
for name in _rule_list(args.rules):
    rule, pol = get_rule(name), get_policy(args.policy)
    rule.mask(Bin(R, R, R), np.array([1, 1, 1]))  # compile outside the timings
    ts, util = [], []
    solves[:] = [0, 0]
    for s in seqs:
        b = Bin(R, R, R)
        for it in s:
            t0 = time.perf_counter()
            m = rule.mask(b, it)
            ts.append(time.perf_counter() - t0)
            if not m.any():
                break
            b.place(it, *pol.act({"heightmap": b.heightmap, "boxes": np.asarray(it)[None],
                                  "mask": m}))
        util.append(b.utilization)
    ts = np.array(ts) * 1e3
    print(f"{name}: {len(ts)} masks, median {np.median(ts):.4f} ms, mean {ts.mean():.4f} ms, "
          f"p99 {np.percentile(ts, 99):.3f} ms, HiGHS solves per mask {solves[0] / len(ts):.3f} "
          f"({100 * solves[1] / max(1, solves[0]):.0f}% feasible), "
          f"utilization {100 * np.mean(util):.1f}%")
