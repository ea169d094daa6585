#!/usr/bin/env python
"""Regenerates the per-batch network cost of docs/results/lookahead.md ("Batched search").

Cost of one greedy decision pass of a model by batch size (one thread, random states):
`scripts/batch_cost.py [POLICY]` (default pretrained:rs-10): what batched lookahead search
(`--search-batch`) buys."""

import sys
import time

import torch

from bpp3d.agents.registry import get_policy

torch.set_num_threads(1)
model = get_policy(sys.argv[1] if len(sys.argv) > 1 else "pretrained:rs-10").model
L, W = model.cfg.L, model.cfg.W
for B in (1, 4, 8, 16, 32, 64):
    s, mask = torch.rand(B, 6, L, W), torch.rand(B, 2, L, W) > 0.3
    with torch.no_grad():
        for _ in range(5):
            model.greedy(s, mask)
        n, t = 50, time.perf_counter()
        for _ in range(n):
            model.greedy(s, mask)
        dt = (time.perf_counter() - t) / n
    print(f"batch {B:3d}: {dt * 1e3:6.2f} ms a pass, {dt * 1e3 / B:.3f} ms a state")
