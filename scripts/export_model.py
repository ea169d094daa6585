"""Strip a training checkpoint to what a policy needs (network config, weights, provenance):
python scripts/export_model.py runs/NAME/best.pt src/bpp3d/models/rs-10.pt"""

import sys

import torch

from bpp3d.io import atomic_write

src, dst = sys.argv[1], sys.argv[2]
ck = torch.load(src, map_location="cpu", weights_only=True)
st = ck["state"]
out = {"net": ck["net"], "model": ck["model"], "config": ck["config"],
       "state": {"step": st["step"], "best": st["best"], "history": st["history"]}}
atomic_write(dst, lambda f: torch.save(out, f))
print(f"{dst}: step {st['step']}, held-out utilization {st['best']:.4f} (100 episodes)")
