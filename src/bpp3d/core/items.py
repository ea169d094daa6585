"""Item-type sets and grid rounding (Zhao et al., sections 4.2 and 5.4).

Every set is defined on a *unit lattice*: each bin side is divided into ``N``
equal units and an item side is ``k`` units with ``lo <= k <= hi``.

* ``"125"``: ``N = 10``, ``k in 1..5`` -> 125 types, sides ``k * L/10``
  (1..5 on a 10^3 bin, 10..50 on a 100^3 bin); the paper's set (section 4.2,
  ``l <= L/2``).
* ``"64"``: ``N = 10``, ``k in 2..5`` -> 64 types; the set of the 2021
  benchmark (Zhao et al., AAAI 2021).
* ``"nonunit"`` (alias ``"125n"``): ``N = 20``, ``k in 2..10`` -> sides are the
  fractions :data:`NONUNIT_SIDES_FRAC` = 0.10, 0.15, ..., 0.50 of the bin side
  (10, 15, ..., 50 cm on a 100 cm pallet), all 9**3 = 729 combinations.
  These are the "non-unit" items of section 5.4: on a 10x10 grid a 15 cm side
  does not fill whole cells and is rounded *up* (:func:`to_grid`) to 2 cells.

The exact sets ("125", "64") need every bin side divisible by 10. The
non-unit set works at any bin size; its grid sizes come from :func:`to_grid`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Density",
    "Fragile",
    "ITEM_SETS",
    "NONUNIT_SIDES_FRAC",
    "ItemSetSpec",
    "get_spec",
    "item_set",
    "item_set_true",
    "item_set_units",
    "is_nonunit",
    "to_grid",
    "units_to_grid",
]


@dataclass(frozen=True)
class ItemSetSpec:
    """Item sides are ``k`` units of ``bin_side / divisions``, ``lo <= k <= hi``."""

    name: str
    divisions: int
    lo: int
    hi: int
    exact: bool  # True: sizes are exact grid multiples (bin sides must divide)


ITEM_SETS: dict[str, ItemSetSpec] = {
    "125": ItemSetSpec("125", 10, 1, 5, True),
    "64": ItemSetSpec("64", 10, 2, 5, True),
    "nonunit": ItemSetSpec("nonunit", 20, 2, 10, False),
}
_ALIASES = {"125n": "nonunit"}

#: Non-unit item sides as fractions of the bin side: 0.10, 0.15, ..., 0.50.
NONUNIT_SIDES_FRAC: np.ndarray = np.arange(2, 11, dtype=np.float64) / 20.0

#: Relative tolerance of :func:`to_grid` (absorbs float error on exact multiples).
_GRID_RTOL = 1e-9


@dataclass(frozen=True)
class Density:
    """Item densities drawn uniformly from ``[lo, hi]``, relative to the reference density
    (1.0: mass = true volume in cells, the project's uniform default; the mass unit is one
    cell of the reference density, :func:`bpp3d.core.bin.mass_unit_kg`). Per-box masses feed
    the stacking tree's load flow (section 3.2) and the physics reference."""

    lo: float = 1.0
    hi: float = 1.0

    def __post_init__(self):
        if not 0 < self.lo <= self.hi < float("inf"):
            raise ValueError(f"density range must be 0 < lo ≤ hi, got [{self.lo}, {self.hi}]")

    @classmethod
    def of(cls, spec) -> "Density | None":
        """``None`` (uniform, no draws), a number (constant) or a pair ``(lo, hi)``."""
        if spec is None or isinstance(spec, Density):
            return spec
        if isinstance(spec, (int, float)):
            return cls(float(spec), float(spec))
        lo, hi = (float(v) for v in spec)
        return cls(lo, hi)

    def masses(self, volumes, rng: np.random.Generator) -> np.ndarray:
        """Masses of items of these true ``volumes``: one density draw per item (none when
        ``lo == hi``, so a constant density leaves ``rng`` untouched)."""
        v = np.asarray(volumes, dtype=np.float64)
        if self.lo == self.hi:
            return v * self.lo
        return v * rng.uniform(self.lo, self.hi, v.shape)


