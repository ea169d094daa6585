"""A trained network as a packing policy: ``act(obs) -> (o, x, y)``, greedy over feasible LPs.

A model plays bins of its own grid, or bins whose sides are an integer multiple f of it (a
10×10 model on a 100×100 bin, f = 10) on the *coarse lattice*: it sees the block maxima of the
height map (÷ f, rounded up), the item's sides ÷ f rounded up and the fine mask at the lattice
points, and its choice (o, x, y) is played at (o, f·x, f·y). Block maxima make the coarse
resting height of an aligned footprint exact, and the fine mask judges every move, so only
feasible placements come out; when no lattice point is feasible it takes the fine grid's first
feasible LP (the item fits only off the lattice)."""

from __future__ import annotations

import numpy as np
import torch

from bpp3d.agents.heuristics import Policy
from bpp3d.agents.networks import ActorCritic, NetConfig, state_tensor
from bpp3d.env.types import visible


class NetPolicy(Policy):
    name = "net"

    def __init__(self, model: ActorCritic, H: int | None = None, greedy: bool = True):
        self.model = model.eval()
        self.H = H or model.cfg.H
        self.greedy = greedy
        self.channels_last = False

    @classmethod
    def load(cls, path) -> "NetPolicy":
        """A checkpoint for inference. Its weights are kept channels-last (NHWC), as are the
        states fed to it: oneDNN's convolutions run faster so on a CPU (``bpp3d bench`` times
        both); the values agree to float rounding."""
        ck = torch.load(path, map_location="cpu", weights_only=True)
        model = ActorCritic(NetConfig(**ck["net"]))
        model.load_state_dict(ck["model"])
        p = cls(model.to(memory_format=torch.channels_last))
        p.channels_last = True
        p.name = str(path)
        return p

    def state(self, hm, it, mk) -> torch.Tensor:
        s = state_tensor(hm, it, mk, self.H)
        return s.contiguous(memory_format=torch.channels_last) if self.channels_last else s

    def factor(self, bin_size) -> int:
        """The lattice factor f of a bin for this model (1: its own grid). ``ValueError`` when
        the bin is not an integer multiple of the model's grid in all three sides."""
        cfg = self.model.cfg
        return lattice_factor(bin_size, (cfg.L, cfg.W, self.H), f"model {self.name!r} plays")

    def act(self, obs):
        return self.act_batch([obs])[0]

    def act_batch(self, obs_list) -> list[tuple[int, int, int]]:
        """``act`` for several observations in one forward pass (lookahead search)."""
        hm = np.stack([np.asarray(o["heightmap"]) for o in obs_list])
        it = np.stack([np.asarray(visible(o)) for o in obs_list])
        mk = np.stack([np.asarray(o["mask"]) for o in obs_list])
        f, hm, it, mk_c = self._view(hm, it, mk)
        s = self.state(hm, it, mk_c)
        m = torch.as_tensor(mk_c, dtype=torch.bool)
        with torch.no_grad():
            a = (self.model.greedy(s, m) if self.greedy
                 else self.model(s, m, greedy=False)["action"])
        out = [(int(o), int(x), int(y)) for o, x, y in a.tolist()]
        if f > 1:
            out = [_lift(a, mk[i], mk_c[i], f) for i, a in enumerate(out)]
        return out

    def _view(self, hm: np.ndarray, it: np.ndarray, mk: np.ndarray):
        """(f, height maps, items, masks) as the network sees them: as given on its own grid,
        else on the coarse lattice of factor f."""
        L, W = hm.shape[1:]
        if (L, W) == (self.model.cfg.L, self.model.cfg.W):
            return 1, hm, it, mk
        f = self.factor((L, W, self.H * (L // self.model.cfg.L)))
        return (f, *coarse_view(hm, it, mk, f))

    def values(self, heightmaps, items, masks) -> np.ndarray:
        """``value`` of several height maps (n×L×W) with the same k items, ``masks``
        (n×k×2×L×W): one forward pass over the n·k states, the mean over k per map."""
        n, K = len(heightmaps), len(items)
        hm = np.repeat(np.stack([np.asarray(h) for h in heightmaps]), K, axis=0)
        it = np.tile(np.asarray(items)[:, None, :], (n, 1, 1))
        _, hm, it, mk = self._view(hm, it, np.concatenate([np.asarray(m) for m in masks]))
        s = self.state(hm, it, mk)
        with torch.no_grad():
            return self.model.value(s).view(n, K).mean(1).numpy()

    def value(self, heightmap, items, masks) -> float:
        """The critic V(s), averaged over ``items`` (k×3) as the current item on the same
        height map; ``masks`` (k×2×L×W) their feasibility masks there (lookahead search)."""
        return float(self.values([heightmap], items, [masks])[0])


def coarse_view(hm: np.ndarray, items: np.ndarray, mask: np.ndarray, f: int):
    """Batched observations (B×L×W height maps, B×k×3 items, B×2×L×W masks) on the lattice of
    factor f: block maxima of the heights ÷ f and the item sides ÷ f, both rounded up, and the
    mask at the lattice points (L, W multiples of f)."""
    it_c = -(-np.asarray(items).astype(np.int64) // f)
    return coarse_heights(hm, f), it_c, np.asarray(mask)[:, :, ::f, ::f]


def lattice_factor(bin_size, grid, what: str) -> int:
    """The factor f of a bin f× ``grid`` (L, W, H) in all three sides; ``ValueError``
    ("``what`` L×W×H bins or integer multiples of them, not ...") for another bin."""
    L, W, H = (int(v) for v in bin_size)
    gl, gw, gh = grid
    f = L // gl
    if f < 1 or (L, W, H) != (f * gl, f * gw, f * gh):
        raise ValueError(f"{what} {gl}×{gw}×{gh} bins or integer multiples of them, not "
                         f"{L}×{W}×{H}")
    return f


def coarse_heights(hm: np.ndarray, f: int) -> np.ndarray:
    """Batched height maps (B×L×W) on the lattice of factor f: block maxima ÷ f, rounded up."""
    B, L, W = hm.shape
    blocks = np.asarray(hm).reshape(B, L // f, f, W // f, f).max(axis=(2, 4))
    return -(-blocks.astype(np.int64) // f)


def _lift(a: tuple[int, int, int], mask: np.ndarray, mask_c: np.ndarray, f: int):
    o, x, y = a
    if mask_c[o, x, y]:
        return o, f * x, f * y
    feas = np.argwhere(mask)
    if len(feas) == 0:  # nothing fits: the environment ends the episode on any action
        return o, f * x, f * y
    return tuple(int(v) for v in feas[0])
