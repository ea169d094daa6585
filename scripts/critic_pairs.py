#!/usr/bin/env python
"""Fit a critic for the critic lookahead on paired rollouts (an experiment, docs/RESULTS.md
"Agent"): `scripts/critic_pairs.py DATASET SEQUENCES INIT OUT.pt [--epochs E] [--lr LR]
[--pair W] [--seed S] [--top N]`.

The lookahead (`MODEL+critic`) only needs the critic to *rank* the bins its candidates
leave. Fitted to episode returns, a critic sees each state once with all the noise of the
future sequence on it. Here every training state comes with its candidates sharing one future:

1. SEQUENCES training sequences of DATASET at 10×10 (`datasets.generate(DATASET, SEQUENCES,
   10, 400_000 + S)`, disjoint from the test and held-out sets) are played by INIT's network
   (its joint argmax), under the default rule.
2. In every state, each of the network's TOP most probable placements (default 4) is played
   on a copy of the bin, and then INIT's network packs *the sequence's real remaining items*
   on each copy until one does not fit. The target of the bin a candidate leaves, with the real
   next item as the critic's item, is G = 10 · (volume packed after it) / (L·W·H), the
   reward's α-term (β = 0 here). Candidates whose bin the next item does not fit are left out
   (the lookahead scores those 0 itself).
3. A copy of INIT is fitted by Adam on ½·(V − G)² + W · ½·((V − V̄) − (G − Ḡ))², the bars the
   means over a state's candidates: the second term is the ranking within a state, where the
   shared future cancels (W = 0 is plain regression on these targets). One sequence in ten is
   held out; every epoch prints the held-out errors and the share of states whose best
   candidate by G the fit ranks first (and INIT's critic's share, on the same states); OUT.pt
   keeps the epoch with the best share.
"""

from __future__ import annotations

import copy
import sys
import time

import numpy as np
import torch

from bpp3d.agents.networks import state_tensor
from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.core.bin import Bin
from bpp3d.agents.critic import CriticConfig, CriticLookahead
from bpp3d.stability.rules import get_rule
from critic_fit import adam_step, save_critic, trailing_options, values  # scripts/critic_fit.py


def pack_rest(policy, rule, games):
    """Volume each game's remaining items add under ``policy`` until one does not fit;
    ``games``: lists [bin, items, volumes] (consumed)."""
    placed = np.zeros(len(games))
    idx = np.zeros(len(games), dtype=int)
    active = list(range(len(games)))
    while active:
        obs, keep = [], []
        for g in active:
            b, seq, vol = games[g]
            if idx[g] >= len(seq):
                continue
            m = rule.mask(b, seq[idx[g]], mass=float(vol[idx[g]]))
            if not m.any():
                continue
            obs.append({"heightmap": b.heightmap, "boxes": seq[idx[g]][None], "mask": m})
            keep.append(g)
        for k in range(0, len(obs), 4096):
            for g, a in zip(keep[k:k + 4096], policy.act_batch(obs[k:k + 4096])):
                b, seq, vol = games[g]
                b.place(seq[idx[g]], *a, volume=float(vol[idx[g]]))
                placed[g] += vol[idx[g]]
                idx[g] += 1
        active = keep
    return placed


