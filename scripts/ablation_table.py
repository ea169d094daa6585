#!/usr/bin/env python
"""Regenerates the ablation and resolution tables of docs/results/agent.md.

Usage: scripts/ablation_table.py DIR (the runs of scripts/ablation.sh).

Per run: held-out utilization (100 RS sequences, greedy, the training rule) at each
evaluation, the best, the network's parameters and the measured seconds per update
(rollout + update of 16 envs × 5 steps, from the run's own wall time), and the best
checkpoint's utilization on the 2000 RS test sequences (DIR/VARIANT.test.json) when there."""

import json
import sys
from pathlib import Path

import torch

from bpp3d.agents.actor_critic.train import TrainConfig
from bpp3d.agents.networks import ActorCritic

rows = []
for d in sorted(Path(sys.argv[1]).iterdir()):
    ck = d / "checkpoint.pt"
    if not ck.exists():
        continue
    c = torch.load(ck, weights_only=True)
    cfg = TrainConfig(**{k: v for k, v in c["config"].items() if k in TrainConfig.__annotations__})
    h = c["state"]["history"]
    n_par = sum(p.numel() for p in ActorCritic(cfg.net()).parameters())
    upd = cfg.envs * cfg.n_steps
    # wall time per update, evaluation time included (the same for every run); a resumed
    # run's clock restarts at the resume, so its segments are summed
    minutes, last = 0.0, 0.0
    for r in h:
        if r["minutes"] < last:
            minutes += last
        last = r["minutes"]
    minutes += last
    s_per_upd = 60 * minutes / (h[-1]["step"] / upd) if h else float("nan")
    curve = " → ".join(f"{100 * r['eval_utilization']:.1f}" for r in h)
    t = d.parent / f"{d.name}.test.json"
    test = "–"
    if t.exists():
        s = json.loads(t.read_text())
        s = s.get("summary", s)
        test = f"{100 * s['utilization_mean']:.1f} ({s['items_mean']:.1f})"
    rows.append((d.name, curve, 100 * c["state"]["best"], h[-1]["step"] if h else 0, n_par,
                 s_per_upd, test))
print("| variant | held-out utilization % per evaluation | best % | test % (items) | steps "
      "| parameters | s per update |")
print("|---|---|---|---|---|---|---|")
for name, curve, best, steps, n_par, spu, test in rows:
    print(f"| {name} | {curve} | {best:.1f} | {test} | {steps:,} | {n_par:,} | {spu:.3f} |")
