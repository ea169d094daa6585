#!/usr/bin/env python
"""Regenerates the accuracy tables and analyses of docs/results/physics.md (pool, sweep, ...).

The tools read the labelled cases of `bpp3d audit-stability --cases CASES.jsonl`.

  scripts/stability_analysis.py sweep CASES.jsonl RULE [RULE ...]
      every rule's verdict on the same physics labels (agreement, false stable/unstable)
  scripts/stability_analysis.py pool --cases CASES.jsonl [...] --rules RULE [...]
      the same for several draws: false stable / false unstable per draw, and pooled
  scripts/stability_analysis.py explain CASES.jsonl [--rule stacking_tree]
      each disagreement: the candidate's own hull margin, the smallest loaded-centroid margin
      among the items under it, what physics saw move
  scripts/stability_analysis.py relabel CASES.jsonl '{"pos_tol": 0.5}' [--n 600] [--out NEW.jsonl]
      labels again with other PhysicsChecker settings and compares the rules; --out keeps
      the relabelled cases (for `sweep`)
  scripts/stability_analysis.py convergence CASES.jsonl [--n 2000]
      labels again at 240 Hz (50 and 200 solver iterations), and at 960 Hz with 50, 200
      (the default) and 400 iterations, all with the default tolerances: how many labels
      change, and the tilt of stable candidates
  scripts/stability_analysis.py settle CASES.jsonl [CASES.jsonl ...] [--rule R] [--steps 1920,4800]
      the rule's disagreements labelled again without the early exit, settling the given
      numbers of 960 Hz steps: does a label hold when physics runs longer?
  scripts/stability_analysis.py tipping CASES.jsonl [CASES.jsonl ...] [--rule R] [--below 1] [--relabel]
      the rule's stable verdicts by tipping angle (the smallest lean that carries the
      candidate or an item under it past its hull edge) against physics; --relabel labels
      those under BELOW degrees again with more solver iterations and a finer time step
  scripts/stability_analysis.py loads CASES.jsonl [CASES.jsonl ...] [--rule R] [--below 0.16]
      the rule's *stable* verdicts where the candidate or an item under it keeps its loaded
      centroid less than BELOW cell inside its hull: physics' label against that margin and
      the item's load ratio (group mass / own mass) — does a load-dependent margin separate
      the false stables?
  scripts/stability_analysis.py packing [--rule stacking_tree] [--episodes 60]
      DBLF on RS test bins under RULE; for each bin physics rejects, the margins at the
      first unstable placement
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from bpp3d.core import kernels as K
from bpp3d.core.bin import Bin
from bpp3d.stability.rules import get_rule


def load_cases(path):
    return [json.loads(line) for line in open(path) if line.strip()]


def build(case, cache={}):
    key = json.dumps(case["boxes"])
    if key not in cache:
        b = Bin()
        for x, y, z, a, bb, h in case["boxes"]:
            b.place((a, bb, h), 0, x, y)
        cache[key] = b
    return cache[key].copy()


def verdict(rule, case) -> bool:
    return bool(rule.mask(build(case), case["item"])[case["o"], case["x"], case["y"]])


def hull_margin(b, tree, i) -> float:
    """How far box i's loaded centroid lies inside its contact hull (−1: outside; 9: floor)."""
    sups = tree.supports(i)
    if not sups:
        return 9.0
    _, gx, gy = tree.group(b, i)
    rects = np.array([r for _, r, _ in sups], float)
    pts = np.empty((4 * len(rects) + 4, 2))
    if not K.inside_contact(gx, gy, rects, len(rects), 0.0, pts):
        return -1.0
    lo, hi = 0.0, 5.0
    for _ in range(40):
        m = (lo + hi) / 2
        lo, hi = (m, hi) if K.inside_contact(gx, gy, rects, len(rects), m, pts) else (lo, m)
    return lo


def items_below(tree, n) -> set:
    """The items that support box n directly or indirectly."""
    below, stack = set(), [n]
    while stack:
        for s, _, _ in tree.supports(stack.pop()):
            if s not in below:
                below.add(s)
                stack.append(s)
    return below


def margins_after(b, item, o, x, y, rule):
    """Place the candidate; its own margin and the two smallest among the items under it."""
    rule.tree_of(b)
    n = b.n
    b.place(item, o, x, y)
    t = b.tree
    below = items_below(t, n)
    low = sorted((round(hull_margin(b, t, i), 2), i) for i in below)[:2]
    return hull_margin(b, t, n), low, n


def cmd_sweep(a):
    cases = load_cases(a.cases)
    ph = np.array([c["physics"] for c in cases])
    for spec in a.rules:
        r = get_rule(spec)
        v = np.array([verdict(r, c) for c in cases])
        print(f"{spec:40s} agree {np.mean(v == ph):.4f}  false stable {np.sum(v & ~ph):4d}  "
              f"false unstable {np.sum(~v & ph):4d}  (of {len(cases)})")


