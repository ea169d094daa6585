#!/usr/bin/env python
"""Regenerates the warm-start figures of docs/results/speed.md (one HiGHS model per mask).

Mask time of `stacking_tree` with one warm-started HiGHS model per mask against a fresh
model per LP, on random scenes heavy with LP rescues (45 scenes: 10×10, 50×50, 100×100,
half packed under `centroid`, half under `stacking_tree`); checks the masks are identical.
With --cases, the same check on every stored audit candidate's mask, under `stacking_tree`
and `stacking_tree:mu=0.25`.

  scripts/lp_warm_cost.py [SEED]
  scripts/lp_warm_cost.py --cases CASES.jsonl [...]
"""

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import random_bin  # noqa: E402

from bpp3d.stability.equilibrium import WholeBinEquilibrium  # noqa: E402
from bpp3d.stability.rules import get_rule  # noqa: E402

if sys.argv[1:2] == ["--cases"]:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from stability_analysis import build, load_cases

    n = diff = lps = 0
    for f in sys.argv[2:]:
        for c in load_cases(f):
            for rule in (get_rule("stacking_tree"), get_rule("stacking_tree:mu=0.25")):
                got = {}
                for warm in (False, True):
                    WholeBinEquilibrium.warm = warm
                    got[warm] = rule.mask(build(c), c["item"])
                diff += int((got[False] != got[True]).sum())
                lps += got[True].size
                n += 1
        print(f"{f}: {n} masks so far, {diff} differing LPs", flush=True)
    WholeBinEquilibrium.warm = True
    print(f"{n} masks, {lps} LPs: {diff} differ")
    sys.exit(0)

rng = np.random.default_rng(int(sys.argv[1]) if len(sys.argv) > 1 else 3)
rule = get_rule("stacking_tree")
cases = []
for R in (10, 50, 100):
    for i in range(15):
        b = random_bin(rng, size=(R, R, R), n_items=int(rng.integers(10, 35)),
                       rule="centroid" if i % 2 else "stacking_tree")
        cases.append((b, rng.integers(1, 6, 3) * (R // 10)))
masks = {}
for warm in (False, True):
    WholeBinEquilibrium.warm = warm
    for _ in range(2):  # the first pass compiles and warms caches
        t0 = time.perf_counter()
        masks[warm] = [rule.mask(b.copy(), item) for b, item in cases]
        t = time.perf_counter() - t0
    print(f"{'warm-started model' if warm else 'fresh model per LP'}: "
          f"{t * 1e3 / len(cases):.2f} ms per mask (mean of {len(cases)})")
WholeBinEquilibrium.warm = True
diff = sum(int((a != b).sum()) for a, b in zip(masks[False], masks[True]))
print(f"masks differ in {diff} of {sum(a.size for a in masks[True])} LPs")
