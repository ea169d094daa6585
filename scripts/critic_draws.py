#!/usr/bin/env python
"""Which next items the critic lookahead averages over (an experiment, docs/RESULTS.md
"Agent"): `scripts/critic_draws.py DATASET SEED N MODEL [--samples K]`.

`MODEL+critic` scores each candidate by the critic averaged over K next items drawn uniformly
from the 125 types. On CUT sequences the next item is not uniform: cut pieces are larger on
average, and their mix changes along the sequence. Here the draws are instead the items at the
next position of K fresh sequences of DATASET (a pool of 4000 from
`datasets.generate(DATASET, 4000, 10, 55_555)`, disjoint from the test and held-out sets;
a pool sequence that is shorter gives a uniform draw). Both run on the held-out set of
scripts/heldout.py under $STABILITY (default the `stacking_tree` default), episode i's draws
seeded 7 + i; prints both means and the paired difference.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.agents.critic import CriticConfig, CriticLookahead
from bpp3d.stability.rules import get_rule


class PoolDraws(CriticLookahead):
    """The lookahead with next items drawn from the generator at the next position."""

    def __init__(self, base, cfg, pool):
        super().__init__(base, cfg)
        self.pool = pool

    def draw(self, bin_size, n):
        t = self.env.state.index + 1
        uni = super().draw(bin_size, n)
        rows = self.rng.integers(len(self.pool), size=n)
        return np.array([self.pool[r][t] if len(self.pool[r]) > t else u
                         for r, u in zip(rows, uni)], np.int32)


def episode(pol, env, seqset, ep: int) -> float:
    """Utilization of search policy ``pol`` (bound to ``env``) on sequence ``ep``, its next-item
    draws seeded 7 + ep (as scripts/critic_greedy.py)."""
    pol.reset(7 + ep)
    pol.bind(env)
    obs, _ = env.reset(options={"seqset": seqset, "index": ep})
    done = False
    while not done:
        obs, _, done, _, _ = env.step(pol.act(obs))
    return env.state.bin.utilization


def run(pol, env, seqset):
    return np.array([100 * episode(pol, env, seqset, ep) for ep in range(len(seqset))])


def main(argv):
    K = 16
    if "--samples" in argv:
        i = argv.index("--samples")
        K, argv = int(argv[i + 1]), argv[:i] + argv[i + 2:]
    if len(argv) != 4:
        sys.exit(__doc__)
    kind, seed, n, model = argv[0], int(argv[1]), int(argv[2]), argv[3]
    val = datasets.generate(kind, n, 10, 10_000 + seed)
    pool = datasets.generate(kind, 4000, 10, 55_555)
    pool = [np.asarray(pool[i], np.int32) for i in range(len(pool))]
    env = OnlineBPPEnv(bin_size=(10, 10, 10),
                       stability=get_rule(os.environ.get("STABILITY", "stacking_tree")))
    net = get_policy(model)
    cfg = CriticConfig(samples=K)
    u = run(CriticLookahead(net, cfg), env, val)
    p = run(PoolDraws(net, cfg, pool), env, val)
    d = p - u
    print(f"{kind} {model} K={K}: uniform draws {u.mean():.2f}%, generator draws {p.mean():.2f}% "
          f"({d.mean():+.2f} ± {d.std(ddof=1) / np.sqrt(len(d)):.2f})", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
