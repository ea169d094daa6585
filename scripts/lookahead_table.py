#!/usr/bin/env python
"""Regenerates the k = 1…10 and batched-search tables of docs/results/lookahead.md.

Usage: scripts/lookahead_table.py DIR (the `bpp3d evaluate --json` files in DIR)."""

import json
import sys
from pathlib import Path

rows = []
for f in sorted(Path(sys.argv[1]).glob("*.json")):
    s = json.loads(f.read_text())
    se = s.get("search") or {}
    rows.append((s.get("lookahead", 1), f.stem, se.get("method", "–"), se.get("simulations", "–"),
                 se.get("workers", "–"), se.get("node_sampling", "–"), se.get("batch", 1), s))
print("| run | policy | k | search | simulations | workers | batch | node sampling | utilization % "
      "| items | decision ms (median / p99) | episodes |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|")
for k, name, m, sims, w, ns, bt, s in sorted(rows, key=lambda r: (r[0], r[1])):
    if m == "brute" or m == "–":
        sims = w = ns = bt = "–"
    pol = "bph (re-ordering)" if s["policy"] == "bph-reorder" else "model"
    print(f"| {name} | {pol} | {k} | {m} | {sims} | {w} | {bt} | {ns} | {100 * s['utilization_mean']:.1f} "
          f"| {s['items_mean']:.1f} | {s['decision_ms_median']:.0f} / {s['decision_ms_p99']:.0f} "
          f"| {s['episodes']} |")
