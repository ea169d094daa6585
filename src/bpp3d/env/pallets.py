"""``bpp3d/MultiPallet-v0``: several open pallets and a stream of boxes (mixed-case
palletizing), as a Gymnasium environment.

A cell has N pallet places, each holding an open pallet (a :class:`~bpp3d.core.bin.Bin`
under the env's rule). Each step the agent puts the current box of the stream on one open
pallet: action ``(p, o, x, y)``. Before a box is shown, the env makes sure some open pallet
takes it: when none does, it closes one by the closing rule (``close``,
:func:`close_key`) and opens a fresh pallet in its place. A box that fits no empty pallet
is skipped (``info["unplaced"]``). The episode ends with the stream; every pallet is closed
then, and pallets that never got a box are not counted.

Observation: ``heightmaps`` (N×L×W), ``boxes`` (k×3: the current box and the next k − 1 of
the stream, zero-padded at its end) and ``mask`` (N×2×L×W, the env's mask of the current box
on each pallet, :func:`bpp3d.env.env.item_mask`).

Reward: the box's volume over the pallet's, less 1 when it goes on an empty pallet, so an
episode's return is ``Σ volumes / pallet volume − pallets used``: the negative of the
pallets it wastes, which is what a cell minimizes (the lower bound on pallets used is the
first term). An infeasible action ends the episode with reward 0 and
``info["invalid"] = True``.

Action spaces as the one-pallet env's: ``"multidiscrete"`` (``MultiDiscrete([N, 2, L,
W])``, per-dimension marginal ``action_masks()``) and ``"flat"``
(``bpp3d/MultiPallet-flat-v0``: ``Discrete(N·2·L·W)``, ``np.ravel_multi_index((p, o, x, y),
(N, 2, L, W))``, exact ``action_masks()``).

Streams: ``reset(seed=s)`` draws stream ``s`` of ``sequences`` (RS items i.i.d., the test
generators' sequences one after another: :func:`bpp3d.env.generator.draw_stream`), ``stream``
boxes long; ``reset(options={"items": ..., "volumes": ...})`` packs a given one. The same
stream and choices give the same pallets as :class:`bpp3d.search.pallets.MultiPalletPlanner`,
which shares :func:`close_key` with this env.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from bpp3d.core.bin import Bin
from bpp3d.env.env import env_options, item_mask
from bpp3d.env.generator import draw_stream
from bpp3d.env.types import BOXES
from bpp3d.stability.rules import get_rule

CLOSE_RULES = ("space", "fullest")  # which open pallet closes when none takes a box


def check_close(close: str) -> str:
    """``close`` if it is a closing rule, else ``ValueError`` naming them."""
    if close not in CLOSE_RULES:
        raise ValueError(f"unknown closing rule {close!r}; choose from {', '.join(CLOSE_RULES)}")
    return close


def room(bin: Bin) -> float:
    """The share of the pallet's volume left above its height map (``space`` closing)."""
    return 1.0 - float(bin.heightmap.sum()) / (bin.L * bin.W * bin.H)


def close_key(bin: Bin, close: str = "space") -> tuple:
    """Sort key of the pallet to close when no open one takes a box, largest first:

    - ``space``: the least room left above its height map (``L·W·H − Σ heightmap``, what a
      robot can still fill from above), then the most packed volume. A pallet whose boxes
      trap empty space under others holds little room though its packed volume is lower,
      while a fuller one with an open corner can still take boxes.
    - ``fullest``: the most packed volume.

    Callers break a remaining tie by opening order, the first opened closing first."""
    if close == "space":
        return (-room(bin), bin.packed_volume)
    return (bin.packed_volume,)


