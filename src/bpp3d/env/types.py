"""State of the online packing environment (section 3.1: s_n = {H_n, d_n..d_{n+k-1}, M_n})."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bpp3d.core.bin import Bin


@dataclass
class State:
    """Everything the environment knows: the bin, the sequence, the cursor and the mask."""

    bin: Bin
    sequence: np.ndarray          # (n, 3) int32, grid units, arrival order
    volumes: np.ndarray           # (n,) true volume per item (grid units³)
    index: int                    # index of the current item
    mask: np.ndarray              # (2, L, W) uint8 mask of the current item
    lookahead: int

    @property
    def done(self) -> bool:
        return self.index >= len(self.sequence)

    def visible(self) -> np.ndarray:
        """The current item and the next k-1, zero-padded past the end: shape (k, 3)."""
        out = np.zeros((self.lookahead, 3), dtype=np.int32)
        seg = self.sequence[self.index:self.index + self.lookahead]
        out[: len(seg)] = seg
        return out
