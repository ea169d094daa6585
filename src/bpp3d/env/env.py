"""``bpp3d/OnlineBPP-v0``: the online packing MDP of section 3.1 as a Gymnasium environment.

Observation: ``heightmap`` (L×W), ``boxes`` (k×3, the current item first, zero-padded; the
key was ``items`` before, see :class:`~bpp3d.env.types.Observation`) and ``mask`` (2×L×W).
Reward 10·l·w·h/(L·W·H) per placed item (section 3.3). The episode ends when the current item
has no feasible placement or the sequence runs out; an infeasible action ends it with reward
0 and ``info["invalid"] = True``.

Two action spaces, both with sb3-contrib's ``action_masks()``:

- ``"multidiscrete"`` (``bpp3d/OnlineBPP-v0``): ``(o, x, y)`` in ``MultiDiscrete([2, L, W])``;
  its masks are per-dimension marginals only (see :meth:`OnlineBPPEnv.action_masks`).
- ``"flat"`` (``bpp3d/OnlineBPP-flat-v0``): ``Discrete(2·L·W)``, action
  ``np.ravel_multi_index((o, x, y), (2, L, W))``; its mask is the exact joint mask, so a
  masked policy (MaskablePPO) never samples an infeasible action.

Placement drift (``drift_cm``, ``drift_prob``, ``corrections``; :mod:`bpp3d.env.drift`): the
box may land whole cells off the chosen LP, as a robot's does, and the observation, mask and
reward follow where it landed; ``info["drift"]`` is that offset ``[dx, dy]`` in cells and
``info["corrections"]`` how often the box was taken back (``corrections + 1`` when it
finally went exactly to the plan). A grid-level model (whole cells,
stochastic rounding below one cell); the planning service's fine twin
(:mod:`bpp3d.service.pallet`) is the real-pose one. Off by default.
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from bpp3d.core.bin import Bin, check_bin_size, oriented
from bpp3d.env.drift import DriftModel
from bpp3d.env.generator import SequenceGenerator, sequence_with_volumes
from bpp3d.env.reward import PackingReward
from bpp3d.env.types import BOXES, Observation, State
from bpp3d.stability.rules import get_rule


ACTION_SPACES = ("multidiscrete", "flat")


def item_mask(rule, bin: Bin, item, mass: float, out: np.ndarray | None = None,
              z_out: np.ndarray | None = None) -> np.ndarray:
    """The env's mask of ``item`` of ``mass`` on ``bin`` under ``rule`` (the env's and every
    bin-by-bin planner's one definition). At uniform density the mass is the item's true
    volume."""
    return rule.mask(bin, item, out, z_out, mass=float(mass))


def env_options(bin_size, resolution, lookahead, action_space) -> tuple:
    """``(bin size, k, flat)`` from the options every bpp3d env takes, checked: ``resolution``
    R (if given) makes the bin R×R×R, ``lookahead`` k ≥ 1, ``action_space`` one of
    :data:`ACTION_SPACES`."""
    if resolution is not None:
        bin_size = (resolution, resolution, resolution)
    size = check_bin_size(bin_size)
    if int(lookahead) < 1:
        raise ValueError(f"lookahead must be ≥ 1, got {lookahead}")
    if action_space not in ACTION_SPACES:
        raise ValueError(f"unknown action_space {action_space!r}; choose "
                         f"{' or '.join(ACTION_SPACES)}")
    return size, int(lookahead), action_space == "flat"


def observation(bin: Bin, boxes: np.ndarray, mask: np.ndarray) -> Observation:
    """The env's observation of ``bin`` with the visible ``boxes`` (k×3, the current item
    first) and the current item's ``mask``: copies, so a later placement does not change it."""
    return Observation(heightmap=bin.heightmap.copy(), boxes=boxes, mask=mask.copy())


