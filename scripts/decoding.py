#!/usr/bin/env python
"""Regenerates the greedy-against-joint-argmax figures of docs/results/agent.md.

Greedy o → x → y against the argmax of the joint π(o, x, y) for a network:
`scripts/decoding.py DATASET MODEL [N]`.

`bpp3d evaluate` plays a network greedily head by head: the most probable o, then the most
probable x given o, then y. The joint argmax (`ActorCritic.joint_logp`, as the critic
lookahead ranks its candidates) is not always the same placement. Both play the first N
(default 500) held-out sequences of scripts/heldout.py under the default rule; prints both and
their paired difference.
"""

import sys

import numpy as np
import torch

from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.evaluate import evaluate
from bpp3d.agents.critic import CriticConfig, CriticLookahead


class JointArgmax(CriticLookahead):
    def act(self, obs):
        return self.candidates(np.asarray(obs["heightmap"]), obs["boxes"][0],
                               np.asarray(obs["mask"]))[0][0]


def main(argv):
    if len(argv) not in (2, 3):
        sys.exit(__doc__)
    kind, model, n = argv[0], argv[1], int(argv[2]) if len(argv) == 3 else 500
    torch.set_num_threads(1)
    val = datasets.generate(kind, n, 10, 10_000)
    u = []
    for p in (model, JointArgmax(get_policy(model), CriticConfig(top=1))):
        r = evaluate(p, val, rule="stacking_tree")
        u.append(100 * np.array([e.utilization for e in r["episodes"]]))
    d = u[1] - u[0]
    print(f"{kind} {model}: greedy {u[0].mean():.2f}%, joint argmax {u[1].mean():.2f}% "
          f"({d.mean():+.2f} ± {d.std(ddof=1) / np.sqrt(len(d)):.2f})")


if __name__ == "__main__":
    main(sys.argv[1:])
