"""After-state values for the one-step critic lookahead: E_next V(s'_a) in one forward pass.

``MODEL+critic`` (:mod:`bpp3d.agents.critic`) scores each candidate bin s'_a by the critic
averaged over ``samples`` drawn next items: per candidate, ``samples`` masks and ``samples``
critic states. An *after-state network* maps the height map of s'_a alone to that average,

    A(s'_a) ≈ (1/n) Σ_i [item_i fits on s'_a] · V(s'_a, item_i),

so a decision costs the proposer's pass, the candidates' bin copies and one batched pass of
A over them: no masks. It is fitted by regression, plus a pairwise ranking term within each
decision's candidates (the lookahead needs their order, not their level), on the judge's own
values along episodes of the lookahead (:func:`collect`; ``explore`` of the decisions take a
random candidate, so that the states are not only the teacher's). ``+critic:after=FILE``
uses it (:class:`~bpp3d.agents.critic.CriticConfig`); ``bpp3d fit-after`` makes one.

This is an after-state value (Sutton & Barto, section 6.8) distilled from the critic of
section 3.3; the decision is still BPP-1's, as in the critic lookahead.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from bpp3d.io import atomic_write


@dataclass(frozen=True)
class AfterConfig:
    """The bin's grid (L, W, H) and the network's widths."""

    L: int = 10
    W: int = 10
    H: int = 10
    channels: int = 64
    hidden: int = 256


class AfterstateNet(nn.Module):
    """A(height map) → value: the critic's trunk shape (two 3×3 convolutions, a 1×1 to 16
    channels, one hidden layer), on the height map alone."""

    def __init__(self, cfg: AfterConfig = AfterConfig()):
        super().__init__()
        self.cfg = cfg
        c = cfg.channels
        self.net = nn.Sequential(
            nn.Conv2d(1, c, 3, padding=1), nn.ReLU(), nn.Conv2d(c, c, 3, padding=1), nn.ReLU(),
            nn.Conv2d(c, 16, 1), nn.ReLU(), nn.Flatten(),
            nn.Linear(16 * cfg.L * cfg.W, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, 1))

    def forward(self, heightmaps: torch.Tensor) -> torch.Tensor:
        """(B, L, W) height maps in cells → (B,) values."""
        return self.net(heightmaps.unsqueeze(1).float() / self.cfg.H).squeeze(-1)

    def values(self, heightmaps: np.ndarray) -> np.ndarray:
        """Values of a stack of height maps (numpy in, numpy out), without gradients."""
        with torch.no_grad():
            return self(torch.as_tensor(np.asarray(heightmaps))).numpy()

    def save(self, path, meta: dict | None = None) -> None:
        """Write ``{"after": config, "state_dict", "meta"}`` atomically."""
        ck = {"after": asdict(self.cfg), "state_dict": self.state_dict(), "meta": meta or {}}
        atomic_write(path, lambda f: torch.save(ck, f))

    @classmethod
    def load(cls, path) -> "AfterstateNet":
        """A saved network for inference; ``ValueError`` (one line) for a file that is not one."""
        try:
            ck = torch.load(path, map_location="cpu", weights_only=True)
            net = cls(AfterConfig(**ck["after"]))
            net.load_state_dict(ck["state_dict"])
        except FileNotFoundError:
            raise ValueError(f"no after-state model file {str(path)!r}") from None
        except Exception as e:  # a broken or foreign file
            msg = (str(e).strip() or type(e).__name__).splitlines()[0]
            raise ValueError(f"cannot load after-state model {str(path)!r}: not a file "
                             f"bpp3d fit-after writes ({msg})") from None
        return net.eval()


def collect(lookahead, seqset, *, rule: str = "stacking_tree", episodes: int | None = None,
            samples: int = 32, explore: float = 0.1, seed: int = 0, progress=None) -> dict:
    """Play ``lookahead`` (a ``CriticLookahead``) on the first ``episodes`` sequences of
    ``seqset`` and record every decision's feasible candidates: their after-state height maps
    ``hm`` (int8; int16 for bins over 127 cells high), the judge's value ``v`` over
    ``samples`` next-item draws, and the decision index ``g``. The episode goes on with the
    best-valued candidate, or with a random one in an ``explore`` share of the decisions
    (seeded by ``seed``)."""
    from bpp3d.env.env import OnlineBPPEnv
    from bpp3d.env.generator import sequence_with_volumes

    env = OnlineBPPEnv(bin_size=seqset.bin_size, sequences=seqset, stability=rule)
    lookahead.bind(env)
    rng = np.random.default_rng(seed)
    dtype = np.int8 if seqset.bin_size[2] <= 127 else np.int16  # the heights, in cells
    L, W = seqset.bin_size[:2]
    # the height maps go into chunks of 4096, not one small array each: tens of thousands of
    # small long-lived buffers among the judge's large short-lived ones fragment the heap
    # (the process grew by ~6 MB an episode that way)
    chunks, fill = [np.empty((4096, L, W), dtype)], 0
    v, g = [], []
    decision = 0
    n = len(seqset) if episodes is None else min(int(episodes), len(seqset))
    for i in range(n):
        seq, vol = sequence_with_volumes(seqset, i)
        obs, _ = env.reset(seed=seed + i, options={"sequence": seq, "volumes": vol})
        lookahead.reset(seed + i)
        done = not obs["mask"].any()
        while not done:
            s = env.state
            b, item, volume = s.bin, s.sequence[s.index], float(s.volumes[s.index])
            proposed = [c for c, _ in lookahead.candidates(np.asarray(obs["heightmap"]), item,
                                                           np.asarray(obs["mask"]))]
            cand = [c for c in proposed if b.fits(item, *c)]
            if not cand:  # nothing the bin holds: the lookahead's own fallback, unrecorded
                obs, _, done, trunc, _ = env.step(proposed[0])
                done = done or trunc
                continue
            bins = lookahead.play(b, item, volume, cand)
            val = lookahead.judge(bins, lookahead.draw((b.L, b.W, b.H), samples), env.rule)
            for c, x in zip(bins, val):
                if fill == len(chunks[-1]):
                    chunks.append(np.empty_like(chunks[-1]))
                    fill = 0
                chunks[-1][fill] = c.heightmap
                fill += 1
                v.append(float(x))
                g.append(decision)
            decision += 1
            j = int(rng.integers(len(cand))) if rng.random() < explore else int(np.argmax(val))
            obs, _, done, trunc, _ = env.step(cand[j])
            done = done or trunc
        if progress:
            progress(i + 1, n, len(v))
    chunks[-1] = chunks[-1][:fill]
    return {"hm": np.concatenate(chunks),
            "v": np.asarray(v, np.float32), "g": np.asarray(g, np.int64)}


def concat(parts: list[dict]) -> dict:
    """Several :func:`collect` results as one (decision indices renumbered)."""
    if not parts:
        raise ValueError("no after-states to join")
    g, off = [], 0
    for p in parts:
        g.append(np.asarray(p["g"]) + off)
        off += int(np.asarray(p["g"]).max()) + 1 if len(p["g"]) else 0
    return {"hm": np.concatenate([p["hm"] for p in parts]),
            "v": np.concatenate([p["v"] for p in parts]).astype(np.float32),
            "g": np.concatenate(g)}


def _rank_loss(pred: torch.Tensor, target: torch.Tensor, group: torch.Tensor,
               scale: float = 0.1) -> torch.Tensor:
    """Pairwise logistic loss over the pairs of one decision's candidates that the target
    orders (by more than 1e-3)."""
    pairs = (group[:, None] == group[None, :]) & (target[:, None] - target[None, :] > 1e-3)
    if not bool(pairs.any()):
        return pred.sum() * 0.0
    return F.softplus(-(pred[:, None] - pred[None, :])[pairs] / scale).mean()


def agreement(net: AfterstateNet, data: dict) -> float:
    """The share of decisions with ≥ 2 candidates whose best candidate by ``net`` is the
    judge's best."""
    p = net.values(data["hm"]) if len(data["v"]) else np.zeros(0)
    g, v = data["g"], data["v"]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]]) if len(g) else np.zeros(0, int)
    ends = np.r_[starts[1:], len(g)]
    hit = [np.argmax(p[a:b]) == np.argmax(v[a:b]) for a, b in zip(starts, ends) if b - a > 1]
    return float(np.mean(hit)) if hit else float("nan")


