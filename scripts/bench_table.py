#!/usr/bin/env python
"""Regenerates the bench-scene tables of docs/results/speed.md from `bpp3d bench --json F`.

Usage: scripts/bench_table.py F."""

import json
import sys

b = json.load(open(sys.argv[1]))
print("| rule | 10×10 ms | 100×100 ms | reference 10×10 ms | reference 100×100 ms |")
print("|---|---|---|---|---|")
for r, d in b["mask_ms"].items():
    ref = b["reference_mask_ms"].get(r, {})
    f = (lambda v: f"{v:.4f}" if v is not None else "–")
    print(f"| `{r}` | {d['10']:.4f} | {d['100']:.3f} | {f(ref.get('10'))} | "
          f"{f(ref.get('100'))} |")
print()
print(f"Scene: {b['scene_items']['10']} items packed at 10×10 and {b['scene_items']['100']} at "
      "100×100 (DBLF, RS items), mask of a 3×2×2 (30×20×20) item.")
print()
e = b["env_steps_per_s"]
print(f"Env steps/s with random feasible actions (`centroid` rule, resets included): "
      f"{e['10']:,.0f} at 10×10, {e['100']:,.0f} at 100×100.")
print()
print("| bin operation, µs | 10×10 | 100×100 |")
print("|---|---|---|")
for k, name in (("copy", "copy"), ("place_undo", "place + undo"),
                ("copy_with_tree", "copy, stacking tree attached"),
                ("place_undo_with_tree", "place + undo, stacking tree attached")):
    print(f"| {name} | {b['bin_ops_us']['10'][k]:.1f} | {b['bin_ops_us']['100'][k]:.1f} |")
