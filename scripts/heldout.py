#!/usr/bin/env python
"""Utilization on a training run's held-out sequences (what `bpp3d train` prints as
eval_utilization): `scripts/heldout.py DATASET SEED POLICY [POLICY ...]`.

The held-out set is `datasets.generate(DATASET, 100, 10, 10_000 + SEED)`, disjoint from the
test sets, so a checkpoint can be picked on it before the one test-set evaluation.
"""

import sys

from bpp3d.core import datasets
from bpp3d.evaluate import evaluate


def main(argv):
    if len(argv) < 3:
        sys.exit(__doc__)
    kind, seed, policies = argv[0], int(argv[1]), argv[2:]
    val = datasets.generate(kind, 100, 10, 10_000 + seed)
    for p in policies:
        s = evaluate(p, val, rule="stacking_tree")["summary"]
        print(f"{p}\t{100 * s['utilization_mean']:.2f}%\t{s['items_mean']:.2f} items")


if __name__ == "__main__":
    main(sys.argv[1:])
