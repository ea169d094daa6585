"""Non-uniform mass against Bullet (issue 26): the stacking tree's verdicts and loads.

Random reachable states of the 10×10×10 bin (``rs`` sequences, a random policy under the
default rule, items of density drawn from ``--density``), kept when Bullet finds the state
at rest; candidate LPs of the next item off the floor, each labelled by Bullet with the
item's drawn mass; the rules' verdicts compared with the labels. Loads: every box's load in
the tree against Bullet's contact forces on its top (``Scene.top_loads``).

    PYTHONPATH=src .venv/bin/python scripts/mass_agreement.py --density 0.25,4 --samples 300
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from bpp3d.agents.registry import get_policy
from bpp3d.audit import lifted_candidates
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.stability.physics import PhysicsChecker
from bpp3d.stability.rules import get_rule

RULES = ("stacking_tree:lp=0", "stacking_tree")


def run(density, samples: int, seed: int, per_state: int = 6) -> dict:
    env = OnlineBPPEnv(density=density)
    rules = {name: get_rule(name) for name in RULES}
    none = get_rule("none")
    rng = np.random.default_rng(seed)
    labels, verdicts = [], {n: [] for n in RULES}
    load_err, load_G, load_det = [], [], []
    t0 = time.time()
    i = 0
    with PhysicsChecker() as ck:
        while len(labels) < samples:
            i += 1
            pol = get_policy("random", seed=seed + i)
            pol.reset(seed + i)
            obs, _ = env.reset(seed=seed + i)
            term = False
            for _ in range(int(rng.integers(3, 30))):
                obs, _, term, _, _ = env.step(pol.act(obs))
                if term:
                    break
            s = env.state
            b = s.bin
            if term or b.n == 0:
                continue
            item, mass = np.asarray(obs["boxes"][0]), s.mass(s.index)
            cand = lifted_candidates(none, b, item)
            if not cand:
                continue
            sc = ck.scene(b)
            if not sc.base_label.stable:
                continue
            t = rules["stacking_tree"].tree_of(b)
            tree = t.load[:b.n]
            bullet = sc.top_loads()
            det = _determinate(t, b.n)
            for j in range(b.n):
                if tree[j] > 0 or bullet[j] > 0:
                    load_err.append(abs(bullet[j] - tree[j]))
                    load_G.append(max(tree[j], bullet[j]))
                    load_det.append(det[j])
            masks = {n: r.mask(b.copy(), item, mass=mass) for n, r in rules.items()}
            for k in rng.permutation(len(cand))[:per_state]:
                o, x, y = cand[k]
                labels.append(sc.label((item, o, x, y), mass=mass).stable)
                for n in RULES:
                    verdicts[n].append(bool(masks[n][o, x, y]))
                if len(labels) >= samples:
                    break
    lab = np.array(labels)
    out = {"density": density, "samples": int(len(lab)), "physics_stable": int(lab.sum()),
           "seconds": round(time.time() - t0, 1), "rules": {}}
    for n in RULES:
        v = np.array(verdicts[n])
        out["rules"][n] = {"agreement": float((v == lab).mean()),
                           "false_stable": int((v & ~lab).sum()),
                           "false_unstable": int((~v & lab).sum())}
    rel = np.array(load_err) / np.maximum(np.array(load_G), 1e-9)
    det = np.array(load_det, dtype=bool)
    out["loads"] = {}
    for key, sel in (("all", np.ones(len(rel), bool)), ("determinate", det),
                     ("indeterminate", ~det)):
        r = rel[sel]
        out["loads"][key] = {"boxes": int(len(r))} if not len(r) else {
            "boxes": int(len(r)), "rel_err_median": float(np.median(r)),
            "rel_err_p90": float(np.percentile(r, 90)),
            "within_1pct": float((r <= 0.01).mean()),
            "within_10pct": float((r <= 0.10).mean())}
    return out


def _determinate(tree, n: int) -> np.ndarray:
    """Per box: whether every box whose weight reaches it (transitively) has one support, so
    that its load does not depend on how an indeterminate split is resolved."""
    single = tree.e_cnt[:n] == 1
    above = [set() for _ in range(n)]
    for u in range(n - 1, -1, -1):  # supports come before what they support
        for e in range(int(tree.e_start[u]), int(tree.e_start[u] + tree.e_cnt[u])):
            d = int(tree.e_dst[e])
            above[d] |= above[u] | {u}
    return np.array([all(single[u] for u in above[j]) for j in range(n)], dtype=bool)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--density", default="0.25,4", help="lo,hi or 1 (uniform)")
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    a = ap.parse_args()
    d = tuple(float(v) for v in a.density.split(","))
    res = run(d[0] if len(d) == 1 else d, a.samples, a.seed)
    print(json.dumps(res, indent=1))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
