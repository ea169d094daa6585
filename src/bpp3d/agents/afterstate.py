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

from bpp3d.agents.policy import coarse_heights, lattice_factor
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

    def factor(self, bin_size) -> int:
        """The lattice factor f of a bin f× as fine as the network's grid in every side (1:
        its own grid); ``ValueError`` for another bin."""
        c = self.cfg
        return lattice_factor(bin_size, (c.L, c.W, c.H), "the after-state network values")

    def heightmaps(self, bins: list) -> np.ndarray:
        """The bins' height maps on the network's grid, (B, L, W): a bin f× as fine in every
        dimension gives its block maxima ÷ f, rounded up; another bin is a ``ValueError``."""
        b = bins[0]
        f = self.factor((b.L, b.W, b.H))
        hms = np.stack([x.heightmap for x in bins])
        return hms if f == 1 else coarse_heights(hms, f)

    def score(self, bins: list) -> np.ndarray:
        """The values of the after-state ``bins`` (Bin objects), (B,): one batched pass."""
        return self.values(self.heightmaps(bins))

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


def _play(lookahead, seqset, choose, *, rule: str, episodes: int | None, seed: int,
          fallback=None, progress=None) -> None:
    """The decision loop of :func:`collect` and :func:`collect_td`: play ``lookahead`` (a
    ``CriticLookahead``) on the first ``episodes`` sequences of ``seqset`` (episode i seeded by
    ``seed + i``). At each decision with candidates the bin holds, ``choose(i, bins, volume)``
    gets their after-state bins and returns the index of the one played. Where none is held
    (the lookahead's own fallback) the env steps and ``fallback(i, env, volume)`` is told."""
    from bpp3d.env.env import OnlineBPPEnv
    from bpp3d.env.generator import sequence_with_volumes

    env = OnlineBPPEnv(bin_size=seqset.bin_size, sequences=seqset, stability=rule)
    lookahead.bind(env)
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
            if not cand:  # nothing the bin holds: the lookahead's own fallback
                obs, _, done, trunc, _ = env.step(proposed[0])
                done = done or trunc
                if fallback:
                    fallback(i, env, volume)
                continue
            j = choose(i, lookahead.play(b, item, volume, cand), volume)
            obs, _, done, trunc, _ = env.step(cand[j])
            done = done or trunc
        if progress:
            progress(i + 1, n)


def collect(lookahead, seqset, *, rule: str = "stacking_tree", episodes: int | None = None,
            samples: int = 32, explore: float = 0.1, seed: int = 0, progress=None) -> dict:
    """Play ``lookahead`` (a ``CriticLookahead``) on the first ``episodes`` sequences of
    ``seqset`` and record every decision's feasible candidates: their after-state height maps
    ``hm`` (int8; int16 for bins over 127 cells high), the judge's value ``v`` over
    ``samples`` next-item draws, and the decision index ``g``. The episode goes on with the
    best-valued candidate, or with a random one in an ``explore`` share of the decisions
    (seeded by ``seed``)."""
    rng = np.random.default_rng(seed)
    dtype = np.int8 if seqset.bin_size[2] <= 127 else np.int16  # the heights, in cells
    L, W = seqset.bin_size[:2]
    # the height maps go into chunks of 4096, not one small array each: tens of thousands of
    # small long-lived buffers among the judge's large short-lived ones fragment the heap
    # (the process grew by ~6 MB an episode that way)
    chunks, fill = [np.empty((4096, L, W), dtype)], 0
    v, g = [], []
    decision = 0

    def choose(i, bins, volume):
        nonlocal fill, decision
        b = bins[0]
        val = lookahead.judge(bins, lookahead.draw((b.L, b.W, b.H), samples), lookahead.env.rule)
        for c, x in zip(bins, val):
            if fill == len(chunks[-1]):
                chunks.append(np.empty_like(chunks[-1]))
                fill = 0
            chunks[-1][fill] = c.heightmap
            fill += 1
            v.append(float(x))
            g.append(decision)
        decision += 1
        return int(rng.integers(len(bins))) if rng.random() < explore else int(np.argmax(val))

    _play(lookahead, seqset, choose, rule=rule, episodes=episodes, seed=seed,
          progress=progress and (lambda i, n: progress(i, n, len(v))))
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


# --- TD(λ) on the network's own choices -------------------------------------------------------
#
# The fit above copies a judge, so it is bounded by that judge's choices. `train_td` instead
# trains the network on the returns of the policy it defines (fitted value iteration on
# after-states, as TD-Gammon did): the lookahead plays by argmax A(s'_a) (ε-greedy), and the
# target of each chosen after-state X_t is the λ-return
#
#     G_t = r_{t+1} + (1 − λ) max_a A(s'_{t+1,a}) + λ G_{t+1},   G = 0 after the last decision,
#
# with r the env's reward for the next placement, α · vol / bin volume (section 3.3, the
# collision-free term left out as in the judge) and A the network before the iteration's fit.


