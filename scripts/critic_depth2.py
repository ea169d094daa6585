#!/usr/bin/env python
"""Two-item critic lookahead at k = 1 (an experiment, docs/RESULTS.md "Agent"):
`scripts/critic_depth2.py DATASET SEED N MODEL [TOP K1 TOP2 K2]` (default 4 8 2 4).

Depth 1 is `MODEL+critic` (bpp3d.agents.critic). Depth 2 also plays the unknown next item:
for each of the TOP candidates a, K1 next items j are drawn; where j fits, the network's TOP2
best placements of j are played too, and each is scored by the critic averaged over K2
further draws (0 for a draw that fits nowhere). Then
Q(a) = mean_j [j fits ? r_j + max_b V̄(s''_{a,j,b}) : 0], with r_j = 10·vol_j/(L·W·H), the
reward of placing j. Prints depth 1 and depth 2 on the same held-out sequences (the first N
of `datasets.generate(DATASET, N, 10, 10_000 + SEED)`), with their paired difference.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import torch

from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.agents.critic import CriticConfig, CriticLookahead


class Depth2(CriticLookahead):
    def __init__(self, base, top, k1, top2, k2):
        super().__init__(base, CriticConfig(top=top, samples=k1))
        self.top2, self.k2 = top2, k2

    def plan(self, b, item, volume, heightmap, mask, rule):
        cand = self.candidates(heightmap, item, mask)
        if len(cand) == 1:
            return cand[0][0]
        nxt = self.draw((b.L, b.W, b.H), self.cfg.samples)
        nxt2 = self.draw((b.L, b.W, b.H), self.k2)
        norm = 10.0 / (b.L * b.W * b.H)
        q = np.zeros(len(cand))
        rows, bins2 = [], []  # (candidate, draw j, item j) and the bin after both
        for ci, ((o, x, y), _) in enumerate(cand):
            c = b.copy()
            c.place(item, o, x, y, volume=volume)
            for j, it in enumerate(nxt):
                m = rule.mask(c, it, mass=float(np.prod(it.astype(np.float64))))
                if not m.any():
                    continue  # the episode ends there: 0
                for (o2, x2, y2), _ in self.candidates(c.heightmap, it, m)[:self.top2]:
                    c2 = c.copy()
                    c2.place(it, o2, x2, y2)
                    rows.append((ci, j, it))
                    bins2.append(c2)
        if not rows:
            return cand[0][0]
        vbar = self.judge(bins2, nxt2, rule)
        best: dict = {}  # (candidate, j) -> r_j + the best of j's placements
        for (ci, j, it), val in zip(rows, vbar):
            best[ci, j] = max(best.get((ci, j), -np.inf), val + norm * float(np.prod(it)))
        for (ci, _), val in best.items():
            q[ci] += val
        return cand[int(np.argmax(q / self.cfg.samples))][0]


def run(pol, seqset, n, rule):
    env = OnlineBPPEnv(bin_size=tuple(seqset.bin_size), stability=rule)
    out, ms = [], []
    for ep in range(n):
        pol.reset(7 + ep)
        pol.bind(env)
        obs, _ = env.reset(options={"seqset": seqset, "index": ep})
        done = False
        while not done:
            t0 = time.perf_counter()
            a = pol.act(obs)
            ms.append((time.perf_counter() - t0) * 1e3)
            obs, _, done, _, info = env.step(a)
        out.append(100 * info["utilization"])
    return np.array(out), np.array(ms)


def main(argv):
    if len(argv) < 4:
        sys.exit(__doc__)
    kind, seed, n, model = argv[0], int(argv[1]), int(argv[2]), argv[3]
    top, k1, top2, k2 = (int(v) for v in (argv[4:8] or [4, 8, 2, 4]))
    torch.set_num_threads(1)
    rule = os.environ.get("STABILITY", "stacking_tree")
    seqset = datasets.generate(kind, n, 10, 10_000 + seed)
    base = get_policy(model)
    u1, m1 = run(CriticLookahead(base, CriticConfig(top=top, samples=16)), seqset, n, rule)
    print(f"depth 1 (top {top}, 16 samples)\t{u1.mean():.2f}%\tdecision ms median "
          f"{np.median(m1):.1f}", flush=True)
    u2, m2 = run(Depth2(base, top, k1, top2, k2), seqset, n, rule)
    d = u2 - u1
    print(f"depth 2 (top {top}, {k1} samples, top2 {top2}, {k2} samples)\t{u2.mean():.2f}%\t"
          f"{d.mean():+.2f} ± {d.std(ddof=1) / np.sqrt(len(d)):.2f} vs depth 1\tdecision ms "
          f"median {np.median(m2):.1f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
