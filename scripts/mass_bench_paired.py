"""Paired mask timing in one process: a base commit's ``bpp3d`` (copied and renamed
``bpp3d_base``) against this tree's, alternating call by call (order flipped every round) on
the bench scenes (``bpp3d.bench.bench_scene``), four items each; the median of per-round
ratios cancels the drift of a shared machine's load that separate ``bpp3d bench`` runs do not.

    PYTHONPATH=src .venv/bin/python scripts/mass_bench_paired.py cc75258
"""
import os
import re
import subprocess
import sys
import tempfile
import time
import json

import numpy as np

base = sys.argv[1] if len(sys.argv) > 1 else "HEAD"
root = tempfile.mkdtemp(prefix="bpp3d_base_")
subprocess.run(f"git archive {base} src/bpp3d | tar -x -C {root}", shell=True, check=True)
os.rename(f"{root}/src/bpp3d", f"{root}/bpp3d_base")
for d, _, files in os.walk(f"{root}/bpp3d_base"):
    for f in files:
        if f.endswith(".py"):
            path = os.path.join(d, f)
            s = open(path).read()
            s = re.sub(r"\bbpp3d\.(?=[a-z])", "bpp3d_base.", s)
            s = re.sub(r"from bpp3d import", "from bpp3d_base import", s)
            open(path, "w").write(s)
sys.path.insert(0, root)
import bpp3d_base.core.bin as BB  # noqa: E402
import bpp3d_base.stability.rules as BR  # noqa: E402
import bpp3d.core.bin as NB  # noqa: E402
import bpp3d.stability.rules as NR  # noqa: E402
from bpp3d.bench import bench_scene  # noqa: E402


def clone(b, mod):
    c = mod.Bin(b.L, b.W, b.H)
    for i in range(b.n):
        p = b.placement(i)
        c.place(p.item, p.orientation, p.pos[0], p.pos[1], mass=p.mass,
                volume=float(b.volume[i]))
    return c


out = {}
for R in (10, 100):
    b = bench_scene(R)
    bb, nb = clone(b, BB), clone(b, NB)
    for name in ("stacking_tree:lp=0", "stacking_tree"):
        rb, rn = BR.get_rule(name), NR.get_rule(name)
        ratios, tb, tn = [], [], []
        for item in ([3, 2, 2], [2, 2, 1], [4, 3, 2], [1, 2, 3]):
            it = np.array(item) * (R // 10)
            m = np.zeros((2, R, R), np.uint8); z = np.empty((2, R, R), np.int32)
            assert (rb.mask(bb, it) == rn.mask(nb, it)).all()
            n = 50 if R == 10 else 3
            for r in range(40 if R == 10 else 12):
                first, second = ((rb, bb), (rn, nb)) if r % 2 == 0 else ((rn, nb), (rb, bb))
                t0 = time.perf_counter()
                for _ in range(n): first[0].mask(first[1], it, m, z)
                t1 = time.perf_counter()
                for _ in range(n): second[0].mask(second[1], it, m, z)
                t2 = time.perf_counter()
                a_, b_ = (t1 - t0) / n, (t2 - t1) / n
                if r % 2: a_, b_ = b_, a_
                tb.append(a_); tn.append(b_)
                ratios.append(b_ / a_)
        out[f"{name} @{R}x{R}"] = {"base_ms": round(float(np.median(tb)) * 1e3, 4),
                                   "new_ms": round(float(np.median(tn)) * 1e3, 4),
                                   "ratio_median": round(float(np.median(ratios)), 3),
                                   "ratio_iqr": [round(float(np.percentile(ratios, q)), 3) for q in (25, 75)]}
        print(name, R, out[f"{name} @{R}x{R}"], flush=True)
print(json.dumps(out))
