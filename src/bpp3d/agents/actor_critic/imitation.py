"""Warm start by imitation: the actor heads learn a teacher policy's choices, the critic its
returns, before reinforcement learning takes over (``bpp3d train --bc br``).

Not in the paper, which trains from scratch. On two CPU cores ACKTR from scratch plateaus
below the boundary-rule heuristic within the steps we can afford (docs/results/agent.md), so a
run may first copy a heuristic and let the actor-critic improve on it. Flat, in the training
file's style:

1. *Collect*: ``envs`` environments step the teacher's actions. Each state keeps its height
   map, item, mask, the teacher's action and the return from there to the end of its episode
   under the environment's reward (γ = 1), the critic's target.
2. *Fit*: Adam on −log π(a_teacher | s) over the masked factorised heads (the same
   distribution the RL loss uses) plus ½·(V(s) − G)², in minibatches, for ``epochs`` passes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bpp3d.agents.networks import ActorCritic, state_tensor
from bpp3d.agents.vec import BatchEnv
from bpp3d.env.types import visible


@dataclass
class Demos:
    """States visited, the teacher's action in each, and the return to the episode's end."""

    heightmap: np.ndarray   # (N, L, W) int16
    items: np.ndarray       # (N, 1, 3) int16
    mask: np.ndarray        # (N, 2, L, W) bool
    action: np.ndarray      # (N, 3) int64: o, x, y
    ret: np.ndarray         # (N,) float32

    def __len__(self) -> int:
        return len(self.action)

    @staticmethod
    def concat(parts: list["Demos"]) -> "Demos":
        return Demos(*(np.concatenate([getattr(p, f) for p in parts])
                       for f in ("heightmap", "items", "mask", "action", "ret")))


def play(envs: BatchEnv, teacher, episodes: int) -> list[list]:
    """Step ``envs`` (in this process) with ``teacher.act(obs)`` until ``episodes`` episodes
    have ended; each comes back as its states' (height map, item, mask, action, reward). A
    teacher with ``bind(env)`` (a search policy, e.g. ``NAME+critic``) is bound to each env
    before it acts there. Episodes cut off by the end of collection are dropped."""
    n = envs.n
    open_ = [[] for _ in range(n)]  # per env: (hm, item, mask, action, reward) of its episode
    done_eps: list[list] = []
    bind = getattr(teacher, "bind", None)  # a search teacher simulates on each env's own bin
    while len(done_eps) < episodes:
        obs = list(envs._obs)
        labels = []
        for env, o in zip(envs.envs, obs):
            if bind is not None:
                bind(env)
            labels.append(teacher.act(o))
        labels = np.array(labels, dtype=np.int64)
        r, d = envs.step(labels)
        for i, o in enumerate(obs):
            open_[i].append((o["heightmap"], visible(o)[:1], o["mask"], labels[i], r[i]))
            if d[i]:
                done_eps.append(open_[i])
                open_[i] = []
    envs.pop_episodes()
    return done_eps[:episodes]


def collect(envs: BatchEnv, teacher, episodes: int) -> Demos:
    """The teacher's ``episodes`` episodes (``play``) as demonstrations, each state with its
    return to the episode's end (cut-off episodes are dropped: their returns are unknown)."""
    rows = [st for ep in play(envs, teacher, episodes) for st in _with_returns(ep)]
    hm, it, mk, a, g = zip(*rows)
    return Demos(np.asarray(hm, dtype=np.int16), np.asarray(it, dtype=np.int16),
                 np.asarray(mk, dtype=bool), np.asarray(a, dtype=np.int64),
                 np.asarray(g, dtype=np.float32))


def _with_returns(ep: list) -> list:
    g, out = 0.0, []
    for hm, it, mk, a, r in reversed(ep):
        g += float(r)
        out.append((hm, it, mk, a, g))
    return out[::-1]


def fit(model: ActorCritic, demos: Demos, H: int, epochs: int = 10, batch: int = 256,
        lr: float = 1e-3, critic_weight: float = 0.5, seed: int = 0, log=print) -> dict:
    """Minibatch Adam on the imitation loss; returns the last epoch's mean losses and the
    share of training states where the greedy action equals the teacher's."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed)
    N = len(demos)
    stats = {}
    for ep in range(epochs):
        perm = torch.randperm(N, generator=gen).numpy()
        tot_pi = tot_v = hits = 0.0
        for k in range(0, N, batch):
            idx = perm[k:k + batch]
            s = state_tensor(demos.heightmap[idx], demos.items[idx], demos.mask[idx], H)
            m = torch.as_tensor(demos.mask[idx])
            a = torch.as_tensor(demos.action[idx])
            g = torch.as_tensor(demos.ret[idx])
            o = model(s, m, action=a)
            l_pi = -o["logp"].mean()
            l_v = (o["value"] - g).pow(2).mean()
            loss = l_pi + critic_weight * l_v
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            with torch.no_grad():
                hits += float((model.greedy(s, m) == a).all(1).sum())
            tot_pi += l_pi.item() * len(idx)
            tot_v += l_v.item() * len(idx)
        stats = {"epoch": ep + 1, "actor_nll": tot_pi / N, "critic_mse": tot_v / N,
                 "teacher_agreement": hits / N}
        log(stats)
    return stats
