"""Stable-Baselines3 models as packing policies (``--policy sb3:PATH.zip``).

A model trained on ``bpp3d/OnlineBPP-flat-v0`` (``Discrete(2·L·W)``, sb3-contrib's
MaskablePPO, see examples/maskable_ppo.py) picks the flat action with the exact joint mask,
deterministically; :class:`SB3Policy` maps it back to ``(o, x, y)``.
"""

from __future__ import annotations

import numpy as np

from bpp3d.agents.heuristics import Policy
from bpp3d.env.types import BOXES, visible


class SB3Policy(Policy):
    """Any object with SB3's ``predict(obs, action_masks=..., deterministic=...)`` (a
    MaskablePPO model) trained on the flat env, as a policy: ``act`` passes the observation
    and the flat mask, and unravels the action over ``(2, L, W)``. ``observation_space``
    (default: the model's) fixes the grid it plays and the boxes it sees."""

    name = "sb3"

    def __init__(self, model, observation_space=None, name: str = "sb3"):
        self.sb3 = model  # not ``model``: the service reads a bpp3d network's grid there
        space = observation_space if observation_space is not None else \
            getattr(model, "observation_space", None)
        self.grid = None  # (L, W, H) the model was trained on, when its space says so
        self.k = None     # boxes it sees
        if space is not None:
            hm = space["heightmap"]
            self.grid = (*hm.shape, int(np.max(hm.high)))
            self.k = int(space[BOXES].shape[0])
        self.name = name

    @classmethod
    def load(cls, path) -> "SB3Policy":
        """A MaskablePPO ``.zip`` (sb3-contrib), on the CPU."""
        from sb3_contrib import MaskablePPO

        return cls(MaskablePPO.load(str(path), device="cpu"), name=f"sb3:{path}")

    def factor(self, bin_size) -> int:
        """1 when the bin is the model's grid; ``ValueError`` otherwise (an SB3 network has a
        fixed input size)."""
        size = tuple(int(v) for v in bin_size)
        if self.grid is not None and size != self.grid:
            raise ValueError(f"model {self.name!r} plays {'×'.join(map(str, self.grid))} "
                             f"bins, not {'×'.join(map(str, size))}")
        return 1

    def act(self, obs) -> tuple[int, int, int]:
        mask = np.asarray(obs["mask"])
        flat = mask.reshape(-1).astype(bool)
        if not flat.any():  # nothing fits: any action ends the episode
            return 0, 0, 0
        if self.grid is not None and mask.shape[1:] != self.grid[:2]:
            raise ValueError(f"model {self.name!r} plays {self.grid[0]}×{self.grid[1]} "
                             f"grids, not {mask.shape[1]}×{mask.shape[2]}")
        boxes = np.asarray(visible(obs), dtype=np.int32)
        if self.k is not None and len(boxes) != self.k:  # the boxes it was trained to see
            out = np.zeros((self.k, 3), dtype=np.int32)
            out[:min(self.k, len(boxes))] = boxes[:self.k]
            boxes = out
        x = {"heightmap": np.asarray(obs["heightmap"], dtype=np.int32), BOXES: boxes,
             "mask": mask.astype(np.uint8)}
        action, _ = self.sb3.predict(x, action_masks=flat, deterministic=True)
        a = int(np.asarray(action).reshape(-1)[0])
        o, x_, y = np.unravel_index(a, mask.shape)
        return int(o), int(x_), int(y)
