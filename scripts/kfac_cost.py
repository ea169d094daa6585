#!/usr/bin/env python
"""Regenerates the K-FAC step costs of docs/results/agent.md (resolution section).

Seconds per K-FAC step of the MLP-head network on random states:
`scripts/kfac_cost.py R POOL [d|u]` (resolution, NetConfig.pool, decomposed or unified).

Twelve steps of 80 states (16 envs × 5 steps), one thread; each printed as (step total, of
which ``optimizer.step()``). Steps 1 and 11 refresh the factors' inverses (every 10). Only
the trunk and the critic are in the loss: it measures the trunk's factors."""

import sys
import time

import torch

from bpp3d.agents.kfac import KFACOptimizer
from bpp3d.agents.networks import ActorCritic, NetConfig

torch.set_num_threads(1)
R, pool = int(sys.argv[1]), int(sys.argv[2])
space = "unified" if sys.argv[3:4] == ["u"] else "decomposed"
m = ActorCritic(NetConfig(R, R, R, 64, 256, True, action_space=space, pool=pool))
opt = KFACOptimizer(m, lr=0.25, kl_clip=1e-4, inverse="cholesky")
print(sum(p.numel() for p in m.parameters()), "parameters")
s = torch.rand(80, 6, R, R)
ts = []
for _ in range(12):
    t = time.perf_counter()
    h = m.trunk(m.stem(s))
    loss = h.pow(2).mean() + m.critic(h).mean()
    opt.zero_grad()
    with opt.fisher_stats():
        loss.backward(retain_graph=True)
    opt.zero_grad()
    loss.backward()
    t1 = time.perf_counter()
    opt.step()
    ts.append((round(time.perf_counter() - t, 2), round(time.perf_counter() - t1, 2)))
print(ts)
