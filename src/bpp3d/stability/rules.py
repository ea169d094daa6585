"""Feasibility rules behind one interface (section 3.2 and Zhao et al. 2020).

A rule turns a bin state and the current item into the mask ``M[o, x, y]`` (section 3.1):
1 where placing the item's FLB corner at LP ``(x, y)`` with orientation ``o`` is feasible.
Every rule includes containment (inside the bin, not over its top).

- ``none``: containment only.
- ``heuristic``: Zhao 2020 — ≥60% of the bottom supported and all 4 bottom corners, or ≥80%
  and 3 corners, or ≥95% (thresholds are options; the 2021 public code used 50/85/95).
- ``centroid``: the supported-centroid test for the new item alone (fig. 3): its centroid
  projects strictly inside the convex hull of its contact with the items at the max height
  beneath it, or it stands on the floor. ``margin`` (cells) widens the band; ``margin=0``
  admits the boundary.

More rules plug in with :func:`register_rule`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from bpp3d.core.bin import Bin, oriented
from bpp3d.core import kernels as K


# Default margin: strictly inside. A centroid exactly over a support edge is an unstable
# equilibrium — an ideal simulation keeps it, but a stack built on such items falls at the
# first nudge (measured: docs/results/physics.md) — so the boundary counts unstable.
STRICT = 1e-6
# The stacking tree's default: 0.06 cell (6 mm on the paper's 10 cm cells). Cartons have
# rounded edges; the physics reference models them by a 0.05-cell shrink, and loaded
# centroids (continuous, unlike a new item's on the grid) that close to a support edge tip
# there (stability audit: false stable 0.55% strict vs 0.20% with 0.05, fresh samples). The
# extra 0.01 is for the dynamics of placing: a box dropped onto a support whose loaded
# centroid is 0.06 cell inside its edge still tips (chosen on draws 1–10 of the audit, which
# has fewest disagreements there, 17 of 20,000 against 24 at 0.05; then checked on fresh
# draws: docs/results/physics.md). Until session 10 it was 0.05.
TREE_MARGIN = 0.06
# The bin side the margin's cells are cells of: TREE_MARGIN is a length, 6 mm on a 1 m side
# cut into 10 cells. On a finer grid of the same side the default scales with it (0.6 cell
# at 100 cells): a carton's rounded edge does not shrink with the grid.
MARGIN_SIDE_CELLS = 10


class Rule:
    """A feasibility rule. Subclasses implement :meth:`mask`."""

    name: str = "rule"

    def mask(self, bin: Bin, item, out: np.ndarray | None = None,
             z_out: np.ndarray | None = None, mass: float | None = None) -> np.ndarray:
        """Full mask ``M[o, x, y]`` (uint8, shape (2, L, W)) for ``item`` on ``bin``.

        ``mass`` is the item's mass where the rule uses one (default: its volume).
        """
        raise NotImplementedError

    def feasible(self, bin: Bin, item, o: int, x: int, y: int,
                 mass: float | None = None) -> bool:
        """Whether one placement is feasible; the same answer as the mask at ``[o, x, y]``
        (``mass`` as for :meth:`mask`)."""
        if not bin.fits(item, o, x, y):
            return False
        return bool(self.mask(bin, item, mass=mass)[o, x, y])

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


@dataclass
class KernelRule(Rule):
    """A rule evaluated by the vectorized kernel :func:`bpp3d.core.kernels.full_mask`."""

    kind: int = K.RULE_NONE
    params: np.ndarray = field(default_factory=lambda: np.zeros(3))
    name: str = "none"

    def kernel_params(self, bin) -> np.ndarray:
        """The kernel's parameters on ``bin`` (the same on every bin, unless a subclass
        scales them to its grid)."""
        return self.params

    def mask(self, bin, item, out=None, z_out=None, mass=None):
        L, W = bin.L, bin.W
        if out is None:
            out = np.zeros((2, L, W), dtype=np.uint8)
        if z_out is None:
            z_out = np.empty((2, L, W), dtype=np.int32)
        K.full_mask(bin.heightmap, bin.boxes, bin.n, int(item[0]), int(item[1]), int(item[2]),
                    bin.H, self.kind, self.kernel_params(bin), out, z_out)
        return out

    def feasible(self, bin, item, o, x, y, mass=None):  # these rules weigh nothing
        if not bin.fits(item, o, x, y):
            return False
        if self.kind == K.RULE_NONE:
            return True
        a, b, h = oriented(item, o)
        z = bin.z_at(x, y, a, b)
        if z == 0:
            return True
        order, tops = K.sorted_tops(bin.boxes, bin.n)
        if self.kind == K.RULE_CENTROID:
            pts = np.empty((4 * bin.n + 4, 2))
            sup = np.empty(bin.n + 1, dtype=np.int64)
            rects = np.empty((bin.n + 1, 4))
            return bool(K.centroid_supported(x, y, a, b, z, bin.boxes, bin.n, order, tops, sup,
                                             rects, pts, float(self.kernel_params(bin)[0])))
        return bool(K.heuristic_supported(bin.heightmap, x, y, a, b, z, bin.boxes, order, tops,
                                          self.params))


class StackingTreeRule(KernelRule):
    """Section 3.2: the centroid screen, then the adaptive stacking tree where it matters.

    The bin's :class:`~bpp3d.stability.stacking_tree.StackingTree` is built on first use and
    then kept up to date by ``Bin.place``/``undo``/``copy``. The new item's mass defaults to
    its volume (uniform density); ``mass_coef`` scales it (virtual items, section 3.4).
    ``margin`` (cells; ``margin=1e-6`` is the paper's strict test) and ``tilt_deg`` (a lean
    the stack beneath must tolerate) make the hull test stricter. Unset, the margin is a
    length: :data:`TREE_MARGIN` cells of a bin :data:`MARGIN_SIDE_CELLS` cells long (6 mm on
    a 1 m side), so ``TREE_MARGIN · L / 10`` cells on a bin ``L`` cells long — 0.6 cell at
    100×100, where 0.06 cell (0.6 mm) let boxes stand that Bullet tips over
    (docs/results/physics.md). ``cop=0`` applies support forces at the contact centres
    instead of where they keep each group's moment balance (see
    ``stacking_tree.load_points``). ``lp`` gives the LPs the tree rejects a second chance
    (``bpp3d.stability.equilibrium``): by default (``lp=2``) they are feasible when the whole
    bin admits a static equilibrium; ``lp=0`` is the plain tree. ``mu`` (with ``lp=2``) lets
    the LP's contact forces carry friction.

    ``drift`` (cells, default 0): *drift-robust* feasibility for a robot that places a box up
    to ``±drift`` off target in x and y. A placement is feasible only if the rule accepts the
    box, and every packed box with it, at every offset of a lattice covering ``[-drift,
    drift]²`` — step ``1/k`` cell with ``k = ⌈2 / drift⌉``, so at most half the drift: at 1 cm
    cells and ``drift=5`` every whole centimetre, at 10 cm cells and ``drift=0.5`` every
    2.5 cm (checked on the bin refined ``k``×). Offsets beyond a wall are left out (the wall
    stops the box there), and so are offsets at which the box would come down at another
    height than planned: that is a different placement, on a neighbour it should not touch,
    which the robot's report shows and the planning service corrects. ``landing=1`` is for a
    cell that cannot correct: those offsets count too, each judged at the height where the box
    comes down there (on the neighbour's top, or not at all where it would rise above ``H``),
    so a box goes beside a taller neighbour only where it would also stand drifted onto it
    (no effect without ``drift``). It is **exact on the
    lattice, not a bound between its points**: the tree's verdict is not monotone in the
    offset (a shift can move the centroid towards one support edge while adding contact at
    another), so no finite set of offsets proves the continuum; the lattice step is what
    makes the residual small (at most half the drift, and one cell at 1 cm cells).

    ``load_limits`` (default on): an LP is infeasible when it would put more on some packed
    box than its ``Bin.max_load`` — a fragile carton below, directly or through the boxes
    between. Such an LP gets no LP second chance (the equilibrium LP knows no limits).
    ``load_bound`` (default on) decides what "put on" means: the box's bound ``U`` over
    every split, the whole mass of each box resting on it directly or through others (a
    **safe bound**: no static equilibrium with compressive contacts loads a box with more;
    ``bpp3d.stability.stacking_tree``), or with ``load_bound=0`` the tree's own load flow
    (section 3.2: each group's mass split among its supports by the lever rule and passed
    down) — one split of many, which Bullet's differs from (docs/results/physics.md), so
    not safe where a box above stands on several supports.
    ``load_factor`` (in (0, 1], default 1): a safety factor, the load on a box may reach
    only ``load_factor × max_load``.
    Loads are in the bin's mass unit (:func:`bpp3d.core.bin.mass_unit_kg`). Costs nothing
    while every packed box has ``max_load = inf`` (the default); with limits the robust-item
    shortcut is off under ``load_bound=0`` (a robust box cannot tip, but it can be crushed).

    Pallet limits (:class:`PalletLimits`, off by default): ``max_weight`` (the bin's total
    mass with the new item, mass units), ``max_height`` (cells: the new item's top at most
    this, a stack height below ``H``) and ``com_x0``/``com_x1``/``com_y0``/``com_y1`` (cells:
    the whole pallet's XY centre of mass, the new item included, inside that rectangle).
    """

    # a rule pickled before the default margin scaled (an env in a training run's checkpoint)
    # keeps what it had, the margin in cells on every grid
    margin_set = True

    def __init__(self, mass_coef: float = 1.0, margin: float | None = None,
                 tilt_deg: float = 0.0, cop: bool = True, lp: int = 2, mu: float = 0.0,
                 drift: float = 0.0, landing: bool = False, load_limits: bool = True,
                 load_factor: float = 1.0,
                 load_bound: bool = True, max_weight: float = math.inf,
                 max_height: float = math.inf,
                 com_x0: float = -math.inf, com_x1: float = math.inf,
                 com_y0: float = -math.inf, com_y1: float = math.inf):
        self.margin_set = margin is not None  # else a length: scaled to each bin's grid
        margin = TREE_MARGIN if margin is None else margin
        if not margin >= 0:
            raise ValueError(f"margin must be ≥ 0, got {margin}")
        if not 0 <= tilt_deg < 45:
            raise ValueError(f"tilt_deg must be in [0, 45), got {tilt_deg}")
        if lp not in (0, 1, 2):
            raise ValueError(f"lp must be 0, 1 or 2, got {lp}")
        if not 0 <= mu <= 10:
            raise ValueError(f"mu must be in [0, 10], got {mu}")
        if mu and lp != 2:
            raise ValueError("mu (friction) needs lp=2")
        if not 0 <= drift <= 50:
            raise ValueError(f"drift must be in [0, 50] cells, got {drift}")
        if not 0 < load_factor <= 1:
            raise ValueError(f"load_factor must be in (0, 1], got {load_factor}")
        for flag, v in (("cop", cop), ("landing", landing), ("load_limits", load_limits),
                        ("load_bound", load_bound)):
            if v not in (0, 1):  # True and False included
                raise ValueError(f"{flag} must be 0 or 1, got {v}")
        super().__init__(K.RULE_CENTROID, np.array([margin, 0.0, 0.0]), "stacking_tree")
        self.mass_coef = float(mass_coef)
        self.margin = float(margin)
        self.tilt_deg = float(tilt_deg)
        self.tilt = float(np.tan(np.radians(tilt_deg)))
        self.cop = bool(cop)
        # lp: LPs the tree rejects get a second chance, a static-equilibrium LP (bpp3d.stability.
        # equilibrium). 2 (default): every box of the bin a body — the rule that meets the
        # physics-accuracy target; 1: the stack under the new item; 0: the plain tree
        self.lp = int(lp)
        self.mu = float(mu)
        self.drift = float(drift)
        self.landing = bool(landing)
        self.load_limits = bool(load_limits)
        self.load_factor = float(load_factor)
        self.load_bound = bool(load_bound)
        self.pallet = PalletLimits(float(max_weight), float(max_height),
                                   (float(com_x0), float(com_y0), float(com_x1), float(com_y1)))
        self._pallet_on = self.pallet.active

    def margin_on(self, bin) -> float:
        """The hull margin in ``bin``'s cells: ``margin`` where it was set, else
        :data:`TREE_MARGIN` scaled to the bin's length (the class docstring)."""
        if self.margin_set or bin.L == MARGIN_SIDE_CELLS:
            return self.margin
        return self.margin * bin.L / MARGIN_SIDE_CELLS

    def kernel_params(self, bin) -> np.ndarray:
        m = self.margin_on(bin)
        return self.params if m == self.margin else np.array([m, 0.0, 0.0])

    def drift_lattice(self) -> tuple[int, int]:
        """``(k, J)``: offsets of ``j/k`` cell for integers ``|j| ≤ J`` (see the class)."""
        k = max(1, math.ceil(2.0 / self.drift - 1e-9))
        return k, int(math.floor(self.drift * k + 1e-9))

    def _drift_filter(self, bin, item, out, z_out, m) -> None:
        """Clear, in place, the LPs of ``out`` (the plain mask) that some offset of the drift
        lattice makes infeasible."""
        k, J = self.drift_lattice()
        l, w, h = int(item[0]), int(item[1]), int(item[2])
        if k == 1:
            Mk, Zk, fine = out.copy(), z_out, bin
        else:
            fine = bin.refined(k)
            plain = StackingTreeRule(self.mass_coef, self.margin_on(bin) * k, self.tilt_deg,
                                     self.cop,
                                     self.lp, self.mu, load_limits=self.load_limits,
                                     load_factor=self.load_factor, load_bound=self.load_bound)
            Zk = np.empty((2, fine.L, fine.W), dtype=np.int32)
            Mk = plain.mask(fine, (l * k, w * k, h * k), z_out=Zk, mass=m * k ** 3 /
                            self.mass_coef)
        for o in (0, 1):
            if o == 1 and l == w:
                out[1] = out[0]
                break
            a, b = ((l, w) if o == 0 else (w, l))
            K.drift_lattice_and(out[o], Mk[o], Zk[o], k, J, fine.L - a * k, fine.W - b * k,
                                self.landing)

    def _limits(self, bin: Bin) -> np.ndarray:
        """The load limits the tree checks: ``load_factor`` × each box's ``max_load``."""
        return bin.max_load if self.load_factor == 1 else bin.max_load * self.load_factor

    def tree_of(self, bin: Bin):
        """The bin's stacking tree, built (or rebuilt for another margin) when needed."""
        from bpp3d.stability.stacking_tree import StackingTree

        t, mg = bin.tree, self.margin_on(bin)
        if (t is None or t.n != bin.n or t.margin != mg or t.tilt != self.tilt
                or t.cop != self.cop):
            bin.tree = StackingTree.build(bin, mg, self.tilt, self.cop)
        return bin.tree

    def mask(self, bin, item, out=None, z_out=None, mass=None, only=None):
        """The mask; ``only`` (bool, shape (2, L, W)): evaluate just those LPs (the rest
        come back 0) — the planning service asks the fine twin about the planning grid's LPs
        alone. With ``drift`` the lattice's neighbours of each are evaluated too."""
        from bpp3d.stability.stacking_tree import tree_mask_one

        if z_out is None:
            z_out = np.empty((2, bin.L, bin.W), dtype=np.int32)
        out = super().mask(bin, item, out, z_out)  # the centroid screen, then the tree
        if only is not None:
            keep = only | only[::-1] if _square(item) else only
            if self.drift > 0 and self.drift_lattice()[0] == 1:
                keep = _dilate(keep, self.drift_lattice()[1])
            out &= keep.astype(out.dtype)
        l, w, h = int(item[0]), int(item[1]), int(item[2])
        t, mg = self.tree_of(bin), self.margin_on(bin)
        m = float(l * w * h) if mass is None else float(mass)
        m *= self.mass_coef
        screen = out.copy() if self.lp else None
        lim = self.load_limits and bin.limited()
        lbad = np.zeros((2, bin.L, bin.W), dtype=np.uint8) if lim else _NO_LBAD
        ml = self._limits(bin) if lim else bin.max_load
        for o in (0, 1):
            if o == 1 and l == w:
                out[1] = out[0]
                if lim:
                    lbad[1] = lbad[0]
                break
            a, b = (l, w) if o == 0 else (w, l)
            tree_mask_one(bin.heightmap, bin.boxes, bin.n, a, b, h, bin.H, m, out[o], z_out[o],
                          t.robust, bin.mass, t.load, t.moment, t.e_start, t.e_cnt, t.e_dst,
                          t.e_rect, t.e_F, t.e_Q, mg, self.tilt, self.cop,
                          ml, lim, lbad[o if lim else 0], t.upper, self.load_bound)
        if self.lp:
            from bpp3d.stability.equilibrium import equilibrium_exists, rescue

            if lim:  # rejected for a load: no second chance
                screen &= lbad == 0
            lps = np.argwhere(screen & (out == 0))
            if l == w:
                lps = lps[lps[:, 0] == 0]
            if self.lp == 2:
                z = z_out[lps[:, 0], lps[:, 1], lps[:, 2]]
                out[lps[:, 0], lps[:, 1], lps[:, 2]] = rescue(bin, t, item, lps, m, mg,
                                                              self.mu, z, self.tilt)
            else:
                for o, x, y in lps:
                    out[o, x, y] = equilibrium_exists(bin, t, item, int(o), int(x), int(y), m,
                                                      mg, tilt=self.tilt)
            if l == w:
                out[1] = out[0]
        if self.drift > 0:
            self._drift_filter(bin, item, out, z_out, m)
        if self._pallet_on:
            self.pallet.filter(bin, item, out, z_out, m)
        if only is not None:  # (a square item's orientations share one pass)
            out &= only.astype(out.dtype)
        return out

    def feasible(self, bin, item, o, x, y, mass=None):
        """One LP: the centroid screen there, then the tree on that LP alone — the mask's
        code path, so the same answer as ``mask(...)[o, x, y]`` at a fraction of its cost
        (with ``drift``, the mask itself: the lattice needs the neighbouring LPs)."""
        from bpp3d.stability.stacking_tree import tree_mask_one

        if not super().feasible(bin, item, o, x, y):
            return False
        if self._pallet_on:
            a, b, _ = oriented(item, o)
            one = np.zeros((2, bin.L, bin.W), dtype=np.uint8)
            one[o, x, y] = 1
            z1 = np.full((2, bin.L, bin.W), bin.z_at(x, y, a, b), dtype=np.int32)
            m1 = float(np.prod(oriented(item, o))) if mass is None else float(mass)
            self.pallet.filter(bin, item, one, z1, m1 * self.mass_coef, orientations=(o,))
            if not one[o, x, y]:
                return False
        if self.drift > 0:
            return bool(self.mask(bin, item, mass=mass)[o, x, y])
        a, b, h = oriented(item, o)
        one = np.zeros((bin.L, bin.W), dtype=np.uint8)
        one[x, y] = 1
        z = np.zeros((bin.L, bin.W), dtype=np.int32)
        z[x, y] = bin.z_at(x, y, a, b)
        t, mg = self.tree_of(bin), self.margin_on(bin)
        m = float(a * b * h) if mass is None else float(mass)
        lim = self.load_limits and bin.limited()
        lbad = np.zeros((bin.L, bin.W), dtype=np.uint8) if lim else _NO_LBAD[0]
        tree_mask_one(bin.heightmap, bin.boxes, bin.n, a, b, h, bin.H, m * self.mass_coef, one,
                      z, t.robust, bin.mass, t.load, t.moment, t.e_start, t.e_cnt, t.e_dst,
                      t.e_rect, t.e_F, t.e_Q, mg, self.tilt, self.cop,
                      self._limits(bin) if lim else bin.max_load, lim, lbad, t.upper,
                      self.load_bound)
        if lim and lbad[x, y]:
            return False
        if not one[x, y] and self.lp == 2:
            from bpp3d.stability.equilibrium import rescue

            return bool(rescue(bin, t, item, [(o, x, y)], m * self.mass_coef, mg,
                               self.mu, tilt=self.tilt)[0])
        if not one[x, y] and self.lp == 1:
            from bpp3d.stability.equilibrium import equilibrium_exists

            return equilibrium_exists(bin, t, item, o, x, y, m * self.mass_coef, mg,
                                      tilt=self.tilt)
        return bool(one[x, y])


@dataclass(frozen=True)
class PalletLimits:
    """Whole-pallet limits of the ``stacking_tree`` rule (its class docstring): total mass,
    stack height and the pallet's XY centre of mass (rectangle ``(x0, y0, x1, y1)``, cells).
    Each placement is checked with the new item on the pallet; ``inf`` bounds are off."""

    max_weight: float = math.inf
    max_height: float = math.inf
    com: tuple[float, float, float, float] = (-math.inf, -math.inf, math.inf, math.inf)

    def __post_init__(self):
        x0, y0, x1, y1 = self.com
        if not (self.max_weight > 0 and self.max_height > 0 and x0 <= x1 and y0 <= y1):
            raise ValueError(f"bad pallet limits: max_weight {self.max_weight}, max_height "
                             f"{self.max_height}, centre-of-mass box {self.com}")

    @property
    def active(self) -> bool:
        return (math.isfinite(self.max_weight) or math.isfinite(self.max_height)
                or any(math.isfinite(v) for v in self.com))

    def filter(self, bin: Bin, item, out: np.ndarray, z_out: np.ndarray, mass: float,
               orientations=(0, 1)) -> None:
        """Clear, in place, the LPs of ``out`` (with resting heights ``z_out``) that break a
        limit when the item (mass ``mass``) goes there."""
        n = bin.n
        M = float(bin.mass[:n].sum()) + mass
        if M > self.max_weight * (1 + 1e-12):
            out[...] = 0
            return
        l, w, h = int(item[0]), int(item[1]), int(item[2])
        bx = bin.boxes[:n]
        sx = float(bin.mass[:n] @ (bx[:, 0] + 0.5 * bx[:, 3]))
        sy = float(bin.mass[:n] @ (bx[:, 1] + 0.5 * bx[:, 4]))
        x0, y0, x1, y1 = self.com
        for o in orientations:
            a, b = (l, w) if o == 0 else (w, l)
            if math.isfinite(self.max_height):
                out[o] &= (z_out[o] + h <= self.max_height + 1e-9).astype(out.dtype)
            if any(math.isfinite(v) for v in self.com):
                gx = (sx + mass * (np.arange(bin.L) + 0.5 * a)) / M
                gy = (sy + mass * (np.arange(bin.W) + 0.5 * b)) / M
                okx = (gx >= x0 - 1e-9) & (gx <= x1 + 1e-9)
                oky = (gy >= y0 - 1e-9) & (gy <= y1 + 1e-9)
                out[o] &= (okx[:, None] & oky[None, :]).astype(out.dtype)


# ``tree_mask_one``'s load-violation output when there are no limits (it is never written)
_NO_LBAD = np.zeros((1, 1, 1), dtype=np.uint8)


def _square(item) -> bool:
    return int(item[0]) == int(item[1])


def _dilate(m: np.ndarray, J: int) -> np.ndarray:
    """``m`` (2, L, W) grown by ``J`` cells in x and y (a square window)."""
    out = m.astype(bool).copy()
    for o in range(m.shape[0]):
        acc = np.zeros_like(out[o])
        L, W = acc.shape
        for dx in range(-J, J + 1):
            for dy in range(-J, J + 1):
                acc[max(0, dx):L + min(0, dx), max(0, dy):W + min(0, dy)] |= \
                    out[o][max(0, -dx):L + min(0, -dx), max(0, -dy):W + min(0, -dy)]
        out[o] = acc
    return out


def lazy_act(policy, rule: "StackingTreeRule", bin: Bin, item, obs: dict, mass=None,
             max_rejects: int = 64):
    """``policy``'s action on the full ``stacking_tree`` mask without computing it: the
    policy picks on the centroid screen (a superset), each pick is checked with the tree on
    its LP alone, a rejected pick is dropped and the policy picks again. Exact for policies
    with ``argmin_over_mask`` (the pick on a superset that turns out feasible is the minimum
    over the feasible set too). Returns ``(action, checks)``, action None when no LP is
    feasible; after ``max_rejects`` rejections it falls back to the full mask."""
    z = np.empty((2, bin.L, bin.W), dtype=np.int32)
    screen = KernelRule.mask(rule, bin, item, None, z)
    l, w = int(item[0]), int(item[1])
    checks = 0
    while screen.any():
        o, x, y = policy.act({**obs, "mask": screen})
        checks += 1
        if rule.feasible(bin, item, o, x, y, mass=mass):
            return (int(o), int(x), int(y)), checks
        screen[o, x, y] = 0
        if l == w:
            screen[1 - o, x, y] = 0
        if checks >= max_rejects:
            full = rule.mask(bin, item, mass=mass)
            return ((tuple(int(v) for v in policy.act({**obs, "mask": full})), checks)
                    if full.any() else (None, checks))
    return None, checks


def any_feasible(rule: Rule, bin: Bin, item, mass: float | None = None,
                 tries: int = 32) -> bool:
    """Whether ``item`` has a feasible placement on ``bin`` under ``rule``: exactly
    ``rule.mask(bin, item, mass=mass).any()`` (see :func:`feasible_lp`)."""
    return feasible_lp(rule, bin, item, mass, tries) is not None


def feasible_lp(rule: Rule, bin: Bin, item, mass: float | None = None, tries: int = 32,
                hint=None) -> tuple[int, int, int] | None:
    """A feasible placement ``(o, x, y)`` of ``item`` on ``bin`` under ``rule``, or None
    when ``rule.mask(bin, item, mass=mass)`` has none (exact). Cheaper than the mask for the
    stacking tree without drift: ``hint`` (an LP that stood on a similar bin) is checked
    first, then the ``tries`` lowest LPs one at a time (most often one of them stands), then
    the centroid screen (a superset of the mask, as in :func:`lazy_act`) lowest first, less
    the LPs already checked; after ``tries`` rejections there the full mask answers."""

    def from_mask():
        m = rule.mask(bin, item, mass=mass)
        return tuple(int(v) for v in np.unravel_index(int(np.argmax(m)), m.shape)) \
            if m.any() else None

    if not isinstance(rule, StackingTreeRule) or rule.drift:
        return from_mask()
    if hint is not None and rule.feasible(bin, item, *hint, mass=mass):
        return tuple(hint)
    l, w, h = int(item[0]), int(item[1]), int(item[2])
    zs, where = [], []
    for o in ((0,) if l == w else (0, 1)):
        a, b = (l, w) if o == 0 else (w, l)
        if a > bin.L or b > bin.W or h > bin.H:
            continue
        z = K.window_max(bin.heightmap, a, b).ravel()
        ok = np.flatnonzero(z + h <= bin.H)
        zs.append(z[ok])
        where.append((o, ok, bin.W - b + 1))
    n = sum(len(z) for z in zs)
    if n == 0:
        return None
    allz = np.concatenate(zs)
    k = min(tries, n)
    low = np.argpartition(allz, k - 1)[:k]
    low = low[np.argsort(allz[low], kind="stable")]
    offs = np.cumsum([0] + [len(z) for z in zs])
    checked = set()
    for i in low:
        j = int(np.searchsorted(offs, i, side="right")) - 1
        o, ok, my = where[j]
        x, y = divmod(int(ok[i - offs[j]]), my)
        if rule.feasible(bin, item, o, x, y, mass=mass):
            return (o, x, y)
        checked.add((o, x, y))
    z = np.empty((2, bin.L, bin.W), dtype=np.int32)
    screen = KernelRule.mask(rule, bin, item, None, z)
    for o, x, y in checked:  # rejected above (a square item's turn is the same LP)
        screen[o, x, y] = 0
        if l == w:
            screen[1 - o, x, y] = 0
    idx = np.flatnonzero(screen)
    order = idx[np.argsort(z.ravel()[idx], kind="stable")]
    for i in order[:tries]:
        o, x, y = (int(v) for v in np.unravel_index(i, screen.shape))
        if rule.feasible(bin, item, o, x, y, mass=mass):
            return (o, x, y)
    return from_mask() if len(order) > tries else None


def none_rule() -> Rule:
    return KernelRule(K.RULE_NONE, np.zeros(3), "none")


def heuristic_rule(r4: float = 0.6, r3: float = 0.8, r_any: float = 0.95) -> Rule:
    """Zhao 2020's support heuristic; ``heuristic_rule(0.5, 0.85, 0.95)`` is the 2021 code's."""
    for v in (r4, r3, r_any):
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"heuristic thresholds must be in [0, 1], got {(r4, r3, r_any)}")
    return KernelRule(K.RULE_HEURISTIC, np.array([r4, r3, r_any], dtype=np.float64), "heuristic")


def centroid_rule(margin: float = STRICT) -> Rule:
    """The new item's centroid inside its contact hull by ``margin`` cells (0: boundary ok)."""
    if margin < 0:
        raise ValueError(f"margin must be ≥ 0, got {margin}")
    return KernelRule(K.RULE_CENTROID, np.array([margin, 0.0, 0.0]), "centroid")


RULES: dict[str, Callable[..., Rule]] = {
    "none": none_rule,
    "heuristic": heuristic_rule,
    "centroid": centroid_rule,
    "stacking_tree": StackingTreeRule,
}  # and "physics", which bpp3d.stability.physics registers (the package imports it)


DEFAULT_RULE = "stacking_tree"


def register_rule(name: str, factory: Callable[..., Rule]) -> None:
    """Make a rule available by name (``get_rule``, ``--stability``)."""
    RULES[name] = factory


def get_rule(rule: str | Rule | None = None, **options) -> Rule:
    """A rule by name (or pass an instance through). Unknown names raise ``ValueError``.

    Options may ride along in the name: ``"stacking_tree:margin=0.25"``,
    ``"heuristic:r4=0.5,r3=0.85,r_any=0.95"``.
    """
    if isinstance(rule, Rule):
        return rule
    name = DEFAULT_RULE if rule is None else rule
    if ":" in name:
        name, _, spec = name.partition(":")
        for kv in filter(None, spec.split(",")):
            k, eq, v = kv.partition("=")
            try:
                if not eq:
                    raise ValueError
                options[k.strip()] = float(v)
            except ValueError:
                raise ValueError(f"bad rule option {kv!r} in {rule!r}; use NAME:key=value,...") \
                    from None
    if name not in RULES:
        raise ValueError(f"unknown stability rule {name!r}; choose from {', '.join(sorted(RULES))}")
    try:
        return RULES[name](**options)
    except TypeError as e:
        raise ValueError(f"bad options for rule {name!r}: {e}") from None


# Scratch scenes of :func:`warm_up`: random items (sides 1-5) at random feasible LPs of a
# 10×10×10 bin. These two seeds reach every kernel of the default rule, its LP second chance
# and the reuse of collapse certificates included (found by tracing the kernels' calls over
# 40 seeds; tests/test_packer.py checks that nothing compiles after the warm-up).
WARM_UP_SEEDS = (1, 35)
WARM_UP_ITEMS = 40


def warm_up(rule: str | Rule | None = None) -> None:
    """Run ``rule``'s kernels on scratch bins, masks and single-LP verdicts, so that numba
    compiles them (or loads them from its cache) now and not inside the first timed decision
    that reaches them: on a fresh machine that is seconds. Deterministic; it changes nothing
    but the kernels' compiled code. Rules without kernels (``physics``) are left alone."""
    rule = get_rule(rule)
    if not isinstance(rule, KernelRule):
        return
    for seed in WARM_UP_SEEDS:
        rng = np.random.default_rng(seed)
        b = Bin(10, 10, 10)
        for _ in range(WARM_UP_ITEMS):
            item = rng.integers(1, 6, 3)
            m = rule.mask(b, item)
            idx = np.flatnonzero(m)
            if not len(idx):
                continue
            o, x, y = (int(v) for v in np.unravel_index(idx[rng.integers(len(idx))], m.shape))
            rule.feasible(b, item, o, x, y)
            b.place(item, o, x, y)


def compute_mask(bin: Bin, item, rule: str | Rule | None = None) -> np.ndarray:
    """``M[o, x, y]`` for ``item`` on ``bin`` under ``rule`` (default: the environment's)."""
    return get_rule(rule).mask(bin, item)
