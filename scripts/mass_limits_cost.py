"""Cost of load limits in the mask: the bench scenes (``bpp3d.bench.bench_scene``) with no
limits against the same scenes with a (never binding) finite ``max_load`` on every box, so
the limited path runs (load checks, no robust-item shortcut) with the same verdicts;
alternating call by call, median of per-round ratios. The default rule checks the limits on
the bound ``U``; ``load_bound=0`` on the tree's split.

    PYTHONPATH=src .venv/bin/python scripts/mass_limits_cost.py
"""
import json
import time

import numpy as np

from bpp3d.bench import bench_scene
from bpp3d.stability.rules import get_rule

out = {}
for R in (10, 100):
    free = bench_scene(R)
    lim = free.copy()
    for i in range(lim.n):
        lim.set_max_load(i, 1e12)
    for name in ("stacking_tree:lp=0", "stacking_tree", "stacking_tree:lp=0,load_bound=0",
                 "stacking_tree:load_bound=0"):
        rule = get_rule(name)
        ratios, t0s, t1s = [], [], []
        for item in ([3, 2, 2], [2, 2, 1], [4, 3, 2], [1, 2, 3]):
            it = np.array(item) * (R // 10)
            m = np.zeros((2, R, R), np.uint8)
            z = np.empty((2, R, R), np.int32)
            assert (rule.mask(free, it) == rule.mask(lim, it)).all()
            n = 50 if R == 10 else 3
            for r in range(40 if R == 10 else 12):
                pair = (free, lim) if r % 2 == 0 else (lim, free)
                ts = []
                for b in pair:
                    t = time.perf_counter()
                    for _ in range(n):
                        rule.mask(b, it, m, z)
                    ts.append((time.perf_counter() - t) / n)
                a, b_ = ts if r % 2 == 0 else ts[::-1]
                t0s.append(a)
                t1s.append(b_)
                ratios.append(b_ / a)
        out[f"{name} @{R}x{R}"] = {"no_limits_ms": round(float(np.median(t0s)) * 1e3, 4),
                                   "limits_ms": round(float(np.median(t1s)) * 1e3, 4),
                                   "ratio_median": round(float(np.median(ratios)), 3)}
        print(name, R, out[f"{name} @{R}x{R}"], flush=True)
print(json.dumps(out))
