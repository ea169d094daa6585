"""A trained network as a packing policy: ``act(obs) -> (o, x, y)``, greedy over feasible LPs."""

from __future__ import annotations

import numpy as np
import torch

from bpp3d.agents.heuristics import Policy
from bpp3d.agents.networks import ActorCritic, NetConfig, state_tensor


class NetPolicy(Policy):
    name = "net"

    def __init__(self, model: ActorCritic, H: int | None = None, greedy: bool = True):
        self.model = model.eval()
        self.H = H or model.cfg.H
        self.greedy = greedy

    @classmethod
    def load(cls, path) -> "NetPolicy":
        ck = torch.load(path, map_location="cpu", weights_only=True)
        model = ActorCritic(NetConfig(**ck["net"]))
        model.load_state_dict(ck["model"])
        p = cls(model)
        p.name = str(path)
        return p

    def act(self, obs):
        s = state_tensor(np.asarray(obs["heightmap"])[None], np.asarray(obs["items"])[None],
                         np.asarray(obs["mask"])[None], self.H)
        m = torch.as_tensor(np.asarray(obs["mask"])[None], dtype=torch.bool)
        with torch.no_grad():
            a = (self.model.greedy(s, m) if self.greedy
                 else self.model(s, m, greedy=False)["action"])[0]
        return int(a[0]), int(a[1]), int(a[2])

    def value(self, heightmap, items, masks) -> float:
        """The critic V(s), averaged over ``items`` (k×3) as the current item on the same
        height map; ``masks`` (k×2×L×W) their feasibility masks there (lookahead search)."""
        K = len(items)
        hm = np.repeat(np.asarray(heightmap)[None], K, axis=0)
        s = state_tensor(hm, np.asarray(items)[:, None, :], np.asarray(masks), self.H)
        with torch.no_grad():
            return float(self.model.value(s).mean())

