"""State of the online packing environment (section 3.1: s_n = {H_n, d_n..d_{n+k-1}, M_n})."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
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
    masses: np.ndarray | None = None  # (n,) mass per item; None: uniform density (= volumes)
    max_loads: np.ndarray | None = None  # (n,) load limit per item; None: no limits (inf)

    def mass(self, i: int) -> float:
        """Item ``i``'s mass: its drawn mass, or its true volume (uniform density)."""
        return float((self.volumes if self.masses is None else self.masses)[i])

    def max_load(self, i: int) -> float | None:
        """Item ``i``'s load limit (``None``: no limit)."""
        return None if self.max_loads is None else float(self.max_loads[i])

    @property
    def done(self) -> bool:
        return self.index >= len(self.sequence)

    def visible(self) -> np.ndarray:
        """The current item and the next k-1, zero-padded past the end: shape (k, 3)."""
        out = np.zeros((self.lookahead, 3), dtype=np.int32)
        seg = self.sequence[self.index:self.index + self.lookahead]
        out[: len(seg)] = seg
        return out


BOXES = "boxes"        # observation key of the visible items (k×3), the current one first
OLD_BOXES = "items"    # its old name, deprecated: it clashed with ``nn.ModuleDict.items``
_RENAMED = ('the observation key "items" is now "boxes" (it clashed with nn.ModuleDict.items '
            'in SB3\'s CombinedExtractor); "items" will be removed in a later release')


class Observation(dict):
    """The environment's observation: a plain dict of ``heightmap``, ``boxes`` and ``mask``.

    Its keys are exactly the observation space's; reading the old key ``obs["items"]`` still
    gives ``boxes``, with a :class:`DeprecationWarning` (``"items" in obs`` is False)."""

    def __missing__(self, key):
        if key == OLD_BOXES and BOXES in self:
            warnings.warn(_RENAMED, DeprecationWarning, stacklevel=2)
            return self[BOXES]
        raise KeyError(key)


def visible(obs: Mapping) -> np.ndarray:
    """The visible items (k×3) of an observation: ``obs["boxes"]``, or an old-style
    ``obs["items"]`` (a :class:`DeprecationWarning`). ``KeyError`` when it has neither."""
    if BOXES in obs:
        return obs[BOXES]
    if OLD_BOXES in obs:
        warnings.warn(_RENAMED, DeprecationWarning, stacklevel=2)
        return obs[OLD_BOXES]
    raise KeyError(f"observation has no {BOXES!r} key (keys: {', '.join(map(str, obs))})")
