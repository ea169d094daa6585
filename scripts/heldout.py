#!/usr/bin/env python
"""Regenerates the held-out figures of docs/results/agent.md and what-did-not-work.md.

Utilization on a training run's held-out sequences (what `bpp3d train` prints as
eval_utilization): `scripts/heldout.py [--resolution R] [--nonunit] DATASET SEED N POLICY [POLICY ...]`.

The held-out set is the first N of `datasets.generate(DATASET, N, R, 10_000 + SEED)` (N = 100
is what a run with the default --eval-episodes sees), disjoint from the test sets, so a
checkpoint can be picked on it before the one test-set evaluation. Each policy's figure is
followed by its mean paired difference to the first policy, with its standard error.
The rule is $STABILITY, default `stacking_tree:lp=0,margin=0.05`: the plain tree the training
runs used (plain `stacking_tree` is the default rule, the tree with the LP rescue, lp=2).
"""

import os
import sys

import numpy as np

from bpp3d.core import datasets
from bpp3d.evaluate import evaluate


def main(argv):
    res, nonunit = 10, False
    while argv[:1] in (["--resolution"], ["--nonunit"]):
        if argv[0] == "--nonunit":
            nonunit, argv = True, argv[1:]
        else:
            res, argv = int(argv[1]), argv[2:]
    if len(argv) < 4:
        sys.exit(__doc__)
    kind, seed, n, policies = argv[0], int(argv[1]), int(argv[2]), argv[3:]
    val = datasets.heldout(kind, n, res, seed, nonunit=nonunit)  # generate(..., 10_000 + seed)
    base = None
    for p in policies:
        r = evaluate(p, val, rule=os.environ.get("STABILITY", "stacking_tree:lp=0,margin=0.05"))
        u = 100 * np.array([e.utilization for e in r["episodes"]])
        base = u if base is None else base
        d = u - base
        se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")  # as paired.py
        print(f"{p}\t{u.mean():.2f}%\t{r['summary']['items_mean']:.2f} items\t"
              f"{d.mean():+.2f} ± {se:.2f} vs {policies[0]}")


if __name__ == "__main__":
    main(sys.argv[1:])
