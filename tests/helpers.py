"""Shared test helpers: random reachable bin states."""

import numpy as np

from bpp3d.core.bin import Bin
from bpp3d.stability.rules import get_rule


def random_bin(rng, size=(10, 10, 10), n_items=20, rule="centroid", max_side=5):
    """Pack up to ``n_items`` random items at random feasible LPs under ``rule``."""
    b = Bin(*size)
    r = get_rule(rule)
    unit = (size[0] // 10 or 1, size[1] // 10 or 1, size[2] // 10 or 1)
    for _ in range(n_items):
        item = rng.integers(1, max_side + 1, 3) * np.array(unit)
        m = r.mask(b, item)
        idx = np.flatnonzero(m)
        if len(idx) == 0:
            continue
        o, x, y = np.unravel_index(idx[rng.integers(len(idx))], m.shape)
        b.place(item, o, x, y)
    return b


def voxels(b: Bin) -> np.ndarray:
    """Occupancy count per voxel from the box list."""
    g = np.zeros((b.L, b.W, b.H), dtype=np.int32)
    for x, y, z, a, bb, c in b.boxes[: b.n]:
        g[x:x + a, y:y + bb, z:z + c] += 1
    return g
