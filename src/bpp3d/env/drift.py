"""Placement drift on the grid: the robot's box lands off its planned LP (issue 22).

A **grid-level** model of the simulated cell's robot (:class:`bpp3d.service.cell.Robot`
drifts real poses in cm; the planning service's fine twin, :mod:`bpp3d.service.pallet`, is
the real-pose model). Here offsets are whole cells: with probability ``drift_prob`` each of
``dx, dy`` is drawn uniformly in ``±D`` cells, ``D = drift_cm · L / 100`` (the bin's x side
taken as 1 m), then rounded *stochastically*, ``floor(u + r)`` with ``r ~ U[0, 1)``, so the
mean offset is the continuous drift's even below one cell (±5 cm at 10×10 is ±0.5 cell: a
box lands one cell off with probability ``|u|``). The pallet's edge stops a box (the landed
LP is clamped into the bin) and it comes down on whatever is under its new footprint.

A landing the rule rejects (unstable, or over the bin's top) is corrected as the planning
service does: the box is taken back and placed at the planned LP again, drifting again, up to
``corrections`` times; after that it goes exactly to the planned LP, which the mask allowed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Landing:
    """Where a planned box came down: LP ``(x, y)``, its offset from the plan in cells (after
    the clamp into the bin) and how many times the robot took the box back (``corrections +
    1``: every drifting try failed and the last placement was the exact one)."""

    x: int
    y: int
    dx: int
    dy: int
    corrections: int


@dataclass(frozen=True)
class DriftModel:
    """Grid-level placement drift (see the module docstring). ``drift_cm`` ≥ 0 (cm on a 1 m
    bin side), ``drift_prob`` in [0, 1], ``corrections`` ≥ 0 re-placements of a box that
    landed infeasibly before it is placed exactly as planned."""

    drift_cm: float = 0.0
    drift_prob: float = 0.0
    corrections: int = 3

    def __post_init__(self):
        try:
            cm, p = float(self.drift_cm), float(self.drift_prob)
        except (TypeError, ValueError):
            raise ValueError(f"drift_cm and drift_prob must be numbers, got "
                             f"{self.drift_cm!r} and {self.drift_prob!r}") from None
        if not (math.isfinite(cm) and cm >= 0):
            raise ValueError(f"drift_cm must be a finite number ≥ 0, got {self.drift_cm}")
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"drift_prob must be in [0, 1], got {self.drift_prob}")
        c = self.corrections
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 0:
            raise ValueError(f"corrections must be an integer ≥ 0, got {c!r}")
        object.__setattr__(self, "drift_cm", cm)
        object.__setattr__(self, "drift_prob", p)
        object.__setattr__(self, "corrections", int(c))

    @property
    def active(self) -> bool:
        """Whether any box can drift (otherwise no random number is ever drawn)."""
        return self.drift_cm > 0 and self.drift_prob > 0

    def cells(self, L: int) -> float:
        """The drift's half-range ``D`` in cells of a bin ``L`` cells along its 1 m x side."""
        return self.drift_cm * L / 100.0

    def offset(self, rng: np.random.Generator, D: float) -> tuple[int, int]:
        """One placement's offset ``(dx, dy)`` in whole cells (``D``: half-range in cells)."""
        if not rng.random() < self.drift_prob:
            return 0, 0
        u = rng.uniform(-D, D, 2)
        d = np.floor(u + rng.random(2))  # stochastic rounding: E[d] = u
        return int(d[0]), int(d[1])

    def land(self, rng: np.random.Generator, feasible: np.ndarray, x: int, y: int, a: int,
             b: int) -> Landing:
        """Place an ``a×b`` footprint planned at LP ``(x, y)``: ``feasible`` is the rule's
        mask of the box's orientation (L×W), which says where a landing stands. Draws from
        ``rng`` only when :attr:`active`."""
        if not self.active:
            return Landing(x, y, 0, 0, 0)
        L, W = feasible.shape
        D = self.cells(L)
        for n in range(self.corrections + 1):
            dx, dy = self.offset(rng, D)
            xl, yl = min(max(x + dx, 0), L - a), min(max(y + dy, 0), W - b)
            if feasible[xl, yl]:
                return Landing(xl, yl, xl - x, yl - y, n)
        return Landing(x, y, 0, 0, self.corrections + 1)