def cmd_pool(a):
    """False stable / false unstable per draw and pooled, for several rules at once."""
    tot = {spec: [0, 0, 0] for spec in a.rules}
    rules = {spec: get_rule(spec) for spec in a.rules}
    print("draw\t" + "\t".join(a.rules))
    for f in a.cases:
        cases = load_cases(f)
        ph = np.array([c["physics"] for c in cases])
        row = []
        for spec, r in rules.items():
            v = np.array([verdict(r, c) for c in cases])
            fs, fu = int(np.sum(v & ~ph)), int(np.sum(~v & ph))
            t = tot[spec]
            t[0], t[1], t[2] = t[0] + fs, t[1] + fu, t[2] + len(cases)
            row.append(f"{fs}/{fu} ({100 * (1 - (fs + fu) / len(cases)):.2f}%)")
        print(f"{f}\t" + "\t".join(row), flush=True)
    for spec, (fs, fu, n) in tot.items():
        print(f"{spec:40s} pooled over {n}: false stable {fs} ({100 * fs / n:.3f}%), false "
              f"unstable {fu}, agreement {100 * (1 - (fs + fu) / n):.3f}%")


def cmd_explain(a):
    cases = load_cases(a.cases)
    r = get_rule(a.rule)
    for c in cases:
        v = verdict(r, c)
        if v == c["physics"]:
            continue
        b = build(c)
        own, low, n = margins_after(b, c["item"], c["o"], c["x"], c["y"], r)
        moved = "candidate" if c.get("moved_item") == n else c.get("moved_item")
        print(f"{'FS' if v else 'FU'} box {b.boxes[n].tolist()} own margin {own:5.2f} "
              f"lowest below {low} moved {moved} disp {c.get('displacement')} "
              f"tilt {c.get('tilt_deg')}")


def cmd_relabel(a):
    from bpp3d.stability.physics import PhysicsChecker

    cases = load_cases(a.cases)[: a.n]
    labels, last, sc = [], None, None
    with PhysicsChecker(**json.loads(a.settings)) as ck:
        for c in cases:
            key = json.dumps(c["boxes"])
            if key != last:
                sc, last = ck.scene(build(c)), key
            labels.append(sc.label((np.array(c["item"]), c["o"], c["x"], c["y"])))
    ph = np.array([lab.stable for lab in labels])
    if a.out:  # the same cases with the new labels, for `sweep`
        with open(a.out + ".part", "w") as fo:
            for c, lab in zip(cases, labels):
                c = dict(c, physics=bool(lab.stable), moved_item=lab.moved_item,
                         displacement=round(float(lab.max_displacement), 4),
                         tilt_deg=round(float(lab.max_tilt_deg), 3))
                fo.write(json.dumps(c) + "\n")
        os.replace(a.out + ".part", a.out)
    print(f"{a.settings}: {len(ph)} labels, {ph.mean():.3f} stable, "
          f"{np.mean(ph == np.array([c['physics'] for c in cases])):.4f} same as before")
    for name in ("heuristic", "centroid", "stacking_tree"):
        if name in cases[0]:
            v = np.array([c[name] for c in cases])
            print(f"  {name:14s} agree {np.mean(v == ph):.4f}  FS {np.sum(v & ~ph)}  "
                  f"FU {np.sum(~v & ph)}")


def _labels(cases, **settings):
    from bpp3d.stability.physics import PhysicsChecker

    out, last, sc = [], None, None
    with PhysicsChecker(**settings) as ck:
        for c in cases:
            key = json.dumps(c["boxes"])
            if key != last:
                sc, last = ck.scene(build(c)), key
            lab = sc.label((np.array(c["item"]), c["o"], c["x"], c["y"]))
            out.append((lab.stable, lab.max_tilt_deg))
    return np.array([s for s, _ in out]), np.array([t for _, t in out])


def cmd_convergence(a):
    cases = load_cases(a.cases)[: a.n]
    hz240 = dict(time_step=1 / 240, settle_steps=480, check_every=8, min_steps=32)
    lab240_50, _ = _labels(cases, solver_iterations=50, **hz240)  # pybullet's defaults
    lab240, _ = _labels(cases, **hz240)
    lab50, _ = _labels(cases, solver_iterations=50)
    lab, tilt = _labels(cases)  # the default: 960 Hz, 200 solver iterations
    lab400, _ = _labels(cases, solver_iterations=400)
    print(f"{len(cases)} candidates, labels that differ from the default (960 Hz, 200 "
          f"iterations): 240 Hz with 50 iterations (pybullet's defaults) "
          f"{np.sum(lab240_50 != lab)}; 240 Hz with 200 {np.sum(lab240 != lab)}; 960 Hz with 50 "
          f"{np.sum(lab50 != lab)}; 960 Hz with 400 {np.sum(lab400 != lab)}")
    # tilt of the candidates that stay put, without the tilt test (any tilt up to 5°)
    st5, tilt5 = _labels(cases, tilt_tol_deg=5.0)
    print(f"tilt of stable candidates: 99th percentile {np.percentile(tilt[lab], 99):.2f}°, "
          f"max {tilt[lab].max():.2f}°; candidates tilting 1-5° (stable but for the tilt "
          f"test): {int(np.sum(st5 & (tilt5 > 1)))}")


