"""Fragile cartons end to end (issue 26): pack RS pallets with per-box densities and fragile
cartons, replay each in Bullet (the whole pallet built and pre-settled: does it stand, and
every limited box's top load against its ``max_load``), with the rule's load limits on and
off. ``--replay`` adds ``bpp3d physics-check``'s box-by-box stability replay (slower).

    PYTHONPATH=src python scripts/fragile_loads.py --policy br --episodes 100 --out DIR
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bpp3d.core import datasets
from bpp3d.evaluate import evaluate, placements_jsonl
from bpp3d.stability.physics import LOAD_TOL, check_record, check_record_loads


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="br")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--density", default="0.25,4")
    ap.add_argument("--fragile", default="0.3,0.5,3")
    ap.add_argument("--rules", nargs="+",
                    default=["stacking_tree", "stacking_tree:load_limits=0"],
                    help="rules, space-separated (a rule's options are comma-separated)")
    ap.add_argument("--tol", type=float, default=LOAD_TOL)
    ap.add_argument("--replay", action="store_true")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    dens = tuple(float(v) for v in a.density.split(","))
    frag = tuple(float(v) for v in a.fragile.split(","))
    ss = datasets.generate("rs", a.episodes, (10, 10, 10), a.seed)
    tag = a.policy.replace(":", "-")
    for rule in a.rules:
        t0 = time.time()
        r = evaluate(a.policy, ss, rule=rule, episodes=a.episodes, seed=a.seed, record=True,
                     density=dens, fragile=frag)
        name = f"{tag}__{rule.replace(':', '-').replace('=', '')}"
        (a.out / f"{name}.jsonl").write_text(placements_jsonl(r["episodes"], (10, 10, 10)))
        rows = []
        for i, e in enumerate(r["episodes"]):
            rec = {"bin": (10, 10, 10), "placements": e.placements}
            lc = check_record_loads(rec, tol=a.tol)
            rows.append({"pallet": i, "boxes": len(e.placements), "util": e.utilization,
                         "stands": lc.stands,
                         "stable": check_record(rec).stable if a.replay else None,
                         "limited": lc.limited,
                         "over": list(lc.over_boxes), "over_tol": list(lc.over_tol_boxes),
                         "worst_ratio": lc.worst_ratio,
                         "ratios": [[j, float(lc.loads[j]), float(lc.max_loads[j])]
                                    for j in lc.over_boxes]})
        s = {"policy": a.policy, "rule": rule, "episodes": a.episodes, "seed": a.seed,
             "density": dens, "fragile": frag, "tol": a.tol,
             "utilization_mean": float(np.mean([x["util"] for x in rows])),
             "stands": sum(x["stands"] for x in rows),
             "stable": sum(x["stable"] for x in rows) if a.replay else None,
             "limited": sum(x["limited"] for x in rows),
             "over": sum(len(x["over"]) for x in rows),
             "over_tol": sum(len(x["over_tol"]) for x in rows),
             "pallets_over": sum(bool(x["over"]) for x in rows),
             "pallets_over_tol": sum(bool(x["over_tol"]) for x in rows),
             "seconds": time.time() - t0, "rows": rows}
        (a.out / f"{name}.json").write_text(json.dumps(s, indent=1) + "\n")
        print(name, {k: v for k, v in s.items() if k != "rows"}, flush=True)


if __name__ == "__main__":
    main()
