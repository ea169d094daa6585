#!/usr/bin/env python
"""Regenerates the k = 1…10 and batched-search tables of docs/results/lookahead.md.

Usage: scripts/lookahead_table.py DIR (the `bpp3d evaluate --json` files in DIR). Files
NAME.cC.json are chunks of one run (e.g. 50 sequences each): their episodes are pooled into
one row NAME, whose decision time is the range of the chunks' medians and the largest of
their p99s (the files keep no single decision times)."""

import json
import math
import re
import sys
from collections import defaultdict
from pathlib import Path

runs = defaultdict(list)
for f in sorted(Path(sys.argv[1]).glob("*.json")):
    runs[re.sub(r"\.c\d+$", "", f.stem)].append(json.loads(f.read_text()))

rows = []
for name, parts in runs.items():
    s = parts[0]
    se = s.get("search") or {}
    util = [u for p in parts for u in p["utilization_per_episode"]]
    items = [i for p in parts for i in p["items_per_episode"]]
    n = len(util)
    mean = sum(util) / n
    sd = math.sqrt(sum((u - mean) ** 2 for u in util) / (n - 1)) if n > 1 else 0.0
    meds = [p["decision_ms_median"] for p in parts]
    lo, hi = f"{min(meds):.0f}", f"{max(meds):.0f}"
    med = lo if lo == hi else f"{lo}–{hi}"
    p99 = max(p["decision_ms_p99"] for p in parts)
    rows.append((s.get("lookahead", 1), name, se.get("method", "–"), se.get("simulations", "–"),
                 se.get("workers", "–"), se.get("node_sampling", "–"), se.get("batch", 1),
                 se.get("virtual_rule", "same"), s, mean, sd / math.sqrt(n), sum(items) / n,
                 med, p99, n))
print("| run | policy | k | search | simulations | workers | batch | node sampling | virtual rule "
      "| utilization % | ± SE | items | decision ms (median / p99) | episodes |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for k, name, m, sims, w, ns, bt, vr, s, mean, sem, items, med, p99, n in sorted(
        rows, key=lambda r: (r[0], r[1])):
    if m == "–":
        sims = w = ns = bt = vr = "–"
    elif m == "brute":
        sims = w = ns = bt = "–"
    pol = "bph (re-ordering)" if s["policy"] == "bph-reorder" else "model"
    print(f"| {name} | {pol} | {k} | {m} | {sims} | {w} | {bt} | {ns} | {vr} | {100 * mean:.1f} "
          f"| {100 * sem:.1f} | {items:.1f} | {med} / {p99:.0f} | {n} |")