def cmd_settle(a):
    r = get_rule(a.rule)
    cases = [(f, c, verdict(r, c)) for f in a.cases for c in load_cases(f)]
    dis = [(f, c, v) for f, c, v in cases if v != c["physics"]]
    steps = [int(n) for n in a.steps.split(",")]
    labels = {n: _labels([c for _, c, _ in dis], early_exit=False, settle_steps=n) for n in steps}
    print(f"{a.rule}: {len(dis)} disagreements in {len(cases)} cases; physics label "
          f"(max tilt °) with the default protocol, then settling " +
          ", ".join(f"{n} steps" for n in steps) + " without the early exit")
    flips = {n: 0 for n in steps}
    for i, (f, c, v) in enumerate(dis):
        row = [f"{'FS' if v else 'FU'}", f"{'stable' if c['physics'] else 'unstable'} "
               f"({c['tilt_deg']:.2f})"]
        for n in steps:
            st, tilt = labels[n][0][i], labels[n][1][i]
            row.append(f"{'stable' if st else 'unstable'} ({tilt:.2f})")
            flips[n] += int(st == v)
        print("  ".join(row))
    for n in steps:
        print(f"{n} steps: {flips[n]} of {len(dis)} disagreements would turn into agreements")


def _tip_angle(b, t, n, margin):
    """The smallest lean (degrees) that would carry box n or an item under it past the edge
    of its contact hull: atan((loaded-centroid margin − margin) / height of the group's
    centroid above the item's base). Group heights come down the tree's support forces."""
    acc, accm = np.zeros(b.n), np.zeros(b.n)
    gz = np.zeros(b.n)
    for i in range(b.n - 1, -1, -1):  # supporters are placed before what they carry
        m = float(b.mass[i])
        gz[i] = (m * (b.boxes[i, 2] + 0.5 * b.boxes[i, 5]) + acc[i]) / (m + accm[i])
        for s, _, F in t.supports(i):
            acc[s] += F * gz[i]
            accm[s] += F
    best = 90.0
    for i in items_below(t, n) | {n}:
        d = hull_margin(b, t, i)
        if 0 <= d < 9:
            best = min(best, float(np.degrees(np.arctan2(max(d - margin, 0.0),
                                                         gz[i] - b.boxes[i, 2]))))
    return best


def _placed_stable(r, files):
    """Each case of ``files`` that rule ``r`` calls stable: (case, its bin with the candidate
    placed, the candidate's index)."""
    for f in files:
        for c in load_cases(f):
            if verdict(r, c):
                b = build(c)
                r.tree_of(b)
                n = b.n
                b.place(c["item"], c["o"], c["x"], c["y"])
                yield c, b, n


def cmd_tipping(a):
    r = get_rule(a.rule)
    rows = [(_tip_angle(b, b.tree, n, r.margin), c) for c, b, n in _placed_stable(r, a.cases)]
    ph = np.array([c["physics"] for _, c in rows])
    ang = np.array([x for x, _ in rows])
    print(f"{a.rule}: {len(rows)} stable verdicts, {int((~ph).sum())} of them physics-unstable")
    for thr in (0.25, 0.5, 1.0):
        sel = ang < thr
        print(f"  tipping angle < {thr}°: {int(sel.sum())} cases, physics holds "
              f"{int((sel & ph).sum())}, drops {int((sel & ~ph).sum())}")
    near = [c for x, c in rows if x < a.below]
    if not a.relabel or not near:
        return
    old = np.array([c["physics"] for c in near])
    print(f"the {len(near)} with a tipping angle < {a.below}° ({int((~old).sum())} labelled "
          f"unstable in the cases file), labelled again:")
    f1920 = dict(time_step=1 / 1920, settle_steps=3840, check_every=64, min_steps=256)
    for name, st in (("960 Hz, 50 iterations", dict(solver_iterations=50)),
                     ("960 Hz, 200", dict(solver_iterations=200)),
                     ("960 Hz, 400", dict(solver_iterations=400)),
                     ("1920 Hz, 100", dict(solver_iterations=100, **f1920)),
                     ("1920 Hz, 200", dict(solver_iterations=200, **f1920))):
        lab, _ = _labels(near, **st)
        print(f"  {name:22s} unstable {int((~lab).sum()):3d}; unstable → stable "
              f"{int((~old & lab).sum())}, stable → unstable {int((old & ~lab).sum())}")


