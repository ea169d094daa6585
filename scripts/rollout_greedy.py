#!/usr/bin/env python
"""Regenerates the rollout and oracle table of docs/results/agent.md ("The CUT gap").

Rollout lookahead at k = 1:
`scripts/rollout_greedy.py DATASET SEED N MODEL TOP R [--depth D] [--base br] [--workers W]
[--critic] [--oracle]`.

For each decision the network's TOP most probable feasible placements are tried on a copy of
the bin. From each resulting bin the ROLLOUT policy (`--base`, default `br`) packs R sampled
futures, and the candidate whose rollouts pack the most volume on average is played. A future
is the tail, from the same position on, of a fresh sequence of the same kind (a pool of 4000
from `datasets.generate(DATASET, 4000, 10, 55_555)`, disjoint from the test and held-out sets);
every candidate gets the same R futures (common random numbers). A rollout stops at the first
item that fits nowhere, as an episode does, or after D items. The policy sees only the current
item of its own sequence: this is BPP-1 with a model of the conveyor's distribution (the
generator), as a trained network has one. `--oracle` is a diagnostic, not a policy: one
rollout per candidate on the sequence's *real* remaining items (what no online planner knows),
to bound what choosing among the TOP by this rollout policy could gain.
Sequences: the held-out set of scripts/heldout.py (the first N of
`datasets.generate(DATASET, N, 10, 10_000 + SEED)`); rule $STABILITY (default the
`stacking_tree` default). Prints mean utilization, decision time, and, with `--critic`, the
paired difference to MODEL+critic (the shipped one-step critic lookahead) on the same episodes.
"""

from __future__ import annotations

import os
import sys
import time
from multiprocessing import Pool

import numpy as np
import torch

from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.agents.critic import CriticConfig, CriticLookahead
from bpp3d.stability.rules import get_rule, lazy_act

G: dict = {}


def critic_episode(pol, env, seqset, ep: int) -> float:
    """Utilization of search policy ``pol`` (bound to ``env``) on sequence ``ep``, its next-item
    draws seeded 7 + ep (as scripts/critic_greedy.py)."""
    pol.reset(7 + ep)
    pol.bind(env)
    obs, _ = env.reset(options={"seqset": seqset, "index": ep})
    done = False
    while not done:
        obs, _, done, _, _ = env.step(pol.act(obs))
    return env.state.bin.utilization


def rollout(b, items, rule, base, depth: int) -> float:
    """Volume ``base`` packs of ``items`` on bin ``b`` (modified) before the first misfit."""
    total = 0.0
    for it in items[:depth]:
        vol = float(np.prod(it.astype(np.float64)))
        obs = {"heightmap": b.heightmap, "boxes": it[None]}
        if base.argmin_over_mask:
            a, _ = lazy_act(base, rule, b, it, obs, mass=vol)
        else:
            m = rule.mask(b, it, mass=vol)
            a = base.act({**obs, "mask": m}) if m.any() else None
        if a is None:
            break
        b.place(it, *a, volume=vol)
        total += vol
    return total


def episode(ep: int):
    cfg, seqset, pool = G["cfg"], G["seqset"], G["pool"]
    net, base, rule = G["net"], G["base"], G["rule"]
    look = CriticLookahead(net, CriticConfig(top=cfg["top"]))
    env = OnlineBPPEnv(bin_size=tuple(seqset.bin_size), stability=rule)
    rng = np.random.default_rng(1000 + ep)
    obs, _ = env.reset(options={"seqset": seqset, "index": ep})
    done, ms = False, []
    while not done:
        t0 = time.perf_counter()
        s = env.state
        item, vol = s.sequence[s.index], float(s.volumes[s.index])
        cand = look.candidates(obs["heightmap"], item, obs["mask"])
        if len(cand) == 1:
            a = cand[0][0]
        else:
            t = s.index + 1
            if cfg["oracle"]:  # a diagnostic, not a policy: the real remaining items
                futs = [np.asarray(s.sequence[t:], np.int32)]
            else:
                futs = [pool[int(i)][t:] if len(pool[int(i)]) > t else pool[int(i)][:0]
                        for i in rng.integers(len(pool), size=cfg["R"])]
            score = []
            for (o, x, y), _ in cand:
                c0 = s.bin.copy()
                c0.place(item, o, x, y, volume=vol)
                score.append(np.mean([rollout(c0.copy(), f, env.rule, base, cfg["depth"])
                                      for f in futs]))
            a = cand[int(np.argmax(score))][0]
        ms.append((time.perf_counter() - t0) * 1e3)
        obs, _, done, _, _ = env.step(a)
    util = env.state.bin.utilization
    crit = critic_episode(G["critic"], env, seqset, ep) if cfg["critic"] else None
    return util, crit, ms


def init(cfg):
    torch.set_num_threads(1)
    G["cfg"] = cfg
    G["seqset"] = datasets.generate(cfg["kind"], cfg["n"], 10, 10_000 + cfg["seed"])
    pool = datasets.generate(cfg["kind"], 4000, 10, 55_555)
    G["pool"] = [np.asarray(pool[i], np.int32) for i in range(len(pool))]
    G["net"] = get_policy(cfg["model"])
    G["base"] = get_policy(cfg["base"])
    G["rule"] = get_rule(os.environ.get("STABILITY", "stacking_tree"))
    if cfg["critic"]:
        G["critic"] = get_policy(cfg["model"] + "+critic")


def main(argv):
    opts = {"--depth": "1000", "--base": "br", "--workers": "2", "--critic": None,
            "--oracle": None}
    pos = []
    while argv:
        a = argv.pop(0)
        if a in ("--critic", "--oracle"):
            opts[a] = "1"
        elif a in opts:
            opts[a] = argv.pop(0)
        else:
            pos.append(a)
    if len(pos) != 6:
        sys.exit(__doc__)
    cfg = {"kind": pos[0], "seed": int(pos[1]), "n": int(pos[2]), "model": pos[3],
           "top": int(pos[4]), "R": int(pos[5]), "depth": int(opts["--depth"]),
           "base": opts["--base"], "critic": bool(opts["--critic"]),
           "oracle": bool(opts["--oracle"])}
    t0 = time.time()
    with Pool(int(opts["--workers"]), initializer=init, initargs=(cfg,)) as p:
        res = p.map(episode, range(cfg["n"]), chunksize=1)
    u = 100 * np.array([r[0] for r in res])
    ms = np.concatenate([r[2] for r in res])
    line = (f"{cfg}\trollout {u.mean():.2f}%\tdecision ms median {np.median(ms):.0f} "
            f"p99 {np.percentile(ms, 99):.0f}\t{time.time() - t0:.0f} s")
    if cfg["critic"]:
        c = 100 * np.array([r[1] for r in res])
        d = u - c
        line += f"\tcritic {c.mean():.2f}%\tdiff {d.mean():+.2f} ± {d.std(ddof=1) / np.sqrt(len(d)):.2f}"
    print(line, flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
