"""A batch of environments stepped in-process with auto-reset (the rollout side of training).

Our environment step costs tens of microseconds, so for a handful of envs an in-process loop
beats worker processes on two cores.
"""

from __future__ import annotations

import numpy as np

from bpp3d.env.env import OnlineBPPEnv


class BatchEnv:
    """``n`` environments with shared options; ``step`` auto-resets finished ones."""

    def __init__(self, n: int, seed: int = 0, **env_kwargs):
        self.envs = [OnlineBPPEnv(**env_kwargs) for _ in range(n)]
        self.n = n
        self._obs = [e.reset(seed=seed + i)[0] for i, e in enumerate(self.envs)]
        self.episode_util: list[float] = []
        self.episode_items: list[int] = []

    def observations(self):
        o = self._obs
        return (np.stack([x["heightmap"] for x in o]), np.stack([x["items"] for x in o]),
                np.stack([x["mask"] for x in o]))

    def step(self, actions: np.ndarray):
        rewards = np.zeros(self.n, dtype=np.float32)
        dones = np.zeros(self.n, dtype=np.float32)
        for i, (env, a) in enumerate(zip(self.envs, actions)):
            obs, r, term, trunc, info = env.step(tuple(int(v) for v in a))
            rewards[i] = r
            if term or trunc:
                dones[i] = 1.0
                self.episode_util.append(info["utilization"])
                self.episode_items.append(info["items"])
                obs, _ = env.reset()
            self._obs[i] = obs
        return rewards, dones

    def pop_episodes(self) -> tuple[list[float], list[int]]:
        u, k = self.episode_util, self.episode_items
        self.episode_util, self.episode_items = [], []
        return u, k
