"""The bin: an integer L×W×H grid with a height map and the list of placed boxes (section 3.1).

Placing item ``(l, w, h)`` with orientation ``o`` (0: ``l`` along x, 1: ``w`` along x) at LP
``(x, y)`` puts its front-left-bottom corner at ``z = max`` height over the footprint and
raises the footprint to ``z + h``. Copy and undo cost one small array copy each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


MIN_SIDE, MAX_SIDE = 5, 200


def mass_unit_kg(cell_m: float = 0.1, density: float = 200.0) -> float:
    """Kilograms per mass unit: one grid cell (``cell_m`` metres a side) of ``density``
    kg/m³ — the physics reference's conversion (its defaults: 10 cm cells, 200 kg/m³, so
    0.2 kg). ``max_load_kg / mass_unit_kg(...)`` is a ``max_load`` in the bin's units."""
    return float(density) * float(cell_m) ** 3


class InfeasiblePlacement(ValueError):
    """A placement leaves the bin or rises over its top."""


@dataclass(frozen=True)
class Placement:
    """One placed box, in grid units."""

    item: tuple[int, int, int]
    size: tuple[int, int, int]
    pos: tuple[int, int, int]
    orientation: int
    mass: float
    max_load: float = math.inf  # the most mass its top may carry (section 3.2's load flow)

    def to_dict(self) -> dict:
        d = {"item": list(self.item), "size": list(self.size), "pos": list(self.pos),
             "orientation": self.orientation, "mass": self.mass}
        if math.isfinite(self.max_load):
            d["max_load"] = self.max_load
        return d


def oriented(item, o: int) -> tuple[int, int, int]:
    """Placed size of ``item`` under orientation ``o`` (the two horizontal orientations)."""
    l, w, h = int(item[0]), int(item[1]), int(item[2])
    return (l, w, h) if o == 0 else (w, l, h)


def check_bin_size(size) -> tuple[int, int, int]:
    """Validate a bin size: three integers in [5, 200]."""
    try:
        vals = tuple(int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"bin size must be three integers, got {size!r}") from None
    if len(vals) != 3 or any(float(v) != float(s) for v, s in zip(vals, size)):
        raise ValueError(f"bin size must be three integers, got {size!r}")
    if any(v < MIN_SIDE or v > MAX_SIDE for v in vals):
        raise ValueError(f"bin sides must be in [{MIN_SIDE}, {MAX_SIDE}], got {vals}")
    return vals


