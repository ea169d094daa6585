"""Reward of section 3.3: r_n = α·l·w·h/(L·W·H) (+ β·V_safe/(L·W·H), see the agent)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class VolumeReward:
    """Step-wise volumetric reward, α = 10 by default (section 3.3, 'Reward Shaping')."""

    alpha: float = 10.0

    def __call__(self, volume: float, bin_volume: float) -> float:
        return self.alpha * volume / bin_volume