def collect_td(lookahead, net: AfterstateNet, seqset, *, rule: str = "stacking_tree",
               explore: float = 0.1, seed: int = 0, alpha: float = 10.0) -> list[list[tuple]]:
    """Play ``lookahead`` on ``seqset`` choosing by ``net`` (a random candidate in an
    ``explore`` share of the decisions, seeded by ``seed``). Per episode, per decision: the
    candidates' after-state height maps ((k, L, W); int8, int16 for bins over 127 cells
    high), the index played and its reward
    ``alpha`` · volume / bin volume (a fallback step: its one resulting bin)."""
    rng = np.random.default_rng(seed)
    bv = float(np.prod(seqset.bin_size))
    dtype = np.int8 if seqset.bin_size[2] <= 127 else np.int16  # the heights, in cells
    episodes: list[list[tuple]] = [[] for _ in range(len(seqset))]

    def choose(i, bins, volume):
        hms = net.heightmaps(bins).astype(dtype)
        v = net.values(hms)
        j = int(rng.integers(len(bins))) if rng.random() < explore else int(np.argmax(v))
        episodes[i].append((hms, j, alpha * volume / bv))
        return j

    def fallback(i, env, volume):
        episodes[i].append((net.heightmaps([env.state.bin]).astype(dtype), 0,
                            alpha * volume / bv))

    _play(lookahead, seqset, choose, rule=rule, episodes=None, seed=seed, fallback=fallback)
    return episodes


def td_targets(net: AfterstateNet, episodes: list[list[tuple]], lam: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """The chosen after-states of ``episodes`` (:func:`collect_td`'s) and their λ-returns
    under ``net`` (module comment above): arrays (N, L, W) and (N,)."""
    X, G = [], []
    for ep in episodes:
        T = len(ep)
        if T == 0:
            continue
        m = [float(net.values(h).max()) for h, _, _ in ep]
        gs, g = [0.0] * T, 0.0
        for t in range(T - 2, -1, -1):
            g = ep[t + 1][2] + (1 - lam) * m[t + 1] + lam * g
            gs[t] = g
        for t in range(T):
            X.append(ep[t][0][ep[t][1]])
            G.append(gs[t])
    return np.stack(X), np.asarray(G, np.float32)


def fit_td(net: AfterstateNet, X: np.ndarray, G: np.ndarray, rng: np.random.Generator, *,
           epochs: int = 2, lr: float = 1e-4, batch: int = 256) -> float:
    """Regress ``net`` (in place) on targets ``G`` of after-states ``X``: ``epochs`` passes
    of Adam at ``lr``, the bins mirrored in x and y at random; the mean training loss."""
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    Xt, Gt = torch.as_tensor(X), torch.as_tensor(G)
    net.train()
    total, steps = 0.0, 0
    for _ in range(epochs):
        for idx in np.array_split(rng.permutation(len(X)), max(1, len(X) // batch)):
            x = Xt[idx]
            if rng.random() < 0.5:
                x = x.flip(1)
            if rng.random() < 0.5:
                x = x.flip(2)
            loss = F.mse_loss(net(x), Gt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total, steps = total + float(loss.detach()), steps + 1
    net.eval()
    return total / max(steps, 1)


def train_td(lookahead, net: AfterstateNet, dataset: str, *, iterations: int, episodes: int,
             bin_size, heldout, rule: str = "stacking_tree", lam: float = 0.7,
             lr: float = 1e-4, explore: float = 0.1, buffer: int = 4, epochs: int = 2,
             seed: int = 30_000, nonunit: bool = False, save=None,
             progress=None) -> list[dict]:
    """``iterations`` rounds of: ``episodes`` fresh ``dataset`` sequences played by
    :func:`collect_td` (sequences ``datasets.generate(dataset, episodes, bin, seed + it,
    nonunit=nonunit)``,
    choices seeded by ``seed + 1000 · it``), the λ-returns of the last ``buffer`` rounds'
    episodes under the network as it stands, :func:`fit_td`, and ``heldout()``: the greedy
    lookahead's held-out utilization (%) and decision ms (the caller evaluates: this layer
    does not import the evaluation loop, which imports the registry). ``lookahead`` decides by
    ``net`` (its ``after``), trained in place. ``save(net, row, best)`` after each round
    (``best``: the held-out figure is the best so far, the start's included). Returns the
    rows (round 0: the start)."""
    from bpp3d.core import datasets

    lookahead.after = net
    rng = np.random.default_rng(0)
    u, ms = heldout()
    rows = [{"iter": 0, "heldout": u, "ms": ms}]
    if progress:
        progress(rows[-1])
    best, buf = u, []
    for it in range(1, iterations + 1):
        t0 = time.perf_counter()
        ss = datasets.generate(dataset, episodes, bin_size, seed + it, nonunit=nonunit)
        buf = (buf + [collect_td(lookahead, net, ss, rule=rule, explore=explore,
                                 seed=seed + 1000 * it)])[-buffer:]
        X, G = td_targets(net, [e for b in buf for e in b], lam)
        loss = fit_td(net, X, G, rng, epochs=epochs, lr=lr)
        u, ms = heldout()
        rows.append({"iter": it, "heldout": u, "ms": ms, "loss": loss, "n": len(X),
                     "G_mean": float(G.mean()), "seconds": time.perf_counter() - t0})
        if progress:
            progress(rows[-1])
        if save:
            save(net, rows[-1], u > best)
        best = max(best, u)
    return rows