def fit(data: dict, bin_size=(10, 10, 10), *, epochs: int = 12, lr: float = 1e-3,
        rank_weight: float = 1.0, batch: int = 64, val_share: float = 0.1, seed: int = 0,
        progress=None) -> tuple[AfterstateNet, list[dict]]:
    """Fit an :class:`AfterstateNet` to ``data`` (:func:`collect`'s): MSE plus ``rank_weight``
    × the pairwise ranking loss, ``batch`` decisions a step, Adam with the rate annealed by a
    cosine over ``epochs``, the bin mirrored in x and y at random (a bin's value does not
    change under its mirror images). The last ``val_share`` of the decisions are held out;
    each epoch's history row has the training loss, the held-out MSE and :func:`agreement`."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    L, W, H = (int(s) for s in bin_size)
    net = AfterstateNet(AfterConfig(L, W, H))
    g = np.asarray(data["g"])
    if len(g) == 0:
        raise ValueError("no after-states to fit")
    cut = int(np.ceil((g.max() + 1) * (1 - val_share)))
    tr, va = g < cut, g >= cut
    held = {k: np.asarray(data[k])[va] for k in ("hm", "v", "g")}
    hm = torch.as_tensor(np.asarray(data["hm"])[tr])
    v = torch.as_tensor(np.asarray(data["v"])[tr])
    gt = np.asarray(g[tr])
    decisions = np.unique(gt)
    starts = np.searchsorted(gt, decisions)
    ends = np.r_[starts[1:], len(gt)]
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, epochs))
    history = []
    for e in range(epochs):
        t0, total, steps = time.perf_counter(), 0.0, 0
        net.train()
        for chunk in np.array_split(rng.permutation(len(decisions)),
                                    max(1, len(decisions) // batch)):
            idx = np.concatenate([np.arange(starts[c], ends[c]) for c in chunk])
            x = hm[idx]
            if rng.random() < 0.5:
                x = x.flip(1)
            if rng.random() < 0.5:
                x = x.flip(2)
            y = v[idx]
            p = net(x)
            loss = F.mse_loss(p, y) + rank_weight * _rank_loss(p, y, torch.as_tensor(gt[idx]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            total, steps = total + float(loss.detach()), steps + 1
        sched.step()
        net.eval()
        row = {"epoch": e + 1, "loss": total / max(steps, 1), "seconds": time.perf_counter() - t0}
        if len(held["v"]):
            row["val_mse"] = float(np.mean((net.values(held["hm"]) - held["v"]) ** 2))
            row["val_agreement"] = agreement(net, held)
        history.append(row)
        if progress:
            progress(row)
    return net.eval(), history
