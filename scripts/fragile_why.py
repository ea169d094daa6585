"""Why a box is over its limit in Bullet with the rule's load limits on: for each such box of a
``scripts/fragile_loads.py`` result, its tree load (the rule's estimate), Bullet's and its
limit, and whether its load is statically determinate (scripts/mass_agreement.py).

    PYTHONPATH=src python scripts/fragile_why.py DIR/br__stacking_tree
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from bpp3d.core.bin import Bin
from bpp3d.stability.physics import load_placements_jsonl
from bpp3d.stability.rules import TREE_MARGIN
from bpp3d.stability.stacking_tree import StackingTree

sys.path.insert(0, str(Path(__file__).parent))
from mass_agreement import _determinate  # noqa: E402


def main() -> None:
    stem = Path(sys.argv[1])
    res = json.loads(Path(f"{stem}.json").read_text())
    recs = load_placements_jsonl(f"{stem}.jsonl")
    det_n = ind_n = 0
    ratios = []
    for row in res["rows"]:
        if not row["over"]:
            continue
        ps = recs[row["pallet"]]["placements"]
        b = Bin(*recs[row["pallet"]]["bin"])
        for p in ps:
            b.place(p["item"], p["orientation"], p["pos"][0], p["pos"][1],
                    mass=p.get("mass"), max_load=p.get("max_load"))
        t = StackingTree.build(b, TREE_MARGIN, 0.0, True)
        det = _determinate(t, b.n)
        for j, bullet, lim in row["ratios"]:
            det_n += bool(det[j])
            ind_n += not det[j]
            ratios.append((bullet / lim, float(t.load[j]) / lim))
            print(f"pallet {row['pallet']:3d} box {j:2d}: limit {lim:7.2f} tree {t.load[j]:7.2f}"
                  f" bullet {bullet:7.2f} ({100 * (bullet / lim - 1):+.1f}%) "
                  f"{'determinate' if det[j] else 'indeterminate'}")
    r = np.array(ratios)
    print(f"{len(r)} over: {det_n} determinate, {ind_n} indeterminate; bullet/limit median "
          f"{np.median(r[:, 0]):.3f} max {r[:, 0].max():.3f}; tree/limit max {r[:, 1].max():.3f}")


if __name__ == "__main__":
    main()