def cmd_loads(a):
    rows = []
    for c, b, n in _placed_stable(get_rule(a.rule), a.cases):
        t = b.tree
        for i in sorted(items_below(t, n) | {n}):
            m = hull_margin(b, t, i)
            if 0 <= m < a.below:
                rows.append((m, t.group(b, i)[0] / float(b.mass[i]), bool(c["physics"])))
    rows = np.array(rows, dtype=float).reshape(-1, 3)
    print(f"{a.rule}: {len(rows)} (verdict stable, item with margin < {a.below}) pairs")
    edges = [0, 0.06, 0.1, 0.15, a.below]
    for lo, hi in zip(edges, edges[1:]):
        for name, ph in (("physics stable", 1), ("physics unstable", 0)):
            sel = (rows[:, 0] >= lo) & (rows[:, 0] < hi) & (rows[:, 2] == ph)
            q = np.percentile(rows[sel, 1], [0, 50, 100]) if sel.any() else []
            print(f"  margin [{lo:.2f}, {hi:.2f}) {name:17s} {int(sel.sum()):4d}  load ratio "
                  f"min/median/max {' / '.join(f'{v:.2f}' for v in q) or '-'}")


def cmd_packing(a):
    from bpp3d.agents.registry import get_policy
    from bpp3d.core import datasets
    from bpp3d.env.env import OnlineBPPEnv
    from bpp3d.env.generator import sequence_with_volumes
    from bpp3d.evaluate import run_episode
    from bpp3d.stability.physics import PhysicsChecker

    ss = datasets.test_set("rs", 10)
    env = OnlineBPPEnv(stability=a.rule)
    tree = get_rule("stacking_tree")
    fails = 0
    with PhysicsChecker() as ck:
        for ep in range(a.episodes):
            seq, vol = sequence_with_volumes(ss, ep)
            run_episode(env, get_policy("dblf"), seq, vol)
            r = ck.check(env.state.bin)
            if r.first_unstable is None:
                continue
            fails += 1
            c = env.state.bin.copy()
            while c.n > r.first_unstable:
                c.undo()
            p = env.state.bin.placement(r.first_unstable)
            own, low, _ = margins_after(c, p.item, p.orientation, p.pos[0], p.pos[1], tree)
            print(f"bin {ep}: placement {r.first_unstable} {p.pos}+{p.size} own margin "
                  f"{own:.2f}, lowest below {low}, moved {r.moved_items}")
    print(f"{fails} of {a.episodes} bins fail in physics under {a.rule}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("sweep")
    p.add_argument("cases")
    p.add_argument("rules", nargs="+")
    p = sub.add_parser("pool")
    p.add_argument("--cases", nargs="+", required=True)
    p.add_argument("--rules", nargs="+", required=True)
    p = sub.add_parser("explain")
    p.add_argument("cases")
    p.add_argument("--rule", default="stacking_tree")
    p = sub.add_parser("relabel")
    p.add_argument("cases")
    p.add_argument("settings")
    p.add_argument("--n", type=int, default=600)
    p.add_argument("--out", help="write the cases with the new labels here (JSONL)")
    p = sub.add_parser("convergence")
    p.add_argument("cases")
    p.add_argument("--n", type=int, default=2000)
    p = sub.add_parser("settle")
    p.add_argument("cases", nargs="+")
    p.add_argument("--rule", default="stacking_tree")
    p.add_argument("--steps", default="1920,4800")
    p = sub.add_parser("tipping")
    p.add_argument("cases", nargs="+")
    p.add_argument("--rule", default="stacking_tree")
    p.add_argument("--below", type=float, default=1.0)
    p.add_argument("--relabel", action="store_true")
    p = sub.add_parser("loads")
    p.add_argument("cases", nargs="+")
    p.add_argument("--rule", default="stacking_tree")
    p.add_argument("--below", type=float, default=0.16)
    p = sub.add_parser("packing")
    p.add_argument("--rule", default="stacking_tree")
    p.add_argument("--episodes", type=int, default=60)
    a = ap.parse_args()
    {"sweep": cmd_sweep, "pool": cmd_pool, "explain": cmd_explain, "relabel": cmd_relabel, "convergence": cmd_convergence,
     "settle": cmd_settle, "tipping": cmd_tipping, "loads": cmd_loads, "packing": cmd_packing}[a.cmd](a)


if __name__ == "__main__":
    main()
