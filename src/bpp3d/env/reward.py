"""Reward of section 3.3: r_n = α·l·w·h/(L·W·H) + β·V_safe/(L·W·H).

V_safe, the collision-free term: the robot arm enters the bin from one side, the entrance line
(EL). An LP is *safe* when it is feasible for the next item and the straight horizontal path
from the EL to it, at the cell's own height, crosses no higher stack; V_safe is the empty
volume above all safe LPs, ``Σ_safe (H − h[x, y])`` (``lps="cells"`` counts every cell instead
of the feasible ones). Packing far-to-near keeps the cells near the EL low and the far ones
reachable, which is what the term rewards (α = 10, β = 0.1 in the paper; β = 0 is the ablation
without it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ENTRANCES = ("+x", "-x", "+y", "-y")  # the bin side the arm comes from


def safe_cells(hm: np.ndarray, entrance: str = "+x") -> np.ndarray:
    """Boolean (L, W): the path from the entrance side to the cell is unobstructed."""
    if entrance not in ENTRANCES:
        raise ValueError(f"unknown entrance {entrance!r}; choose from {', '.join(ENTRANCES)}")
    a = hm if entrance[1] == "x" else hm.T
    if entrance[0] == "+":
        a = a[::-1]  # make the entrance the first row
    # highest stack strictly between the entrance and each cell
    before = np.maximum.accumulate(np.vstack([np.full((1, a.shape[1]), -1), a[:-1]]), axis=0)
    ok = a >= before
    if entrance[0] == "+":
        ok = ok[::-1]
    return ok if entrance[1] == "x" else ok.T


def safe_volume(hm: np.ndarray, H: int, entrance: str = "+x",
                feasible: np.ndarray | None = None) -> float:
    """V_safe: empty volume above the safe cells (only ``feasible`` ones, when given)."""
    ok = safe_cells(hm, entrance)
    if feasible is not None:
        ok &= feasible
    return float(((H - hm) * ok).sum())


@dataclass(frozen=True)
class PackingReward:
    """α·vol/(LWH) + β·V_safe/(LWH), V_safe measured after the placement."""

    alpha: float = 10.0
    beta: float = 0.0
    entrance: str = "+x"
    lps: str = "feasible"  # feasible: the next item's feasible LPs (section 3.3) | cells

    def __post_init__(self):
        if self.entrance not in ENTRANCES:
            raise ValueError(f"unknown entrance {self.entrance!r}; choose from "
                             f"{', '.join(ENTRANCES)}")
        if self.lps not in ("feasible", "cells"):
            raise ValueError(f"unknown safe-LP set {self.lps!r}; choose feasible or cells")

    def __call__(self, volume: float, heightmap: np.ndarray, H: int,
                 next_mask: np.ndarray | None = None) -> float:
        """``next_mask``: the next item's mask (2, L, W), for ``lps="feasible"``."""
        L, W = heightmap.shape
        bin_volume = float(L * W * H)
        r = self.alpha * volume / bin_volume
        if self.beta:
            feas = None
            if self.lps == "feasible":
                feas = (np.zeros((L, W), dtype=bool) if next_mask is None
                        else next_mask.any(axis=0).astype(bool))
            r += self.beta * safe_volume(heightmap, H, self.entrance, feas) / bin_volume
        return r
