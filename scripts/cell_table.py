"""Regenerates the cell table of docs/results/cell.md.

Usage: python scripts/cell_table.py runs/cell/*.json"""

import json
import os
import sys

rows = []
for f in sys.argv[1:]:
    d = json.load(open(f))
    c, srv = d["config"], d["server"]
    pol = srv["policy"]
    tag = os.path.basename(f)
    robust = srv.get("drift_tolerance_cm") or ("-robust-" in tag and 5)
    rule = srv.get("stability", "stacking_tree")
    notes = [n for n in (f"drift tolerance {robust:g} cm" if robust else "",
                         f"rule {rule}" if rule != "stacking_tree" else "",
                         "slide" if c.get("slide") else "",
                         "no corrections" if c.get("corrections", 0) == 0 else "",
                         f"twin: {srv['support']} tops" if srv.get("support", "levels") != "levels"
                         else "",
                         f"plan on {srv['plan_on']}" if srv.get("plan_on", "auto") != "auto"
                         else "") if n]
    rows.append((pol, ", ".join(notes), c["cell_cm"], "non-unit" if c["nonunit"] else "unit",
                 f"±{c['drift_cm']:g} cm, p={c['drift_prob']:g}" if c["drift_prob"] else "none",
                 c["episodes"], d))
print("| policy | options | grid | items | drift | pallets | utilization | items | "
      "physics-stable pallets | corrections per pallet | collision rate | "
      "latency median / p99 (ms) | reports refused |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for pol, notes, cell, items, drift, ep, d in sorted(
        rows, key=lambda r: (r[0], -r[2], r[3] != "unit", r[4] != "none", r[1])):
    grid = int(round(100 / cell))
    st = d["physics_stable_bins"]
    se = 100 * d["utilization_std"] / max(1, ep - 1) ** 0.5
    print(f"| {pol} | {notes or 'default'} | {grid}×{grid} | {items} | {drift} | {ep} | "
          f"{100 * d['utilization_mean']:.1f}% ± {se:.1f} | "
          f"{d['items_mean']:.1f} | {'–' if st is None else f'{100 * st:.0f}%'} | "
          f"{d.get('corrections_per_pallet', 0):.2f} | "
          f"{100 * d['collision_rate']:.1f}% | {d['latency_ms']['median']:.1f} / "
          f"{d['latency_ms']['p99']:.1f} | {d.get('rejected_reports', 0)} |")
