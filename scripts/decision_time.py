#!/usr/bin/env python
"""Regenerates the 100×100 decision time of docs/results/agent.md (resolution section).

Decision time of the network policy at a resolution, before any training (the time depends
on the architecture and the mask, not on the weights): the item's feasibility mask plus one
greedy forward pass, median over every decision of N test-set episodes, one thread.

  scripts/decision_time.py [--resolution 100] [--episodes 20] [--stability stacking_tree]
"""

from __future__ import annotations

import argparse
import json

import torch

from bpp3d.agents.networks import ActorCritic, NetConfig
from bpp3d.agents.policy import NetPolicy
from bpp3d.core import datasets
from bpp3d.evaluate import evaluate


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--resolution", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--stability", default="stacking_tree")
    ap.add_argument("--action-space", default="decomposed")
    a = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    R = a.resolution
    net = ActorCritic(NetConfig(R, R, R, action_space=a.action_space)).eval()
    res = evaluate(NetPolicy(net, R), datasets.test_set("rs", R), rule=a.stability,
                   episodes=a.episodes)
    s = res["summary"]
    print(json.dumps({"resolution": R, "action_space": a.action_space,
                      "parameters": sum(p.numel() for p in net.parameters()),
                      "decisions": int(sum(len(e.decision_ms) for e in res["episodes"])),
                      "decision_ms_median": round(s["decision_ms_median"], 3),
                      "decision_ms_p99": round(s["decision_ms_p99"], 3)}))


if __name__ == "__main__":
    main()