class MultiPalletEnv(gym.Env):
    """N open pallets fed by one stream of boxes (module docstring).

    Options: ``pallets`` N, ``bin_size`` (or ``resolution`` R), ``sequences`` (``rs``,
    ``cut1``, ``cut2``, ...: the stream's generator), ``stream`` boxes an episode,
    ``lookahead`` k (boxes shown), ``stability`` rule, ``close`` rule, ``action_space``."""

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, pallets: int = 2, bin_size=(10, 10, 10), resolution: int | None = None,
                 sequences: str = "rs", stream: int = 1000, lookahead: int = 1,
                 stability="stacking_tree", close: str = "space",
                 action_space: str = "multidiscrete", render_mode: str | None = None):
        (self.L, self.W, self.H), self.k, self.flat = env_options(bin_size, resolution,
                                                                 lookahead, action_space)
        if isinstance(pallets, bool) or int(pallets) != pallets or int(pallets) < 1:
            raise ValueError(f"pallets must be an integer ≥ 1, got {pallets!r}")
        self.n = int(pallets)
        if int(stream) < 1:
            raise ValueError(f"stream must be ≥ 1 boxes, got {stream}")
        self.length = int(stream)
        self.kind = str(sequences)
        self.close_rule = check_close(close)
        self.rule = get_rule(stability)
        self.render_mode = render_mode
        N, L, W, H = self.n, self.L, self.W, self.H
        self.observation_space = spaces.Dict({
            "heightmaps": spaces.Box(0, H, (N, L, W), dtype=np.int32),
            BOXES: spaces.Box(0, max(L, W, H), (self.k, 3), dtype=np.int32),
            "mask": spaces.Box(0, 1, (N, 2, L, W), dtype=np.uint8),
        })
        self.action_space = (spaces.Discrete(N * 2 * L * W) if self.flat
                             else spaces.MultiDiscrete([N, 2, L, W]))
        self._z = np.empty((2, L, W), dtype=np.int32)
        self.bins: list[Bin] = []
        self.ids: list[int] = []

    # -- the stream --------------------------------------------------------------------
    def _fresh(self, slot: int) -> None:
        self.bins[slot] = Bin(self.L, self.W, self.H)
        self.ids[slot] = self.opened
        self.opened += 1

    def _masks(self) -> None:
        item, vol = self.items[self.i], float(self.volumes[self.i])
        for s, b in enumerate(self.bins):
            item_mask(self.rule, b, item, vol, self.mask[s], self._z)

    def _advance(self) -> None:
        """Move to the next box some open pallet takes (closing one if needed), or to the end
        of the stream."""
        while self.i < len(self.items):
            self._masks()
            if self.mask.any():
                return
            item, vol = self.items[self.i], float(self.volumes[self.i])
            if not item_mask(self.rule, Bin(self.L, self.W, self.H), item, vol).any():
                self.unplaced += 1  # fits no empty pallet: it goes elsewhere
                self.i += 1
                continue
            s = max(range(self.n), key=lambda j: (close_key(self.bins[j], self.close_rule),
                                                  -self.ids[j]))
            if self.bins[s].n:
                self.closed.append(self.bins[s].utilization)
            self._fresh(s)
        self.mask[:] = 0

    def _obs(self) -> dict[str, np.ndarray]:
        boxes = np.zeros((self.k, 3), dtype=np.int32)
        nxt = self.items[self.i:self.i + self.k]
        boxes[:len(nxt)] = nxt
        return {"heightmaps": np.stack([b.heightmap for b in self.bins]).astype(np.int32),
                BOXES: boxes, "mask": self.mask.copy()}

    def _info(self, **extra) -> dict[str, Any]:
        return {"box": self.i, "pallets_used": self.used, "closed": list(self.closed),
                "unplaced": self.unplaced, "open_ids": list(self.ids), **extra}

    @property
    def used(self) -> int:
        """Pallets that got a box so far, the open ones included."""
        return len(self.closed) + sum(1 for b in self.bins if b.n)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "items" in options:
            items = np.asarray(options["items"], dtype=np.int32).reshape(-1, 3)
            vols = np.asarray(options.get("volumes", np.prod(items, axis=1)), dtype=np.float64)
            if len(vols) != len(items):
                raise ValueError("volumes must have one entry per item")
        else:
            s = int(seed) if seed is not None else int(self.np_random.integers(2 ** 31))
            items, vols = draw_stream(self.kind, self.length, (self.L, self.W, self.H), s)
        self.items, self.volumes = items, vols
        self.i, self.opened, self.unplaced = 0, 0, 0
        self.closed: list[float] = []
        self.bins = [None] * self.n  # type: ignore[list-item]
        self.ids = [0] * self.n
        for s in range(self.n):
            self._fresh(s)
        self.mask = np.zeros((self.n, 2, self.L, self.W), dtype=np.uint8)
        self._advance()
        return self._obs(), self._info()

    def _decode(self, action) -> tuple[int, int, int, int] | None:
        try:
            if self.flat:
                a = int(np.asarray(action).reshape(()))
                if not 0 <= a < self.action_space.n:
                    return None
                return tuple(int(v) for v in np.unravel_index(
                    a, (self.n, 2, self.L, self.W)))  # type: ignore[return-value]
            p, o, x, y = (int(v) for v in np.asarray(action).reshape(4))
        except (TypeError, ValueError):
            return None
        if not (0 <= p < self.n and 0 <= o < 2 and 0 <= x < self.L and 0 <= y < self.W):
            return None
        return p, o, x, y

    def step(self, action):
        if self.i >= len(self.items):
            raise RuntimeError("step() after the stream ended; call reset()")
        a = self._decode(action)
        if a is None or not self.mask[a]:
            return self._obs(), 0.0, True, False, self._info(invalid=True)
        p, o, x, y = a
        b, pid = self.bins[p], self.ids[p]
        reward = float(self.volumes[self.i]) / (self.L * self.W * self.H) - (b.n == 0)
        b.place(self.items[self.i], o, x, y, volume=float(self.volumes[self.i]))
        self.i += 1
        self._advance()
        done = self.i >= len(self.items)
        if done:
            for j in sorted(range(self.n), key=lambda j: self.ids[j]):
                if self.bins[j].n:
                    self.closed.append(self.bins[j].utilization)
                self.bins[j] = Bin(self.L, self.W, self.H)
        return self._obs(), reward, done, False, self._info(pallet=pid)

    def action_masks(self) -> np.ndarray:
        """sb3-contrib's masks: the exact joint mask for the flat space; for the
        multidiscrete one the per-dimension marginals (pallet, orientation, x, y), which
        can combine into an infeasible action (see the one-pallet env)."""
        m = self.mask
        if self.flat:
            return m.reshape(-1).astype(bool)
        return np.concatenate([m.any(axis=(1, 2, 3)), m.any(axis=(0, 2, 3)),
                               m.any(axis=(0, 1, 3)), m.any(axis=(0, 1, 2))]).astype(bool)

    def render(self):
        if self.render_mode != "ansi":
            return None
        lines = [f"box {self.i}/{len(self.items)} · used {self.used} · closed "
                 f"{len(self.closed)}"]
        for j, b in enumerate(self.bins):
            lines.append(f"pallet {self.ids[j]} (place {j}): {b.n} boxes, "
                         f"{100 * b.utilization:.1f}%, room {100 * room(b):.1f}%")
        return "\n".join(lines)
