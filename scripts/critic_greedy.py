#!/usr/bin/env python
"""Regenerates the critic-lookahead option table of docs/results/agent.md.

One-step critic lookahead at k = 1:
`scripts/critic_greedy.py DATASET SEED N MODEL TOP [TOP ...] [--samples K] [--tau T]
[--critic MODEL2]`.

For each decision the network's TOP most probable feasible placements are tried on a copy of
the bin; each resulting state is scored by the critic, averaged over K item types drawn
uniformly from the 125 (the next item is unknown at k = 1; a drawn type that fits nowhere
scores 0, as the episode would end), plus T · log π(a). TOP = 1 is the argmax of the joint
π(o, x, y), which is not always the network's greedy choice (o first, then x, then y: what
`bpp3d evaluate` plays).
``--critic MODEL2``: MODEL proposes, MODEL2's critic scores. It runs `MODEL+critic`
(bpp3d.agents.critic) with these options, episode i's next-item draws seeded 7 + i.
Sequences: the held-out set of scripts/heldout.py (the first N of
`datasets.generate(DATASET, N, 10, 10_000 + SEED)`); rule $STABILITY (default the
`stacking_tree` default). Prints mean utilization per TOP and the paired difference to TOP 1.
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


def run(policy, rule, seqset, n, top, K, tau, rng_seed, critic=""):
    """Per-episode utilization and decision times of ``policy+critic`` with these options
    (episode i's draws seeded ``rng_seed + i``)."""
    pol = CriticLookahead(policy, CriticConfig(top=top, samples=K, tau=tau, value=critic),
                          get_policy(critic) if critic else None)
    env = OnlineBPPEnv(bin_size=tuple(seqset.bin_size), stability=rule)
    out, ms = [], []
    for ep in range(n):
        pol.reset(rng_seed + ep)
        pol.bind(env)
        obs, _ = env.reset(options={"seqset": seqset, "index": ep})
        done = False
        while not done:
            t0 = time.perf_counter()
            st = env.state  # plan(), not act(): TOP 1 is then the joint argmax of π
            a = pol.plan(st.bin, st.sequence[st.index], float(st.volumes[st.index]),
                         obs["heightmap"], obs["mask"], env.rule)
            ms.append((time.perf_counter() - t0) * 1e3)
            obs, _, done, _, info = env.step(a)
        out.append(info["utilization"])
    return np.array(out), np.array(ms)


def main(argv):
    K, tau, critic = 16, 0.0, ""
    while any(f in argv for f in ("--samples", "--tau", "--critic")):
        i = min(argv.index(f) for f in ("--samples", "--tau", "--critic") if f in argv)
        if argv[i] == "--samples":
            K = int(argv[i + 1])
        elif argv[i] == "--critic":
            critic = argv[i + 1]
        else:
            tau = float(argv[i + 1])
        del argv[i:i + 2]
    if len(argv) < 5:
        sys.exit(__doc__)
    kind, seed, n, model = argv[0], int(argv[1]), int(argv[2]), argv[3]
    tops = [int(t) for t in argv[4:]]
    torch.set_num_threads(1)
    rule = os.environ.get("STABILITY", "stacking_tree")
    seqset = datasets.generate(kind, n, 10, 10_000 + seed)
    policy = get_policy(model)
    base = None
    for top in tops:
        u, ms = run(policy, rule, seqset, n, top, K, tau, 7, critic)
        u = 100 * u
        base = u if base is None else base
        d = u - base
        se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
        print(f"top {top}\tK {K}\ttau {tau}\t{u.mean():.2f}%\t{d.mean():+.2f} ± {se:.2f} vs top "
              f"{tops[0]}\tdecision ms median {np.median(ms):.1f} p99 "
              f"{np.percentile(ms, 99):.1f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