def collect(seqset, policy, rule, top, chunk=32):
    """(heightmaps, items, masks, targets, group ids, sequence ids) of every kept candidate."""
    look = CriticLookahead(policy, CriticConfig(top=top))
    L, W, H = seqset.bin_size
    rows, group = [], 0
    for c0 in range(0, len(seqset), chunk):
        t0 = time.perf_counter()
        games = []  # every candidate of every state of this chunk's trajectories
        meta = []   # (group, sequence, heightmap, next item, its mask)
        for s in range(c0, min(c0 + chunk, len(seqset))):
            seq = np.asarray(seqset.sequences[s], np.int32)
            vol = seqset.true_volumes(s)
            b = Bin(L, W, H)
            for t in range(len(seq)):
                m = rule.mask(b, seq[t], mass=float(vol[t]))
                if not m.any():
                    break
                cand = look.candidates(b.heightmap, seq[t], m)
                if t + 1 < len(seq):
                    for (o, x, y), _ in cand:
                        c = b.copy()
                        c.place(seq[t], o, x, y, volume=float(vol[t]))
                        mn = rule.mask(c, seq[t + 1], mass=float(vol[t + 1]))
                        if mn.any():
                            meta.append((group, s, c.heightmap.copy(), seq[t + 1], mn))
                            games.append([c, seq[t + 1:], vol[t + 1:]])
                    group += 1
                (o, x, y), _ = cand[0]
                b.place(seq[t], o, x, y, volume=float(vol[t]))
        g = 10.0 * pack_rest(policy, rule, games) / (L * W * H)
        rows += [(hm, it, mk, gi, grp, s) for (grp, s, hm, it, mk), gi in zip(meta, g)]
        print(f"sequences {c0}–{min(c0 + chunk, len(seqset))}: {len(games)} candidates, "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
    hm, it, mk, g, grp, sq = zip(*rows)
    return (np.asarray(hm, np.int16), np.asarray(it, np.int16)[:, None],
            np.asarray(mk, bool), np.asarray(g, np.float32), np.asarray(grp), np.asarray(sq))


def ranking(v, g, grp):
    """Share of groups (≥ 2 candidates, not all tied) whose best G the values rank first."""
    hits = n = 0
    for k in np.unique(grp):
        i = np.flatnonzero(grp == k)
        if len(i) < 2 or np.ptp(g[i]) == 0:
            continue
        n += 1
        hits += g[i][np.argmax(v[i])] == g[i].max()
    return hits / max(n, 1), n


def main(argv):
    opts = {"--epochs": 8, "--lr": 3e-4, "--pair": 4.0, "--seed": 0, "--top": 4}
    argv = trailing_options(argv, opts)
    if len(argv) != 4:
        sys.exit(__doc__)
    dataset, n, init, out = argv[0], int(argv[1]), argv[2], argv[3]
    torch.manual_seed(opts["--seed"])
    torch.set_num_threads(1)
    base = get_policy(init)
    H = base.H
    rule = get_rule("stacking_tree")
    seqset = datasets.generate(dataset, n, 10, 400_000 + opts["--seed"])
    hm, it, mk, g, grp, sq = collect(seqset, base, rule, opts["--top"])
    val = sq % 10 == 9
    print(f"{len(g)} candidates in {len(np.unique(grp))} states of {n} sequences; "
          f"{val.sum()} held out", flush=True)
    r0, nv = ranking(values(base.model, hm[val], it[val], mk[val], H, batch=4096), g[val], grp[val])
    model = copy.deepcopy(base.model).train()
    opt = torch.optim.Adam(model.parameters(), lr=opts["--lr"])
    groups = np.unique(grp[~val])
    rows_of = {k: np.flatnonzero(grp == k) for k in groups}
    gen = np.random.default_rng(opts["--seed"])
    best, best_state = -1.0, None
    for ep in range(opts["--epochs"]):
        tot = 0.0
        perm = gen.permutation(groups)
        for k in range(0, len(perm), 96):
            idx = np.concatenate([rows_of[q] for q in perm[k:k + 96]])
            v = model.value(state_tensor(hm[idx], it[idx], mk[idx], H))
            tg = torch.as_tensor(g[idx])
            gi = torch.as_tensor(np.unique(grp[idx], return_inverse=True)[1])
            cnt = torch.zeros(int(gi.max()) + 1).index_add_(0, gi, torch.ones(len(idx)))
            vbar = torch.zeros_like(cnt).index_add_(0, gi, v)[gi] / cnt[gi]
            gbar = torch.zeros_like(cnt).index_add_(0, gi, tg)[gi] / cnt[gi]
            loss = 0.5 * (v - tg).pow(2).mean() + \
                opts["--pair"] * 0.5 * ((v - vbar) - (tg - gbar)).pow(2).mean()
            tot += adam_step(opt, model, loss) * len(idx)
        model.eval()
        vv = values(model, hm[val], it[val], mk[val], H, batch=4096)
        r, _ = ranking(vv, g[val], grp[val])
        model.train()
        print(f"epoch {ep + 1}: train loss {tot / (~val).sum():.4f}, held-out mse "
              f"{float(((vv - g[val]) ** 2).mean()):.4f}, best ranked first {r:.3f} "
              f"(INIT's critic {r0:.3f}, {nv} states)", flush=True)
        if r > best:
            best, best_state = r, copy.deepcopy(model.state_dict())
    save_critic(init, best_state, "critic_pairs.py " + " ".join(sys.argv[1:]), out)
    print(f"{out}: best ranked first {best:.3f}")


if __name__ == "__main__":
    main(sys.argv[1:])