class OnlineBPPEnv(gym.Env):
    """Online 3D-BPP with a feasibility mask (sections 3.1–3.3).

    Options: ``bin_size`` (or ``resolution`` R for R×R×R), ``sequences`` (``rs``, ``cut1``,
    ``cut2``, a file, or a :class:`~bpp3d.core.datasets.SequenceSet`), ``item_set`` ("125",
    "64"), ``nonunit`` sizes, ``lookahead`` k, ``stability`` rule, ``reward_alpha`` and
    ``reward_beta`` (the collision-free term, arm entering from side ``entrance``),
    ``action_space`` ("multidiscrete" or "flat", see the module docstring), ``density``
    (``None``: uniform, mass = true volume; a number or a range ``(lo, hi)`` each item's
    density is drawn from, relative to the reference: its mass weighs in the stacking tree,
    section 3.2; :class:`~bpp3d.core.items.Density`). ``fragile`` (``None``: no limits; a
    triple ``(p, lo, hi)``: each item is fragile with probability ``p`` and then carries at
    most ``c`` × its own mass, ``c`` drawn from ``[lo, hi]``;
    :class:`~bpp3d.core.items.Fragile`): each box is placed with its ``max_load``, which the
    ``stacking_tree`` rule's ``load_limits`` enforce for every later box.
    ``reset(options={"masses": ..., "max_loads": ...})`` gives the masses and limits of a
    given sequence.

    Drift: with probability ``drift_prob`` a box lands up to ``±drift_cm`` (cm on the bin's
    x side taken as 1 m, so ``drift_cm · L / 100`` cells) off its LP in x and y, rounded to
    whole cells stochastically; a landing the rule rejects is placed again, drifting again,
    up to ``corrections`` times, then exactly as planned
    (:class:`~bpp3d.env.drift.DriftModel`). Its randomness is ``np_random``'s, seeded by
    ``reset(seed=...)``; with ``drift_prob=0`` (the default) the env draws nothing and is
    the plain env.
    """

    drift = DriftModel()  # (envs pickled before drift existed unpickle without it)

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}

    def __init__(self, bin_size=(10, 10, 10), sequences="rs", lookahead: int = 1,
                 stability="stacking_tree", reward_alpha: float = 10.0, reward_beta: float = 0.0,
                 entrance: str = "+x", safe_lps: str = "feasible", nonunit: bool = False,
                 render_mode: str | None = None, resolution: int | None = None,
                 item_set: str = "125", action_space: str = "multidiscrete",
                 drift_cm: float = 0.0, drift_prob: float = 0.0, corrections: int = 3,
                 density=None, fragile=None):
        (self.L, self.W, self.H), self.k, self.flat = env_options(bin_size, resolution,
                                                                 lookahead, action_space)
        self.drift = DriftModel(drift_cm, drift_prob, corrections)
        self.rule = get_rule(stability)
        self.reward_fn = PackingReward(reward_alpha, reward_beta, entrance, safe_lps)
        self.generator = SequenceGenerator(sequences, (self.L, self.W, self.H), nonunit, item_set,
                                           density=density, fragile=fragile)
        self.render_mode = render_mode
        side = max(self.L, self.W, self.H)
        self.observation_space = spaces.Dict({
            "heightmap": spaces.Box(0, self.H, (self.L, self.W), dtype=np.int32),
            BOXES: spaces.Box(0, side, (self.k, 3), dtype=np.int32),
            "mask": spaces.Box(0, 1, (2, self.L, self.W), dtype=np.uint8),
        })
        self.action_space = (spaces.Discrete(2 * self.L * self.W) if self.flat
                             else spaces.MultiDiscrete([2, self.L, self.W]))
        self._z = np.empty((2, self.L, self.W), dtype=np.int32)
        self.state: State | None = None
        self.mask_ms = 0.0  # time of the last mask computation, part of a decision's cost

    # -- helpers -------------------------------------------------------------------------
    def _update_mask(self) -> int:
        s = self.state
        if s.done:
            s.mask[:] = 0
            return 0
        t0 = time.perf_counter()
        item_mask(self.rule, s.bin, s.sequence[s.index], s.mass(s.index), s.mask, self._z)
        self.mask_ms = (time.perf_counter() - t0) * 1e3
        return int(s.mask.any())

    def _obs(self) -> Observation:
        s = self.state
        return observation(s.bin, s.visible(), s.mask)

    def _decode(self, action) -> tuple[int, int, int] | None:
        """``(o, x, y)`` of an action of this env's space, None when it is not one."""
        try:
            if self.flat:
                a = np.asarray(action)
                if a.shape != () or not np.issubdtype(a.dtype, np.integer):
                    return None
                a = int(a)
                if not 0 <= a < 2 * self.L * self.W:
                    return None
                return tuple(int(v) for v in np.unravel_index(a, (2, self.L, self.W)))
            o, x, y = action
            o, x, y = int(o), int(x), int(y)
        except (TypeError, ValueError):
            return None
        if not (0 <= o < 2 and 0 <= x < self.L and 0 <= y < self.W):
            return None
        return o, x, y

    def _info(self, **extra) -> dict[str, Any]:
        s = self.state
        info = {"utilization": s.bin.utilization, "items": s.bin.n}
        info.update(extra)
        return info

    # -- Gymnasium API -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``options={"sequence": items[, "volumes": true volumes]}`` packs a
        given sequence, ``{"seqset": S, "index": i}`` sequence i of a set; otherwise the
        generator draws one."""
        super().reset(seed=seed)
        options = options or {}
        if "sequence" in options:
            seq = np.asarray(options["sequence"], dtype=np.int32).reshape(-1, 3)
            vol = np.asarray(options.get("volumes", np.prod(seq.astype(np.float64), axis=1)),
                             dtype=np.float64)
        elif "seqset" in options:
            seq, vol = sequence_with_volumes(options["seqset"], int(options.get("index", 0)))
        else:
            seq, vol = self.generator(self.np_random)
        if "masses" in options:
            mass = np.asarray(options["masses"], dtype=np.float64).reshape(-1).copy()
            if len(mass) != len(seq) or not (mass > 0).all():
                raise ValueError("options['masses'] needs one positive mass per item")
        else:  # drawn after the sequence: without a density the env draws as before
            mass = self.generator.masses(self.np_random, vol)
        if "max_loads" in options:
            lim = np.asarray(options["max_loads"], dtype=np.float64).reshape(-1).copy()
            if len(lim) != len(seq) or not (lim >= 0).all():
                raise ValueError("options['max_loads'] needs one load limit ≥ 0 (inf: none) "
                                 "per item")
        else:  # drawn after the masses: without fragile cartons the env draws as before
            lim = self.generator.max_loads(self.np_random, vol if mass is None else mass)
        self.state = State(Bin(self.L, self.W, self.H), seq, vol, 0,
                           np.zeros((2, self.L, self.W), dtype=np.uint8), self.k, mass, lim)
        self._update_mask()
        return self._obs(), self._info()

    def step(self, action):
        s = self.state
        if s is None:
            raise RuntimeError("call reset() before step()")
        a = self._decode(action)
        if s.done or a is None or not s.mask[a]:
            return self._obs(), 0.0, True, False, self._info(invalid=True)
        o, x, y = a
        item = s.sequence[s.index]
        vol = float(s.volumes[s.index])
        fa, fb, _ = oriented(item, o)
        # where the box lands: the current mask (this item, this bin) says which landings stand
        land = self.drift.land(self.np_random, s.mask[o], x, y, fa, fb)
        s.bin.place(item, o, land.x, land.y, volume=vol,
                    mass=None if s.masses is None else s.mass(s.index),
                    max_load=s.max_load(s.index))
        s.index += 1
        terminated = not self._update_mask()
        reward = self.reward_fn(vol, s.bin.heightmap, self.H, s.mask)
        return self._obs(), reward, terminated, False, self._info(
            drift=[land.dx, land.dy], corrections=land.corrections)

    def reorder(self, j: int) -> Observation:
        """BPP-k *with* re-ordering (the relaxed setting OnlineBPH is compared in, section
        5.6): make the j-th visible item the current one (swapping it with the current item)
        and return the new observation. The paper's own planner never calls this."""
        s = self.state
        if s is None:
            raise RuntimeError("call reset() before reorder()")
        if not 0 <= j < min(self.k, len(s.sequence) - s.index):
            raise ValueError(f"item {j} is not visible (k = {self.k})")
        if j:
            a, b = s.index, s.index + j
            s.sequence[[a, b]] = s.sequence[[b, a]]
            s.volumes[[a, b]] = s.volumes[[b, a]]
            if s.masses is not None:
                s.masses[[a, b]] = s.masses[[b, a]]
            if s.max_loads is not None:
                s.max_loads[[a, b]] = s.max_loads[[b, a]]
            self._update_mask()
        return self._obs()

    def action_masks(self) -> np.ndarray:
        """The action mask in sb3-contrib's convention, bool.

        ``"flat"``: the exact joint mask, length 2·L·W, entry
        ``np.ravel_multi_index((o, x, y), (2, L, W))``; every allowed action is feasible.

        ``"multidiscrete"``: per-dimension marginals ``[o(2) | x(L) | y(W)]`` (a value is
        allowed when *some* feasible placement uses it). They are not the joint mask: a
        triple (o, x, y) whose three values are each allowed can still be infeasible
        together, so a masked policy can sample an action that ends the episode as
        invalid. Use the flat space, or ``obs["mask"]``, for the exact mask."""
        m = self.state.mask
        if self.flat:
            return m.reshape(-1).astype(bool)
        return np.concatenate([m.any(axis=(1, 2)), m.any(axis=(0, 2)), m.any(axis=(0, 1))])

    def render(self):
        if self.render_mode is None:
            return None
        from bpp3d.env import viewer

        if self.render_mode == "ansi":
            return viewer.ansi(self.state.bin)
        return viewer.rgb_array(self.state.bin)
