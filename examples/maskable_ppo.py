"""Train sb3-contrib's MaskablePPO on bpp3d's exactly masked env, then evaluate it with bpp3d.

    pip install 'bpp3d[sb3]'
    python examples/maskable_ppo.py --steps 20000 --out runs/maskable_ppo.zip
    bpp3d evaluate --policy sb3:runs/maskable_ppo.zip --dataset rs --resolution 10 --episodes 100

The env is ``bpp3d/OnlineBPP-flat-v0``: one ``Discrete(2·L·W)`` action per placement
``np.ravel_multi_index((o, x, y), (2, L, W))``, and ``action_masks()`` is the exact joint mask
of feasible placements under the stability rule, so the agent never tries an infeasible one.
"""

import argparse
import time

import gymnasium as gym
import numpy as np
import torch
from sb3_contrib import MaskablePPO

import bpp3d  # noqa: F401 - registers the bpp3d/... env ids

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--steps", type=int, default=20_000, help="env steps to train")
parser.add_argument("--out", default="maskable_ppo.zip", help="where to save the model")
parser.add_argument("--resolution", type=int, default=10, help="bin R×R×R")
parser.add_argument("--stability", default="stacking_tree", help="feasibility rule")
parser.add_argument("--n-steps", type=int, default=256, help="rollout length per update")
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--threads", type=int, default=1, help="torch threads")
args = parser.parse_args()

torch.set_num_threads(args.threads)
env = gym.make("bpp3d/OnlineBPP-flat-v0", resolution=args.resolution, sequences="rs",
               stability=args.stability)

# MaskablePPO reads env.action_masks() at every step; MultiInputPolicy: one MLP over the
# flattened heightmap (L×W), boxes (k×3) and mask (2×L×W)
model = MaskablePPO("MultiInputPolicy", env, n_steps=args.n_steps,
                    batch_size=min(64, args.n_steps), seed=args.seed, verbose=0, device="cpu")
t0 = time.perf_counter()
model.learn(total_timesteps=args.steps)
print(f"trained {args.steps} steps in {time.perf_counter() - t0:.0f} s")
model.save(args.out)
print(f"saved {args.out}")

# a quick look: a few greedy episodes on the env itself (bpp3d evaluate gives the real figure)
utils = []
for ep in range(5):
    obs, info = env.reset(seed=10_000 + ep)
    done = False
    while not done:
        action, _ = model.predict(obs, action_masks=env.unwrapped.action_masks(),
                                  deterministic=True)
        obs, reward, terminated, truncated, info = env.step(int(action))
        assert not info.get("invalid"), "a masked action was infeasible"
        done = terminated or truncated
    utils.append(info["utilization"])
print(f"greedy utilization over 5 episodes: {100 * np.mean(utils):.1f}%")
