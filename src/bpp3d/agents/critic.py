"""One-step critic lookahead at k = 1: the network's own actor proposes, its critic decides.

The policy sees only the current item, as in BPP-1. Its ``top`` most probable feasible
placements (the joint π(o, x, y) of the three heads) are each played on a copy of the bin,
and each resulting bin is scored by the critic's estimate of what is still to come:

    Q(a) ≈ E_{next item} V(s'_a) + τ · log π(a)

The next item is unknown, so the expectation runs over ``samples`` item types drawn uniformly
from the item set (the same draws for every candidate: common random numbers); a drawn item
that fits nowhere on s'_a scores 0, because the episode would end there. Every placement's
own reward α·vol/(L·W·H) is the same for all a (it is the current item's volume), so it drops
out; the collision-free term (β = 0.1 in training) is left out (at most 0.1, against values
of up to ~7). ``top`` = 1 is the network itself. With a bound environment (``bind(env)``,
which ``evaluate`` does) the candidates are simulated on the environment's own bin under its
rule; the service calls ``plan`` with its pallet's bin instead. Unbound, ``act`` falls back to
the network's greedy choice (so an order search, which places virtual items through ``act``,
would silently run the plain network: ``evaluate`` refuses that combination).

With ``after=`` an after-state network (:mod:`bpp3d.agents.afterstate`), fitted to this
judge's own values, scores the candidates in one pass instead, without draws or masks; with
``keep=N`` its N best go on to the critic's judgement.

This is decision-time search with the learned value, as in the lookahead of section 3.4, but
over placements of one item instead of orders of k items; it uses no knowledge of the sequence
beyond the current item.

It is built from agents alone (a network policy, its heads and critic), so it lives here, beside
the registry that names it ``BASE+critic[:OPTIONS]``; ``bpp3d.search.critic`` re-exports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from bpp3d.agents.fits import NextItemDraws, parse_options, play
from bpp3d.agents.heuristics import FlatBoundaryRule, Policy
from bpp3d.agents.policy import _lift


@dataclass(frozen=True)
class CriticConfig:
    """``top`` candidates, ``samples`` next-item draws, weight ``tau`` of log π, item set;
    ``value``: another model whose critic scores (default: the proposing network's own);
    ``brf``: also the heuristic ``brf``'s best placements, this many (those the network
    does not already propose; in the τ term their log π, or 0 where the network plays a
    coarser grid than the bin's); ``after``: an after-state network's file
    (:mod:`bpp3d.agents.afterstate`) scores the candidates instead of the critic over
    ``samples`` draws: one pass, no masks; ``keep``: with ``after``, its ``keep`` best
    candidates go on to the critic, which picks among them (0: the network decides)."""

    top: int = 4
    samples: int = 16
    tau: float = 0.0
    items: str = "125"
    value: str = ""
    brf: int = 0
    after: str = ""
    keep: int = 0

    def __post_init__(self):
        if int(self.top) < 1:
            raise ValueError(f"critic top must be ≥ 1, got {self.top}")
        if int(self.samples) < 1:
            raise ValueError(f"critic samples must be ≥ 1, got {self.samples}")
        if int(self.brf) < 0:
            raise ValueError(f"critic brf must be ≥ 0, got {self.brf}")
        if self.after and self.value and not self.keep:
            raise ValueError("critic after= and value= are two judges; name one (or keep=N: "
                             "the after-state network's N best go on to value='s critic)")
        if int(self.keep) < 0 or (self.keep and not self.after):
            raise ValueError(f"critic keep={self.keep}: the after-state network's best N "
                             "for the critic to judge, N ≥ 1, with after=")
        if not math.isfinite(float(self.tau)):
            raise ValueError(f"critic tau must be finite, got {self.tau}")
        from bpp3d.core.items import get_spec

        get_spec(self.items)  # fails on an unknown set

    def spec(self) -> str:
        v = f",value={self.value}" if self.value else ""
        v += f",brf={self.brf}" if self.brf else ""
        v += f",after={self.after}" if self.after else ""
        v += f",keep={self.keep}" if self.keep else ""
        return f"top={self.top},samples={self.samples},tau={self.tau:g},items={self.items}{v}"


def parse_critic(opts: str) -> CriticConfig:
    """``CriticConfig`` from ``"top=4,samples=16"`` (any subset of the fields; "" = defaults)."""
    kinds = {"top": int, "samples": int, "tau": float, "items": str, "value": str, "brf": int,
             "after": str, "keep": int}
    return CriticConfig(**parse_options(opts, kinds, "critic", "top=N, samples=N, tau=X, "
                                        "items=SET, value=MODEL, brf=N, after=FILE, "
                                        "keep=N"))


class CriticLookahead(NextItemDraws, Policy):
    """A network policy (``NetPolicy``) that picks among its ``top`` placements by the critic
    (module docstring). Named ``BASE+critic[:OPTIONS]``, e.g. ``pretrained:rs-10+critic``."""

    def __init__(self, base, cfg: CriticConfig | None = None, critic=None, after=None):
        """``critic``: the policy whose critic scores, the one ``cfg.value`` names (the
        registry resolves the name: ``get_policy("BASE+critic:value=MODEL")``); default
        ``base``'s own. ``after``: the after-state network ``cfg.after`` names (default: the
        file ``cfg.after`` loaded; the registry resolves ``after=pretrained:NAME``)."""
        self.check_base(base)
        NextItemDraws.__init__(self)
        self.base, self.cfg = base, cfg or CriticConfig()
        self.items = self.cfg.items
        if self.cfg.value and critic is None:
            raise ValueError(f"critic value={self.cfg.value!r}: pass its policy as critic= "
                             "(bpp3d.agents.registry.get_policy builds both from the name)")
        self.critic = base
        if critic is not None:  # another network's critic scores the candidates
            self.critic = critic
            if not hasattr(self.critic, "model") or \
                    (self.critic.model.cfg.L, self.critic.model.cfg.W, self.critic.H) != \
                    (base.model.cfg.L, base.model.cfg.W, base.H):
                raise ValueError(f"critic value={self.cfg.value!r} must be a network on the "
                                 f"proposing network's grid")
        self.after = after
        if self.cfg.after:
            if after is None:
                from bpp3d.agents.afterstate import AfterstateNet

                self.after = AfterstateNet.load(self.cfg.after)
            c = self.after.cfg
            if (c.L, c.W, c.H) != (base.model.cfg.L, base.model.cfg.W, base.H):
                raise ValueError(f"critic after={self.cfg.after!r} values {c.L}×{c.W}×{c.H} "
                                 f"bins, not the network's {base.model.cfg.L}×"
                                 f"{base.model.cfg.W}×{base.H}")
        self.name = f"{getattr(base, 'name', 'net')}+critic:{self.cfg.spec()}"
        self.env = None

    @staticmethod
    def check_base(base) -> None:
        """Raise ``ValueError`` unless ``base`` is a network policy with a discrete action
        space (the critic lookahead ranks its joint π over placements)."""
        if not hasattr(base, "model"):
            raise ValueError("critic lookahead needs a trained network policy (pretrained:NAME "
                             "or a .pt file)")
        if base.model.cfg.action_space == "continuous":
            raise ValueError("critic lookahead needs a discrete action space, not continuous")

    def bind(self, env) -> None:
        self.env = env

    def reset(self, seed: int | None = None) -> None:
        self.base.reset(seed)
        self.reset_draws(seed)

    def act(self, obs):
        env = self.env
        if env is None or (self.cfg.top == 1 and not self.cfg.brf) or env.state is None \
                or env.state.done:
            return self.base.act(obs)
        s = env.state
        return self.plan(s.bin, s.sequence[s.index], float(s.volumes[s.index]),
                         np.asarray(obs["heightmap"]), np.asarray(obs["mask"]), env.rule)

    def candidates(self, heightmap: np.ndarray, item, mask: np.ndarray) -> list:
        """The ``top`` most probable feasible (o, x, y) on the bin's grid, best first."""
        base = self.base
        hm, it, mk = heightmap[None], np.asarray(item, np.int32)[None, None], mask[None]
        f, hm_c, it_c, mk_c = base._view(hm, it, mk)
        s = base.state(hm_c, it_c, mk_c)
        lp = base.model.joint_logp(s, torch.as_tensor(mk_c, dtype=torch.bool))[0].flatten()
        n = int(torch.isfinite(lp).sum())
        if n == 0:  # nothing on the lattice: the network's own fallback (first fine LP)
            return [(base.act({"heightmap": heightmap, "boxes": it[0], "mask": mask}), 0.0)]
        shape = mk_c.shape[1:]
        out = []
        for i in torch.topk(lp, min(self.cfg.top, n)).indices.tolist():
            o, x, y = (int(v) for v in np.unravel_index(i, shape))
            out.append(((o, x, y) if f == 1 else _lift((o, x, y), mask, mk_c[0], f),
                        float(lp[i])))
        if self.cfg.brf:  # the heuristic's best placements too, on the bin's own grid
            have = {a for a, _ in out}
            obs = {"heightmap": heightmap, "boxes": it[0], "mask": mask}
            for a in FlatBoundaryRule().ranked(obs, self.cfg.brf):
                if a not in have:  # its log π where the network's grid is the bin's
                    out.append((a, float(lp[int(np.ravel_multi_index(a, shape))])
                                if f == 1 else 0.0))
        return out

    def judge(self, bins: list, items: np.ndarray, rule) -> np.ndarray:
        """The critic's value of each bin, averaged over ``items`` as its next item (0 for an
        item that fits nowhere there): one batched pass, shape (len(bins),)."""
        hms, its, mks, alive = [], [], [], []
        for c in bins:
            for it in items:
                m = rule.mask(c, it, mass=float(np.prod(it.astype(np.float64))))
                hms.append(c.heightmap)
                its.append(it[None])
                mks.append(m)
                alive.append(bool(m.any()))
        crit = self.critic
        _, hm_c, it_c, mk_c = crit._view(np.stack(hms), np.stack(its), np.stack(mks))
        with torch.no_grad():
            v = crit.model.value(crit.state(hm_c, it_c, mk_c)).numpy()
        return np.where(alive, v, 0.0).reshape(len(bins), len(items)).mean(1)

    @staticmethod
    def play(b, item, volume: float, placements: list) -> list:
        """A copy of bin ``b`` for each (o, x, y) of ``placements``, with ``item`` placed
        there as the environment places it (its true ``volume`` is its mass)."""
        return play(b, item, placements, volume=volume)

    def plan(self, b, item, volume: float, heightmap: np.ndarray, mask: np.ndarray, rule):
        """The placement of ``item`` (true ``volume``, which is its mass) on bin ``b`` (its
        ``mask`` under ``rule``) by the critic's score of the bins it leaves. A candidate ``b``
        cannot hold (a mask from a finer twin than ``b``, as the planning service's with
        non-unit cartons) is not played; with none left, the first candidate is the answer."""
        proposed = self.candidates(heightmap, item, mask)
        cand = [c for c in proposed if b.fits(item, *c[0])]
        if len(cand) <= 1:
            return (cand or proposed)[0][0]
        bins = self.play(b, item, volume, [a for a, _ in cand])
        lp = self.cfg.tau * np.array([lp for _, lp in cand])
        if self.after is not None:  # the after-state network: one pass, no draws
            score = self.after.score(bins) + lp
            if not self.cfg.keep:
                return cand[int(np.argmax(score))][0]
            # its `keep` best go on to the critic's judgement (stable: ties keep their order)
            kept = np.argsort(-score, kind="stable")[:self.cfg.keep]
            cand, bins, lp = [cand[i] for i in kept], [bins[i] for i in kept], lp[kept]
        v = self.judge(bins, self.draw((b.L, b.W, b.H), self.cfg.samples), rule)
        return cand[int(np.argmax(v + lp))][0]
