#!/usr/bin/env python
"""Regenerates the ablation and resolution tables of docs/results/agent.md.

Usage: scripts/ablation_table.py DIR [DIR ...] (the runs of scripts/ablation.sh; one DIR per
training seed).

Per run: held-out utilization (100 RS sequences, greedy, the training rule) at each
evaluation, the best, the network's parameters and the measured seconds per update
(rollout + update of 16 envs × 5 steps, from the run's own wall time), and the best
checkpoint's utilization on the 2000 RS test sequences (DIR/VARIANT.test.json) when there,
its standard error over them, and its difference from ``full``'s (a resolution variant
``rR-unified``: from ``rR``'s), paired over those sequences.
With several DIRs, one row a variant: each seed's test figure, their mean and its standard
error over the seeds, and the paired standard error over the 2000 test sequences of the
variant's seed-mean against ``full``'s."""

import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from bpp3d.agents.actor_critic.train import TrainConfig
from bpp3d.agents.networks import ActorCritic
from bpp3d.evaluate import _paired  # the transfer suite's paired difference and its SE


def run(d: Path):
    ck = d / "checkpoint.pt"
    if not ck.exists():
        return None
    c = torch.load(ck, weights_only=True)
    cfg = TrainConfig(**{k: v for k, v in c["config"].items() if k in TrainConfig.__annotations__})
    h = c["state"]["history"]
    n_par = sum(p.numel() for p in ActorCritic(cfg.net()).parameters())
    upd = cfg.envs * cfg.n_steps
    # wall time per update, evaluation time included (the same for every run); a resumed
    # run's clock restarts at the resume, so its segments are summed
    minutes, last = 0.0, 0.0
    for r in h:
        if r["minutes"] < last:
            minutes += last
        last = r["minutes"]
    minutes += last
    s_per_upd = 60 * minutes / (h[-1]["step"] / upd) if h else float("nan")
    t = d.parent / f"{d.name}.test.json"
    test = None
    if t.exists():
        s = json.loads(t.read_text())
        test = s.get("summary", s)
    return dict(curve=[100 * r["eval_utilization"] for r in h], best=100 * c["state"]["best"],
                steps=h[-1]["step"] if h else 0, n_par=n_par, spu=s_per_upd, test=test)


def per_episode(r):
    return None if r is None or r["test"] is None else \
        np.asarray(r["test"]["utilization_per_episode"], dtype=float)


def reference(name: str) -> str | None:
    """The run a variant is paired against: ``rR`` for ``rR-unified``, none for ``full`` and
    ``rR`` themselves, ``full`` for every other variant."""
    if name.startswith("r") and name.endswith("-unified"):
        return name.removesuffix("-unified")
    if name == "full" or (name.startswith("r") and name[1:].isdigit()):
        return None
    return "full"


def paired(a, b) -> str:
    """a − b over the same test sequences, in points, ± its standard error."""
    mean, se = _paired(a, b)
    return f"{100 * mean:+.2f} ± {100 * se:.2f}"


dirs = [Path(a) for a in sys.argv[1:]]
names = sorted({d.name for D in dirs for d in D.iterdir() if (d / "checkpoint.pt").exists()})
if len(dirs) == 1:
    rs = {name: run(dirs[0] / name) for name in names}
    print("| variant | held-out utilization % per evaluation | best % | test % ± SE (items) "
          "| Δ vs full (rR-unified: vs rR) ± paired SE | steps | parameters | s per update |")
    print("|---|---|---|---|---|---|---|---|")
    for name, r in rs.items():
        e = per_episode(r)
        test = "–" if e is None else \
            f"{100 * e.mean():.1f} ± {100 * e.std(ddof=1) / math.sqrt(len(e)):.2f} " \
            f"({r['test']['items_mean']:.1f})"
        base = reference(name)
        ref = per_episode(rs.get(base))
        delta = "–" if e is None or ref is None else paired(e, ref)
        curve = " → ".join(f"{v:.1f}" for v in r["curve"])
        print(f"| {name} | {curve} | {r['best']:.1f} | {test} | {delta} | {r['steps']:,} "
              f"| {r['n_par']:,} | {r['spu']:.3f} |")
    sys.exit()


runs = {n: [run(D / n) for D in dirs] for n in names}
ref = [per_episode(r) for r in runs.get("full", [])]
ref = np.mean(ref, axis=0) if ref and all(e is not None for e in ref) else None
print("| variant | test % per seed | test % mean ± SE (seeds) | Δ vs full ± paired SE "
      "| best held-out % per seed | steps | parameters |")
print("|---|---|---|---|---|---|---|")
for name, rs in runs.items():
    done = [r for r in rs if r is not None and r["test"] is not None]
    tests = [100 * r["test"]["utilization_mean"] for r in done]
    per = " / ".join(f"{v:.1f}" for v in tests) + ("" if len(done) == len(rs) else " (…)")
    per = per.strip()
    m = float(np.mean(tests)) if tests else math.nan
    se = float(np.std(tests, ddof=1) / math.sqrt(len(tests))) if len(tests) > 1 else math.nan
    delta = "–"
    if ref is not None and name != "full" and len(done) == len(rs):
        delta = paired(np.mean([per_episode(r) for r in done], axis=0), ref)
    best = " / ".join(f"{r['best']:.1f}" for r in done)  # runs still training: left out
    steps = max((r["steps"] for r in done), default=0)
    n_par = next((r["n_par"] for r in rs if r is not None), 0)
    ms = "–" if not tests else f"{m:.1f}" if math.isnan(se) else f"{m:.1f} ± {se:.1f}"
    print(f"| {name} | {per or '–'} | {ms} | {delta} | {best} | {steps:,} | {n_par:,} |")
