#!/usr/bin/env python
"""Imitation of a hindsight teacher (an experiment, docs/RESULTS.md "Agent"):
`scripts/oracle_imitation.py DATASET SEQUENCES TEACHER INIT OUT.pt [--epochs E] [--top N]
[--seed S] [--chunk C] [--workers W]`.

The teacher sees what no online planner does. In each state it tries TEACHER's TOP most
probable placements (default 4) on copies of the bin, lets TEACHER pack *the sequence's real
remaining items* after each (until one does not fit), and plays the candidate that packed the
most (ties: the more probable). `scripts/rollout_greedy.py --oracle` measures this teacher
(83.9% on the 200 held-out CUT-1 sequences, against 78.0% for `rs-10+critic`). A student that
sees only the current item cannot copy it exactly; what it can learn is which of its own
proposals tend to be best in hindsight.

1. SEQUENCES training sequences of DATASET at 10×10 (`datasets.generate(DATASET, SEQUENCES,
   10, 500_000 + S)`, disjoint from the test and held-out sets) are played by the teacher under
   the default rule, C sequences in lock-step (one batched rollout pass per step), in W
   processes. Every state keeps the teacher's action and the return from there, G =
   10 · (volume packed from this item on) / (L·W·H).
2. A copy of INIT is fitted by `imitation.fit` (−log π(a_teacher) + ½·(V − G)², Adam 1e-3,
   E epochs), as `bpp3d train --bc` does, and saved as OUT.pt (INIT's file, new weights).
"""

from __future__ import annotations

import copy
import sys
import time
from multiprocessing import Pool

import numpy as np
import torch

from bpp3d.agents.actor_critic import imitation
from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.core.bin import Bin
from bpp3d.agents.critic import CriticConfig, CriticLookahead
from bpp3d.stability.rules import get_rule
from critic_fit import save_critic, trailing_options  # scripts/critic_fit.py
from critic_pairs import pack_rest  # scripts/critic_pairs.py


def play(seqset, idx, teacher, rule, top):
    """The hindsight teacher's episodes on sequences ``idx``, in lock-step: rows of
    (height map, item, mask, action, G)."""
    look = CriticLookahead(teacher, CriticConfig(top=top))
    L, W, H = seqset.bin_size
    seqs = {s: np.asarray(seqset.sequences[s], np.int32) for s in idx}
    vols = {s: seqset.true_volumes(s) for s in idx}
    bins = {s: Bin(L, W, H) for s in idx}
    t, alive, rows = 0, list(idx), {s: [] for s in idx}
    while alive:
        games, owner, cands, keep = [], [], {}, []
        for s in alive:
            seq, vol, b = seqs[s], vols[s], bins[s]
            if t >= len(seq):
                continue
            m = rule.mask(b, seq[t], mass=float(vol[t]))
            if not m.any():
                continue
            keep.append(s)
            cands[s] = (m, look.candidates(b.heightmap, seq[t], m))
            if len(cands[s][1]) > 1:
                for (o, x, y), _ in cands[s][1]:
                    c = b.copy()
                    c.place(seq[t], o, x, y, volume=float(vol[t]))
                    games.append([c, seq[t + 1:], vol[t + 1:]])
                    owner.append(s)
        packed = pack_rest(teacher, rule, games) if games else np.zeros(0)
        for s in keep:
            m, cand = cands[s]
            k = 0
            if len(cand) > 1:
                mine = packed[[i for i, o in enumerate(owner) if o == s]]
                k = int(np.argmax(mine))  # first of the best: the more probable on ties
            a = cand[k][0]
            rows[s].append((bins[s].heightmap.copy(), seqs[s][t][None], m, a, vols[s][t]))
            bins[s].place(seqs[s][t], *a, volume=float(vols[s][t]))
        alive, t = keep, t + 1
    out = []
    for s in idx:
        g = 0.0
        ep = []
        for hm, it, m, a, v in reversed(rows[s]):
            g += 10.0 * float(v) / (L * W * H)
            ep.append((hm, it, m, a, g))
        out += ep[::-1]
    return out, [bins[s].utilization for s in idx]


def work(args):
    dataset, n, seed, teacher, top, idx = args
    torch.set_num_threads(1)
    seqset = datasets.generate(dataset, n, 10, 500_000 + seed)
    return play(seqset, idx, get_policy(teacher), get_rule("stacking_tree"), top)


def main(argv):
    opts = {"--epochs": 8, "--top": 4, "--seed": 0, "--chunk": 50, "--workers": 2}
    argv = trailing_options(argv, opts)
    if len(argv) != 5:
        sys.exit(__doc__)
    dataset, n, teacher, init, out = argv[0], int(argv[1]), argv[2], argv[3], argv[4]
    torch.manual_seed(opts["--seed"])
    t0 = time.time()
    chunks = [list(range(a, min(a + opts["--chunk"], n))) for a in range(0, n, opts["--chunk"])]
    rows, util = [], []
    with Pool(opts["--workers"]) as p:
        for r, u in p.imap(work, [(dataset, n, opts["--seed"], teacher, opts["--top"], c)
                                  for c in chunks]):
            rows += r
            util += u
            print(f"{len(util)} sequences, teacher {100 * np.mean(util):.2f}%, "
                  f"{time.time() - t0:.0f} s", flush=True)
    torch.set_num_threads(1)
    hm, it, mk, a, g = zip(*rows)
    demos = imitation.Demos(np.asarray(hm, np.int16), np.asarray(it, np.int16),
                            np.asarray(mk, bool), np.asarray(a, np.int64),
                            np.asarray(g, np.float32))
    print(f"{len(demos)} states from {n} sequences of the hindsight teacher "
          f"({100 * np.mean(util):.2f}%)", flush=True)
    base = get_policy(init)
    model = copy.deepcopy(base.model).train()
    fit = imitation.fit(model, demos, base.H, epochs=opts["--epochs"], seed=opts["--seed"],
                        log=lambda d: print(d, flush=True))
    how = {"teacher": f"hindsight {teacher} top {opts['--top']}", "dataset": dataset,
           "sequences": n, "seed": opts["--seed"], "epochs": opts["--epochs"],
           "teacher_agreement": fit["teacher_agreement"]}
    save_critic(init, model.eval().state_dict(), how, out)
    print(f"{out}: {time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