@dataclass(frozen=True)
class Fragile:
    """Fragile cartons: each item is fragile with probability ``p``; a fragile one may carry
    at most ``c`` times its own mass on its top, ``c`` drawn uniformly from ``[lo, hi]``; the
    others carry any load (``max_load = inf``). The limits feed the ``stacking_tree`` rule's
    ``load_limits`` (``Bin.max_load``) and the physics replay's load check."""

    p: float = 0.0
    lo: float = 1.0
    hi: float = 1.0

    def __post_init__(self):
        if not 0 <= self.p <= 1:
            raise ValueError(f"fragile share must be in [0, 1], got {self.p}")
        if not 0 <= self.lo <= self.hi < float("inf"):
            raise ValueError(f"fragile load range must be 0 ≤ lo ≤ hi (times the box's own "
                             f"mass), got [{self.lo}, {self.hi}]")

    @classmethod
    def of(cls, spec) -> "Fragile | None":
        """``None`` (no fragile cartons, no draws) or ``(p, lo, hi)``; ``p = 0`` is ``None``."""
        if spec is None:
            return None
        f = spec if isinstance(spec, Fragile) else cls(*(float(v) for v in spec))
        return None if f.p == 0 else f

    def max_loads(self, masses, rng: np.random.Generator) -> np.ndarray:
        """Load limits of items of these ``masses`` (the same unit): two draws per item, which
        are fragile and their factor ``c`` (a constant ``lo == hi`` draws no factor)."""
        m = np.asarray(masses, dtype=np.float64)
        frag = rng.random(m.shape) < self.p
        c = np.full(m.shape, self.lo) if self.lo == self.hi else rng.uniform(self.lo, self.hi,
                                                                             m.shape)
        return np.where(frag, c * m, np.inf)


def get_spec(name: str) -> ItemSetSpec:
    """Look up an item set by name (``"125"``, ``"64"``, ``"nonunit"``/``"125n"``)."""
    key = _ALIASES.get(str(name), str(name))
    try:
        return ITEM_SETS[key]
    except KeyError:
        known = ", ".join(sorted([*ITEM_SETS, *_ALIASES]))
        raise ValueError(f"unknown item set {name!r} (known: {known})") from None


def is_nonunit(name: str) -> bool:
    """True if the set's sizes are rounded up to the grid (section 5.4)."""
    return not get_spec(name).exact


def item_set_units(name: str) -> np.ndarray:
    """All types of a set in lattice units, shape (n, 3) int32, lexicographic order."""
    spec = get_spec(name)
    k = np.arange(spec.lo, spec.hi + 1, dtype=np.int32)
    g = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
    return np.ascontiguousarray(g, dtype=np.int32)


def _bin_tuple(bin_size) -> tuple[int, int, int]:
    b = tuple(int(v) for v in bin_size)
    if len(b) != 3 or any(v <= 0 for v in b):
        raise ValueError(f"bin size must be three positive integers, got {tuple(bin_size)}")
    return b  # type: ignore[return-value]


def units_to_grid(units: np.ndarray, name: str, bin_size) -> tuple[np.ndarray, np.ndarray]:
    """Convert lattice units to (grid int32, true float64) sizes at ``bin_size``.

    For exact sets both arrays hold the same values; for the non-unit set the
    grid size is the true size rounded up by :func:`to_grid`.
    """
    spec = get_spec(name)
    b = _bin_tuple(bin_size)
    units = np.asarray(units)
    if spec.exact:
        bad = [v for v in b if v % spec.divisions]
        if bad:
            raise ValueError(
                f"item set {spec.name!r} needs bin sides divisible by {spec.divisions}, "
                f"got ({', '.join(map(str, b))})"
            )
        cell = np.array([v // spec.divisions for v in b], dtype=np.int32)
        grid = (units.astype(np.int32) * cell).astype(np.int32)
        return grid, grid.astype(np.float64)
    # Non-unit: one lattice unit is bin_side/divisions cells; measure in
    # "fine" units of bin_side/divisions so the true size is an exact integer.
    fine_per_cell = np.array([spec.divisions / v for v in b], dtype=np.float64)
    grid = to_grid(units.astype(np.float64), fine_per_cell)
    true = units.astype(np.float64) / fine_per_cell
    return grid, true


def item_set(name: str, bin_size) -> np.ndarray:
    """Item types of set ``name`` at ``bin_size`` in grid cells, shape (n, 3) int32.

    Rows are in the order of :func:`item_set_units`. For the non-unit set the
    sizes are rounded up (rows may repeat at coarse resolutions); use
    :func:`item_set_true` for the real sizes.
    """
    return units_to_grid(item_set_units(name), name, bin_size)[0]


def item_set_true(name: str, bin_size) -> np.ndarray:
    """Real (unrounded) item sizes of set ``name`` in grid cells, (n, 3) float64."""
    return units_to_grid(item_set_units(name), name, bin_size)[1]


def to_grid(size_fine, fine_per_cell) -> np.ndarray:
    """Round physical sizes up to whole grid cells (section 5.4): ``ceil(size / fine_per_cell)``.

    ``size_fine`` is in fine units (e.g. cm) and ``fine_per_cell`` is the cell
    side in the same units (scalar or broadcastable per axis). Quotients within a
    relative 1e-9 of an integer snap to it, so exact multiples are never rounded
    up by float error. Example: 15 cm on a 10 cm grid -> 2, on a 1 cm grid -> 15.
    """
    q = np.asarray(size_fine, dtype=np.float64) / np.asarray(fine_per_cell, dtype=np.float64)
    r = np.rint(q)
    snap = np.abs(q - r) <= _GRID_RTOL * np.maximum(1.0, np.abs(q))
    return np.where(snap, r, np.ceil(q)).astype(np.int32)
