#!/usr/bin/env python
"""Regenerates the MLP-against-spatial-heads imitation figures of docs/results/agent.md.

MLP vs spatial heads at imitating a teacher on the same demonstrations:
scripts/imitation_heads.py [EPISODES] [EPOCHS] [TEACHER]

Collects EPISODES teacher episodes (RS, 10×10, `stacking_tree:lp=0,margin=0.05`, 16 envs, seed 123), fits a
fresh network with each kind of head for EPOCHS epochs (same seed) and prints the last epoch's
negative log-likelihood and teacher agreement, and the greedy policy's utilization on the 100
held-out sequences the training runs evaluate on.
"""

import sys

import torch

from bpp3d.agents.actor_critic import imitation
from bpp3d.agents.actor_critic.train import TrainConfig, evaluate_model
from bpp3d.agents.networks import ActorCritic
from bpp3d.agents.registry import get_policy
from bpp3d.agents.vec import BatchEnv
from bpp3d.core import datasets

episodes = int(sys.argv[1]) if len(sys.argv) > 1 else 500
epochs = int(sys.argv[2]) if len(sys.argv) > 2 else 5
teacher = sys.argv[3] if len(sys.argv) > 3 else "br"
torch.set_num_threads(1)
R = 10
envs = BatchEnv(16, seed=123, bin_size=(R, R, R), sequences="rs", stability="stacking_tree:lp=0,margin=0.05",
                reward_beta=0.1, entrance="+x", safe_lps="feasible")
demos = imitation.collect(envs, get_policy(teacher), episodes)
val = datasets.generate("rs", 100, R, 10_000)
for heads in ("mlp", "spatial"):
    cfg = TrainConfig(heads=heads)
    torch.manual_seed(0)
    model = ActorCritic(cfg.net())
    fit = imitation.fit(model, demos, R, epochs=epochs, log=lambda d: None)
    ev = evaluate_model(model.eval(), cfg, val, 100)
    print(f"{heads}: {len(demos)} states, {epochs} epochs: NLL {fit['actor_nll']:.2f}, "
          f"teacher agreement {100 * fit['teacher_agreement']:.1f}%, held-out utilization "
          f"{100 * ev['utilization_mean']:.1f}%")
