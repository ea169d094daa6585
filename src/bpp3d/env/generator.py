"""Sequence sources for the environment (section 4.2): a benchmark kind, a file or a fixed set.

A generator returns a fresh item sequence (and the items' true volumes) for every episode,
drawing its randomness from the environment's seeded ``np_random``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SequenceGenerator:
    """Draw fresh sequences of a kind (``rs``, ``cut1``, ``cut2``, a transfer kind or ``mix``)
    or cycle/sample a :class:`SequenceSet` (or a file of one)."""

    source: object = "rs"
    bin_size: tuple[int, int, int] = (10, 10, 10)
    nonunit: bool = False
    item_set: str = "125"
    sample: bool = True  # for a fixed set: sample a sequence (True) or go through in order
    density: object = None  # None (uniform), a number or (lo, hi): see core.items.Density
    fragile: object = None  # None (none fragile) or (p, lo, hi): see core.items.Fragile

    def __post_init__(self):
        from bpp3d.core import datasets
        from bpp3d.core.items import Density, Fragile

        self.density = Density.of(self.density)
        self.fragile = Fragile.of(self.fragile)

        self._set = None
        self._next = 0
        if isinstance(self.source, datasets.SequenceSet):
            self._set = self.source
        elif isinstance(self.source, str) and self.source not in datasets.GENERATED_KINDS:
            self._set = datasets.load(self.source, bin_size=self.bin_size)
        if self._set is None:  # fail now, not at the first reset, on a bin the set cannot fill
            datasets.generate(self.source, 1, self.bin_size, 0, nonunit=self.nonunit,
                              item_set=self.item_set)
        else:
            if tuple(self._set.bin_size) != tuple(self.bin_size):
                raise ValueError(f"sequence set is for bin {tuple(self._set.bin_size)}, "
                                 f"environment bin is {tuple(self.bin_size)}")
            if len(self._set) == 0:
                raise ValueError("sequence set is empty")

    def __call__(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        from bpp3d.core import datasets

        if self._set is None:
            seed = int(rng.integers(0, 2**63 - 1))
            s = datasets.generate(self.source, 1, self.bin_size, seed, nonunit=self.nonunit,
                                  item_set=self.item_set)
            i = 0
        else:
            s = self._set
            if self.sample:
                i = int(rng.integers(len(s)))
            else:
                i = self._next % len(s)
                self._next += 1
        return sequence_with_volumes(s, i)


    def masses(self, rng: np.random.Generator, volumes: np.ndarray) -> np.ndarray | None:
        """Per-item masses for a drawn sequence (``None``: uniform density, no draws)."""
        return None if self.density is None else self.density.masses(volumes, rng)

    def max_loads(self, rng: np.random.Generator, masses: np.ndarray) -> np.ndarray | None:
        """Per-item load limits for a drawn sequence's ``masses`` (``None``: no fragile
        cartons, no draws)."""
        return None if self.fragile is None else self.fragile.max_loads(masses, rng)


def sequence_with_volumes(seqset, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Sequence ``i`` of a set as int32 (n, 3) and its items' true volumes."""
    seq = np.asarray(seqset.sequences[i], dtype=np.int32).reshape(-1, 3)
    if seqset.true_sizes is not None:
        vol = np.prod(np.asarray(seqset.true_sizes[i], dtype=np.float64), axis=1)
    else:
        vol = np.prod(seq.astype(np.float64), axis=1)
    return seq, vol


def draw_stream(kind: str, length: int, bin_size, seed: int, nonunit: bool = False,
                item_set: str = "125") -> tuple[np.ndarray, np.ndarray]:
    """A stream of ``length`` boxes for a cell that fills several pallets: the sequences of
    ``datasets.generate(kind, count, bin_size, seed)`` one after another, cut at ``length``
    (RS items are i.i.d. draws from the item set, so an RS stream is one too). Returns the
    grid sizes (length, 3) int32 and the true volumes."""
    from bpp3d.core import datasets

    if int(length) < 1:
        raise ValueError(f"stream length must be ≥ 1, got {length}")
    length = int(length)
    count = max(1, length // 8 + 1)  # a sequence fills a bin: ≥ 8 items of sides ≤ half
    while True:
        ss = datasets.generate(kind, count, bin_size, seed, nonunit=nonunit, item_set=item_set)
        parts = [sequence_with_volumes(ss, i) for i in range(len(ss))]
        seq = np.concatenate([p[0] for p in parts])
        if len(seq) >= length:
            vol = np.concatenate([p[1] for p in parts])
            return seq[:length], vol[:length]
        count *= 2  # sequence i does not depend on count: the stream only grows