class Bin:
    """Height map plus placed boxes. Boxes are rows ``[x, y, z, l, w, h]`` of placed sizes.

    Per box: ``mass`` (the project's mass unit: one grid cell of the reference density, so
    uniform density makes it the volume in cells; :func:`mass_unit_kg` converts) and
    ``max_load`` (the most mass its top face may carry, in the same unit; ``inf`` = no
    limit). Rules read both; the bin itself enforces neither.
    """

    __slots__ = ("L", "W", "H", "heightmap", "boxes", "orient", "items", "mass", "volume",
                 "max_load", "n_limited", "n", "packed_volume", "_undo", "tree")

    def __init__(self, L: int = 10, W: int = 10, H: int = 10):
        self.L, self.W, self.H = check_bin_size((L, W, H))
        cap = 64
        self.heightmap = np.zeros((self.L, self.W), dtype=np.int32)
        self.boxes = np.zeros((cap, 6), dtype=np.int32)
        self.orient = np.zeros(cap, dtype=np.int8)
        self.items = np.zeros((cap, 3), dtype=np.int32)
        self.mass = np.zeros(cap, dtype=np.float64)
        self.volume = np.zeros(cap, dtype=np.float64)
        self.max_load = np.full(cap, np.inf)
        self.n_limited = 0  # packed boxes with a finite max_load (rules skip limits at 0)
        self.n = 0
        self.packed_volume = 0.0
        self._undo: list[np.ndarray] = []
        # incremental stability state (a StackingTree), attached by the rules that need it
        self.tree = None

    # -- queries -----------------------------------------------------------------------
    @property
    def size(self) -> tuple[int, int, int]:
        return (self.L, self.W, self.H)

    @property
    def utilization(self) -> float:
        """Packed volume / bin volume (true volumes where items carry them, section 5.4)."""
        return self.packed_volume / (self.L * self.W * self.H)

    def z_at(self, x: int, y: int, a: int, b: int) -> int:
        return int(self.heightmap[x:x + a, y:y + b].max())

    def fits(self, item, o: int, x: int, y: int) -> bool:
        """Containment only: the footprint inside the bin and the top not over H."""
        a, b, h = oriented(item, o)
        if o not in (0, 1) or x < 0 or y < 0 or x + a > self.L or y + b > self.W or h <= 0:
            return False
        return self.z_at(x, y, a, b) + h <= self.H

    def placements(self) -> list[Placement]:
        return [self.placement(i) for i in range(self.n)]

    def placement(self, i: int) -> Placement:
        bx = self.boxes[i]
        return Placement(tuple(int(v) for v in self.items[i]), (int(bx[3]), int(bx[4]), int(bx[5])),
                         (int(bx[0]), int(bx[1]), int(bx[2])), int(self.orient[i]),
                         float(self.mass[i]), float(self.max_load[i]))

    def limited(self) -> bool:
        """Whether any packed box has a finite ``max_load`` (set it by ``place`` or
        :meth:`set_max_load`, which keep this count)."""
        return self.n_limited > 0

    def set_max_load(self, i: int, max_load: float) -> None:
        """Change packed box ``i``'s load limit (``inf``: none)."""
        if not 0 <= i < self.n or not max_load >= 0:
            raise ValueError(f"no box {i}, or max_load {max_load} < 0")
        self.n_limited += math.isfinite(max_load) - bool(np.isfinite(self.max_load[i]))
        self.max_load[i] = float(max_load)

    # -- updates -----------------------------------------------------------------------
    def _grow(self) -> None:
        cap = 2 * self.boxes.shape[0]
        for name in ("boxes", "orient", "items", "mass", "volume", "max_load"):
            old = getattr(self, name)
            new = np.full((cap,) + old.shape[1:], np.inf if name == "max_load" else 0,
                          dtype=old.dtype)
            new[: old.shape[0]] = old
            setattr(self, name, new)

    def place(self, item, o: int, x: int, y: int, *, mass: float | None = None,
              volume: float | None = None, max_load: float | None = None) -> Placement:
        """Place ``item`` with orientation ``o`` at LP ``(x, y)``; containment is checked.

        ``mass`` defaults to the volume (uniform density), ``max_load`` to ``inf``.
        Stability and load limits are the rules' business (:mod:`bpp3d.stability`).
        """
        l, w, h = int(item[0]), int(item[1]), int(item[2])
        o, x, y = int(o), int(x), int(y)
        a, b = (l, w) if o == 0 else (w, l)
        if o not in (0, 1) or min(l, w, h) <= 0 or x < 0 or y < 0 \
                or x + a > self.L or y + b > self.W:
            raise InfeasiblePlacement(
                f"item {(l, w, h)} orientation {o} at ({x}, {y}) leaves the bin {self.size}")
        patch = self.heightmap[x:x + a, y:y + b]
        z = int(patch.max())
        if z + h > self.H:
            raise InfeasiblePlacement(
                f"item {(l, w, h)} orientation {o} at ({x}, {y}) rises to {z + h} over the "
                f"bin's height {self.H}")
        if self.n == self.boxes.shape[0]:
            self._grow()
        i = self.n
        vol = float(a * b * h) if volume is None else float(volume)
        m = vol if mass is None else float(mass)
        cap_load = math.inf if max_load is None else float(max_load)
        if not cap_load >= 0:
            raise ValueError(f"max_load must be ≥ 0 (inf: no limit), got {max_load}")
        self.boxes[i] = (x, y, z, a, b, h)
        self.orient[i] = o
        self.items[i] = (l, w, h)
        self.mass[i] = m
        self.volume[i] = vol
        self.max_load[i] = cap_load
        self.n_limited += math.isfinite(cap_load)
        self._undo.append(patch.copy())
        patch[...] = z + h
        self.n += 1
        self.packed_volume += vol
        if self.tree is not None:
            self.tree.add(self, i)
        return Placement((l, w, h), (a, b, h), (x, y, z), o, m, cap_load)

    def undo(self) -> Placement:
        """Remove the last placed box and restore the height map under it."""
        if self.n == 0:
            raise IndexError("undo on an empty bin")
        self.n -= 1
        i = self.n
        p = self.placement(i)
        x, y, _, a, b, _ = (int(v) for v in self.boxes[i])
        self.heightmap[x:x + a, y:y + b] = self._undo.pop()
        self.packed_volume -= float(self.volume[i])
        if self.max_load[i] != math.inf:
            self.n_limited -= 1
        if self.tree is not None:
            self.tree.undo()
        if self.n == 0:
            self.packed_volume = 0.0
        return p

    def copy(self) -> "Bin":
        c = Bin.__new__(Bin)
        c.L, c.W, c.H = self.L, self.W, self.H
        c.heightmap = self.heightmap.copy()
        c.boxes = self.boxes.copy()
        c.orient = self.orient.copy()
        c.items = self.items.copy()
        c.mass = self.mass.copy()
        c.volume = self.volume.copy()
        c.max_load = self.max_load.copy()
        c.n_limited = self.n_limited
        c.n = self.n
        c.packed_volume = self.packed_volume
        c._undo = list(self._undo)  # patches are never mutated, sharing them is safe
        c.tree = None if self.tree is None else self.tree.copy()
        return c

    def refined(self, k: int) -> "Bin":
        """The same boxes on a ``k``× finer grid (masses, load limits and volumes × k³; no
        tree)."""
        k = int(k)
        c = Bin(self.L * k, self.W * k, self.H * k)
        n = self.n
        while c.boxes.shape[0] < n:
            c._grow()
        c.heightmap[...] = np.repeat(np.repeat(self.heightmap, k, 0), k, 1) * k
        c.boxes[:n] = self.boxes[:n] * k
        c.orient[:n] = self.orient[:n]
        c.items[:n] = self.items[:n] * k
        c.mass[:n] = self.mass[:n] * k ** 3
        c.volume[:n] = self.volume[:n] * k ** 3
        c.max_load[:n] = self.max_load[:n] * k ** 3
        c.n_limited = self.n_limited
        c.n = n
        c.packed_volume = self.packed_volume * k ** 3
        return c

    def reset(self) -> None:  # (max_load rows past n are rewritten by place)
        self.heightmap[:] = 0
        self.n = 0
        self.n_limited = 0
        self.packed_volume = 0.0
        self._undo.clear()
        self.tree = None

    def __repr__(self) -> str:
        return f"Bin({self.L}x{self.W}x{self.H}, {self.n} boxes, {100 * self.utilization:.1f}%)"
