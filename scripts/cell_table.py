"""Markdown table of `bpp3d cell` results: python scripts/cell_table.py runs/cell/*.json"""

import json
import sys

rows = []
for f in sys.argv[1:]:
    d = json.load(open(f))
    c = d["config"]
    pol = d["server"]["policy"] + ("" if d["server"].get("support", "levels") == "levels"
                                   else f" (twin: {d['server']['support']} tops)")
    rows.append((f, pol, c["cell_cm"], "non-unit" if c["nonunit"] else "unit",
                 f"±{c['drift_cm']:g} cm, p={c['drift_prob']:g}" if c["drift_prob"] else "none",
                 c["episodes"], d))
print("| policy | grid | items | drift | pallets | utilization | items | physics-stable pallets "
      "| collision rate | latency median / p99 (ms) | size error mean / max (cm) | reports refused |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|")
for f, pol, cell, items, drift, ep, d in sorted(rows, key=lambda r: (r[1], r[3] != "unit", r[4] != "none", -r[2])):
    grid = int(round(100 / cell))
    st = d["physics_stable_bins"]
    print(f"| {pol} | {grid}×{grid} | {items} | {drift} | {ep} | "
          f"{100 * d['utilization_mean']:.1f}% ± {100 * d['utilization_std']:.1f} | "
          f"{d['items_mean']:.1f} | {'–' if st is None else f'{100 * st:.0f}%'} | "
          f"{100 * d['collision_rate']:.1f}% | {d['latency_ms']['median']:.1f} / "
          f"{d['latency_ms']['p99']:.1f} | {d['size_error_cm']['mean']:.2f} / "
          f"{d['size_error_cm']['max']:.2f} | {d.get('rejected_reports', 0)} |")
