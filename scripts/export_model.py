#!/usr/bin/env python
"""Exports the models of docs/results/agent.md: a checkpoint stripped to what a policy needs.

Usage: scripts/export_model.py CKPT OUT.pt

Keeps the network config, the weights, the training config and the evaluation history
(drops the optimizer, whose K-FAC factors are most of the file). The result loads with
``torch.load(weights_only=True)`` and works as ``bpp3d evaluate --policy OUT.pt``.
"""

import sys

import torch

from bpp3d.io import atomic_write

ck = torch.load(sys.argv[1], map_location="cpu", weights_only=True)
slim = {"config": ck["config"], "net": ck["net"], "model": ck["model"],
        "state": {"step": ck["state"]["step"], "best": ck["state"]["best"],
                  "history": ck["state"]["history"]}}
atomic_write(sys.argv[2], lambda f: torch.save(slim, f))
print(f"{sys.argv[2]}: step {slim['state']['step']}, best held-out utilization "
      f"{slim['state']['best']:.4f}")
