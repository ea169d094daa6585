#!/usr/bin/env python
"""Regenerates the heuristic tables of docs/results/heuristics.md (`bpp3d evaluate --json` files).

Usage: scripts/table.py DIR [DIR...]."""

import json
import sys
from pathlib import Path

POLICIES = ["dblf", "hm", "br", "brf", "bph", "lsah", "random"]
DATASETS = ["rs", "cut1", "cut2"]

rows = {}
for d in sys.argv[1:]:
    for f in Path(d).glob("*.json"):
        s = json.loads(f.read_text())
        if "policy" in s and "utilization_mean" in s:
            rows[(s["stability"], s["resolution"], s["dataset"], s["policy"])] = s
for rule, res in sorted({(k[0], k[1]) for k in rows}):
    print(f"\n**{rule}**, {res}×{res}×{res}, 2000 sequences each: utilization % (items), "
          f"decision ms median / p99\n")
    print("| policy | " + " | ".join(DATASETS) + " | decision ms (RS) |")
    print("|---|" + "---|" * (len(DATASETS) + 1))
    for p in POLICIES:
        cells = []
        for ds in DATASETS:
            s = rows.get((rule, res, ds, p))
            cells.append(f"{100 * s['utilization_mean']:.1f} ({s['items_mean']:.1f})" if s else "–")
        s = rows.get((rule, res, "rs", p))
        t = f"{s['decision_ms_median']:.3f} / {s['decision_ms_p99']:.3f}" if s else "–"
        print(f"| {p} | " + " | ".join(cells) + f" | {t} |")
