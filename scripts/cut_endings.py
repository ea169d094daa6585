#!/usr/bin/env python
"""Regenerates the episode-endings table of docs/results/agent.md ("The CUT gap").

Where the space goes when an episode ends (a diagnostic):
`scripts/cut_endings.py DATASET N POLICY [POLICY ...]`.

An episode ends at the first item that fits nowhere. Its bin's volume then splits into what
was packed (the utilization), what lies under the height map but is empty (*trapped*: holes
and overhangs, which no later item can reach) and what lies above the height map (*open*).
Prints the mean of each share, the share of episodes that packed their whole sequence, and
the ending item's mean volume against the sequence's mean item, over the first N held-out
sequences of scripts/heldout.py (`datasets.generate(DATASET, N, 10, 10_000)`), rule
$STABILITY (default `stacking_tree`).
"""

import os
import sys

import numpy as np
import torch

from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.env.env import OnlineBPPEnv


def main(argv):
    if len(argv) < 3:
        sys.exit(__doc__)
    kind, n, names = argv[0], int(argv[1]), argv[2:]
    torch.set_num_threads(1)
    seqset = datasets.generate(kind, n, 10, 10_000)
    env = OnlineBPPEnv(bin_size=tuple(seqset.bin_size),
                       stability=os.environ.get("STABILITY", "stacking_tree"))
    V = float(np.prod(seqset.bin_size))
    for name in names:
        pol = get_policy(name)
        rows = []
        for ep in range(n):
            pol.reset(ep)
            if hasattr(pol, "bind"):
                pol.bind(env)
            obs, _ = env.reset(options={"seqset": seqset, "index": ep})
            done = False
            while not done:
                obs, _, done, _, info = env.step(pol.act(obs))
            s = env.state
            vols = s.volumes
            under = float(s.bin.heightmap.sum()) / V
            u = info["utilization"]
            end = s.index < len(s.sequence)
            rows.append((u, under - u, 1 - under, not end,
                         vols[s.index] / vols.mean() if end else np.nan))
        r = np.array(rows, dtype=float)
        print(f"{name}\tpacked {100 * r[:, 0].mean():.2f}%\ttrapped {100 * r[:, 1].mean():.2f}%"
              f"\topen {100 * r[:, 2].mean():.2f}%\twhole sequence {100 * r[:, 3].mean():.1f}%"
              f"\tending item / mean item volume {np.nanmean(r[:, 4]):.2f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
