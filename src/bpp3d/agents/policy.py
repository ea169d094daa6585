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
        return self.act_batch([obs])[0]

    def act_batch(self, obs_list) -> list[tuple[int, int, int]]:
        """``act`` for several observations in one forward pass (lookahead search)."""
        hm = np.stack([np.asarray(o["heightmap"]) for o in obs_list])
        it = np.stack([np.asarray(o["items"]) for o in obs_list])
        mk = np.stack([np.asarray(o["mask"]) for o in obs_list])
        s = state_tensor(hm, it, mk, self.H)
        m = torch.as_tensor(mk, dtype=torch.bool)
        with torch.no_grad():
            a = (self.model.greedy(s, m) if self.greedy
                 else self.model(s, m, greedy=False)["action"])
        return [(int(o), int(x), int(y)) for o, x, y in a.tolist()]

    def values(self, heightmaps, items, masks) -> np.ndarray:
        """``value`` of several height maps (n×L×W) with the same k items, ``masks``
        (n×k×2×L×W): one forward pass over the n·k states, the mean over k per map."""
        n, K = len(heightmaps), len(items)
        hm = np.repeat(np.stack([np.asarray(h) for h in heightmaps]), K, axis=0)
        it = np.tile(np.asarray(items)[:, None, :], (n, 1, 1))
        s = state_tensor(hm, it, np.concatenate([np.asarray(m) for m in masks]), self.H)
        with torch.no_grad():
            return self.model.value(s).view(n, K).mean(1).numpy()

    def value(self, heightmap, items, masks) -> float:
        """The critic V(s), averaged over ``items`` (k×3) as the current item on the same
        height map; ``masks`` (k×2×L×W) their feasibility masks there (lookahead search)."""
        return float(self.values([heightmap], items, [masks])[0])
