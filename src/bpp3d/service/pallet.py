"""The planning terminal's digital twin of one pallet (section 4.1).

The pallet is kept twice: as the boxes the robot reported, in centimetres (the truth as far
as the planner knows it), and as a :class:`~bpp3d.core.bin.Bin` on the planner's grid, which
the masks and policies see. A reported box enters the grid *conservatively*: every cell its
footprint touches (beyond a tolerance) is covered, and its top is rounded up, so a drifted
box can only make the twin look fuller than the pallet is — never emptier, which is what
would send the next box into it.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from bpp3d.agents.heuristics import decide
from bpp3d.core.bin import MAX_SIDE, Bin, check_bin_size, mass_unit_kg, oriented


REF_DENSITY_KG_M3 = 200.0  # a box reported without ``kg`` weighs its volume at this density
MAX_VISIBLE = 20  # boxes a plan request may show (the search is exponential in them)
MAX_VETOES = 8    # picks the fine twin may veto in one plan (then the last pick stands)
CLEAR_CM = 0.5    # overlap a plan may have with a reported box: the cartons' give and the
#                   detection's size error (each ~0.3 cm)
FINE_CM = 1.0     # the fine twin's cell: the real poses, to the centimetre
FINE_SHRINK_CM = 0.5  # each side of a box in the fine twin: reports overlap by up to the
#                       cartons' give (0.3 cm) plus the detection's size error (~0.3 cm)


def fine_factor(grid, cell_cm: float) -> int:
    """Fine cells per planning cell along each side: the fine twin's cell is about
    :data:`FINE_CM`, within the largest bin a :class:`Bin` holds (``MAX_SIDE`` cells a side)."""
    return max(1, min(round(cell_cm / FINE_CM), MAX_SIDE // max(grid)))


class PalletError(ValueError):
    """A request the pallet cannot honour; ``code`` is the machine-readable kind. ``extra``:
    fields the error reply carries besides the message (a ``correction`` for a refused
    report)."""

    def __init__(self, code: str, message: str, extra: dict | None = None):
        super().__init__(message)
        self.code = code
        self.extra = extra or {}


@dataclass(frozen=True)
class PalletSpec:
    """What ``open`` fixes: size, grid cell, tolerance and the pallet's pose in the robot frame
    (origin of the pallet's front-left-bottom corner and yaw about z, section 4.1)."""

    pallet: str
    bin_cm: tuple[float, float, float]
    cell_cm: float
    tol_cm: float = 1.0
    origin_cm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    support: str = "levels"  # levels: a top between grid levels carries nothing (safe);
    #                          rounded: it carries at its rounded-up level (the paper's grid)
    max_kg: float | None = None         # pallet limits (None: none): total weight,
    max_height_cm: float | None = None  # the stack's height,
    com_cm: tuple[float, float, float, float] | None = None  # the centre of mass's window
    #                                     (x0, x1, y0, y1) on the pallet, boxes' weights in

    def to_dict(self) -> dict:
        d = asdict(self)
        d["bin_cm"], d["origin_cm"] = list(self.bin_cm), list(self.origin_cm)
        for k in ("max_kg", "max_height_cm", "com_cm"):
            if d[k] is None:
                del d[k]
        if self.com_cm is not None:
            d["com_cm"] = list(self.com_cm)
        return d

    @property
    def limits(self) -> tuple:
        """The pallet limits as a hashable key (all None: none)."""
        return (self.max_kg, self.max_height_cm, self.com_cm)

    @classmethod
    def from_dict(cls, d: dict) -> "PalletSpec":
        return cls(str(d["pallet"]), tuple(float(v) for v in d["bin_cm"]), float(d["cell_cm"]),
                   float(d.get("tol_cm", 1.0)), tuple(float(v) for v in d.get("origin_cm",
                                                                              (0, 0, 0))),
                   float(d.get("yaw_deg", 0.0)), str(d.get("support", "levels")),
                   d.get("max_kg"), d.get("max_height_cm"),
                   None if d.get("com_cm") is None else tuple(float(v) for v in d["com_cm"]))

    def grid(self) -> tuple[int, int, int]:
        """Bin size in cells; every side must be a whole number of cells."""
        if not self.cell_cm > 0 or not math.isfinite(self.cell_cm):
            raise PalletError("bad_request", f"cell_cm must be a positive number, got "
                              f"{self.cell_cm}")
        out = []
        for v in self.bin_cm:
            n = v / self.cell_cm
            if not math.isfinite(n) or abs(n - round(n)) > 1e-6 * max(1.0, n):
                raise PalletError("bad_request", f"bin side {v} cm is not a whole number of "
                                  f"{self.cell_cm} cm cells")
            out.append(int(round(n)))
        try:
            return check_bin_size(out)
        except ValueError as e:
            raise PalletError("bad_request", f"pallet grid {tuple(out)}: {e}") from None


@dataclass
class Box:
    """A box as the robot placed it: true (measured) item size, orientation, placed size and
    front-left-bottom corner, all in cm."""

    item_cm: tuple[float, float, float]
    orientation: int
    size_cm: tuple[float, float, float]
    pos_cm: tuple[float, float, float]
    kg: float | None = None           # its weight (None: uniform density, REF_DENSITY_KG_M3)
    max_load_kg: float | None = None  # the most it may carry on its top (None: no limit)

    def to_dict(self) -> dict:
        d = {"item_cm": list(self.item_cm), "orientation": self.orientation,
             "size_cm": list(self.size_cm), "pos_cm": list(self.pos_cm)}
        if self.kg is not None:
            d["kg"] = self.kg
        if self.max_load_kg is not None:
            d["max_load_kg"] = self.max_load_kg
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Box":
        return cls(tuple(d["item_cm"]), int(d["orientation"]), tuple(d["size_cm"]),
                   tuple(d["pos_cm"]), d.get("kg"), d.get("max_load_kg"))


@dataclass
class Pallet:
    """One pallet's twin. Besides the boxes, it keeps what corrective placement needs: the
    last plan (``planned``: the target a correction sends the box back to), the grid as it
    was before the last box (``before``: a re-placed box replaces the last one), and the
    corrections issued for the last box (``tries``; ``pending``: the one the robot has not
    answered yet)."""

    spec: PalletSpec
    bin: Bin = field(init=False)
    boxes: list[Box] = field(default_factory=list)
    planned: dict | None = field(default=None, init=False)
    before: tuple | None = field(default=None, init=False, repr=False)
    tries: int = field(default=0, init=False)
    pending: dict | None = field(default=None, init=False)
    fine: Bin = field(init=False, repr=False)

    def __post_init__(self):
        L, W, H = self.spec.grid()
        self.bin = Bin(L, W, H)
        # the fine twin: the reported poses on a ~1 cm grid (k fine cells a planning cell),
        # where the stability verdict on a report is taken — the planning grid's
        # conservative raster cannot say where a drifted box's centroid is
        k = fine_factor((L, W, H), self.spec.cell_cm)
        self.fine_cm = self.spec.cell_cm / k
        self.fine = Bin(L * k, W * k, H * k)

    # -- geometry helpers -------------------------------------------------------------------
    @property
    def c(self) -> float:
        return self.spec.cell_cm

    def item_cells(self, item_cm) -> tuple[int, int, int]:
        """Grid size of a box: each side rounded up to whole cells, less the tolerance (a
        30.2 cm side is 3 cells of 10 cm, a 31.5 cm side 4)."""
        c, tol = self.c, min(self.spec.tol_cm, 0.49 * self.c)
        return tuple(max(1, math.ceil((float(v) - tol) / c)) for v in item_cm)

    def check_item(self, item_cm, what: str = "item") -> tuple[float, float, float]:
        vals = _vec3(item_cm, what)
        if any(v <= 0 for v in vals):
            raise PalletError("bad_request", f"{what} sides must be > 0 cm, got {list(vals)}")
        g = self.item_cells(vals)
        L, W, H = self.bin.size
        if g[2] > H or not ((g[0] <= L and g[1] <= W) or (g[1] <= L and g[0] <= W)):
            raise PalletError("too_big", f"{what} {list(vals)} cm does not fit the "
                              f"{list(self.spec.bin_cm)} cm pallet in any orientation")
        return vals

    def _mass(self, item_cm, kg: float | None = None) -> float:
        """A box's mass in the grid's units (:func:`bpp3d.core.bin.mass_unit_kg` of a cell at
        :data:`REF_DENSITY_KG_M3`): its true volume in cells when no ``kg`` is given."""
        return _mass_units(item_cm, kg, self.c)

    @property
    def utilization(self) -> float:
        """Packed (reported) volume over the pallet's volume."""
        L, W, H = self.spec.bin_cm
        return sum(float(np.prod(b.item_cm)) for b in self.boxes) / (L * W * H)

    def robot_pose(self, pos_cm, size_cm, orientation: int) -> dict:
        """The box's centre and yaw in the robot frame (the pallet's alignment, section 4.1)."""
        cx = pos_cm[0] + size_cm[0] / 2
        cy = pos_cm[1] + size_cm[1] / 2
        cz = pos_cm[2] + size_cm[2] / 2
        t = math.radians(self.spec.yaw_deg)
        ox, oy, oz = self.spec.origin_cm
        return {"center_cm": [round(ox + math.cos(t) * cx - math.sin(t) * cy, 3),
                              round(oy + math.sin(t) * cx + math.cos(t) * cy, 3),
                              round(oz + cz, 3)],
                "yaw_deg": round((self.spec.yaw_deg + 90.0 * orientation) % 360.0, 6)}

    # -- planning ---------------------------------------------------------------------------
    def plan(self, items_cm, policy, rule, search=None, seed: int = 0, fine_rule=None,
             veto=(), fine_mask: bool = False, kg: float | None = None) -> dict:
        """Where to put the first of the visible items (arrival order), weighing ``kg`` (None:
        uniform density). ``search``: a
        ``(Planner, SearchConfig)`` pair for BPP-k with k > 1 (section 3.4). ``fine_rule``:
        the rule on the fine twin's cells; a pick it finds unstable where the box would
        really rest (the grid's raster of drifted or non-unit boxes is only conservative in
        space, not in balance) is vetoed and the policy picks again, up to
        :data:`MAX_VETOES` times. ``veto``: placements ``(o, x, y)`` not to choose.
        ``fine_mask``: the mask itself comes from the fine twin (``fine_rule``, at the grid's
        LPs; only the clearance test vetoes then): real heights and real sizes, so a 15 cm
        box on 10 cm cells carries what fits on it (see :meth:`fine_mask`)."""
        t0 = time.perf_counter()
        if not isinstance(items_cm, list) or not items_cm:
            raise PalletError("bad_request", "items_cm must be a non-empty list of [l, w, h]")
        if len(items_cm) > MAX_VISIBLE:
            raise PalletError("bad_request", f"at most {MAX_VISIBLE} visible items, got "
                              f"{len(items_cm)}")
        items = [self.check_item(it, f"item {i}") for i, it in enumerate(items_cm)]
        grid = np.array([self.item_cells(it) for it in items], dtype=np.int32)
        first = grid[0]
        veto = set(tuple(int(v) for v in a) for a in veto)
        vetoed = 0
        kg = check_kg(kg, "kg")
        fmask = self.fine_mask(items[0], fine_rule, kg) if fine_mask else None
        while True:
            action, info = self._decide(items[0], grid, policy, rule, search, seed, veto,
                                        None if fmask is None else fmask.copy(), kg)
            o, x, y = action
            if fine_mask:
                if vetoed >= MAX_VETOES or self.clear(self._box_at(items[0], o, x, y)):
                    break
            elif fine_rule is None or vetoed >= MAX_VETOES or \
                    self.fine_ok(items[0], o, x, y, fine_rule, kg):
                break
            veto.add(action)
            vetoed += 1
        a, b, _ = oriented(first, o)
        z = self.bin.z_at(x, y, a, b)
        size = oriented_f(items[0], o)
        pos = [x * self.c, y * self.c, z * self.c]
        if fine_mask:  # where it really comes down
            pos[2] = self._box_at(items[0], o, x, y).pos_cm[2]
        out = {"pos_cm": pos, "orientation": o, "size_cm": list(size), "cell": [x, y],
               "z_cell": z, "k": len(grid), "robot": self.robot_pose(pos, size, o)}
        if "tree_checks" in info:
            out["tree_checks"] = info["tree_checks"]
        elif info:
            out["search"] = {k: v for k, v in info.items() if isinstance(v, (int, float, str))}
        if fine_rule is not None:
            out["vetoed"] = vetoed  # picks the fine twin found unstable
        out["decision_ms"] = round((time.perf_counter() - t0) * 1e3, 3)
        self.planned = {"item_cm": list(items[0]), "pos_cm": pos, "orientation": o,
                        "size_cm": list(size), "seq": len(self.boxes)}
        return out

    def fine_ok(self, item_cm, o: int, x: int, y: int, fine_rule, kg=None) -> bool:
        """Whether the box placed at grid LP ``(x, y)`` really rests where the grid puts it
        (no higher: a drifted neighbour the grid's tolerance lets through is in the way) and
        is stable there, on the fine twin."""
        box = self._box_at(item_cm, o, x, y, kg)
        a, b, _ = oriented(self.item_cells(item_cm), o)
        if box.pos_cm[2] > self.bin.z_at(x, y, a, b) * self.c + self.spec.tol_cm:
            return False
        return self.clear(box) and self.stable(box, fine_rule)

    def clear(self, box: Box) -> bool:
        """Nothing is in the way of ``box`` coming down from above to its pose: no reported
        box overlaps its footprint by more than :data:`CLEAR_CM` in x and y with a top above
        its bottom — beside it, or overhanging it higher up. The grid's tolerance lets a
        20 cm box into a 19.3 cm gap beside a drifted neighbour, and under a neighbour's
        8 mm overhang; the real pallet does not."""
        (x, y, z), (a, b, _) = box.pos_cm, box.size_cm
        t = CLEAR_CM
        return not any(_overlap(x, a, q.pos_cm[0], q.size_cm[0]) > t
                       and _overlap(y, b, q.pos_cm[1], q.size_cm[1]) > t
                       and q.pos_cm[2] + q.size_cm[2] > z + t for q in self.boxes)

    def _box_at(self, item_cm, o: int, x: int, y: int, kg=None) -> Box:
        """The box as it would really rest at grid LP ``(x, y)``: its real size, on the fine
        twin's height map there."""
        size = oriented_f(item_cm, o)
        x0, x1, y0, y1 = self._fine_span(x * self.c, y * self.c, size[0], size[1])
        z = self.fine.z_at(x0, y0, max(1, x1 - x0), max(1, y1 - y0)) * self.fine_cm
        return Box(tuple(item_cm), o, size, (x * self.c, y * self.c, z), kg)

    def _fine_span(self, x, y, a, b) -> tuple[int, int, int, int]:
        """Fine cells ``[x0, x1) × [y0, y1)`` of a footprint, each side shrunk by
        :data:`FINE_SHRINK_CM` (empty spans possible)."""
        fc, s = self.fine_cm, FINE_SHRINK_CM
        L, W, _ = self.fine.size
        r = _round_half_up
        return (max(0, r((x + s) / fc)), min(L, r((x + a - s) / fc)),
                max(0, r((y + s) / fc)), min(W, r((y + b - s) / fc)))

    def fine_mask(self, item_cm, rule, kg=None) -> np.ndarray:
        """``M[o, x, y]`` on the planning grid, taken on the fine twin: the box, at its real
        size (shrunk as every box there), at the fine LP of grid LP ``(x, y)``, where it
        really comes down, under ``rule`` (the rule for the fine cells)."""
        fc, k = self.fine_cm, round(self.c / self.fine_cm)
        x0, x1, y0, y1 = self._fine_span(0.0, 0.0, float(item_cm[0]), float(item_cm[1]))
        h = max(1, _round_half_up(float(item_cm[2]) / fc))
        L, W = self.bin.L, self.bin.W
        out = np.zeros((2, L, W), dtype=np.uint8)
        if x1 <= x0 or y1 <= y0:
            return out
        only = np.zeros((2, self.fine.L, self.fine.W), dtype=bool)
        for o, (ox, oy) in enumerate(((x0, y0), (y0, x0))):
            only[o, ox::k, oy::k] = True
        m = rule.mask(self.fine, (x1 - x0, y1 - y0, h), mass=self._fine_mass(item_cm, kg),
                      only=only)
        for o, (ox, oy) in enumerate(((x0, y0), (y0, x0))):
            sub = m[o, ox::k, oy::k][:L, :W]
            out[o, :sub.shape[0], :sub.shape[1]] = sub
        return out

    def _decide(self, item_cm, grid, policy, rule, search, seed, veto, fmask=None,
                kg=None) -> tuple:
        """The policy's pick ``(o, x, y)`` for ``grid[0]`` on the grid, and what it reports
        (``fmask``: the mask to pick on, from :meth:`fine_mask`)."""
        from bpp3d.stability.rules import StackingTreeRule, lazy_act

        first = grid[0]
        mass = self._mass(item_cm, kg)
        no_fit = PalletError("no_fit", f"item {list(item_cm)} cm has no stable placement "
                             f"left on pallet {self.spec.pallet!r}")
        obs = {"heightmap": self.bin.heightmap.copy(), "boxes": grid}
        action = None
        info: dict = {}
        multi = search is not None and len(grid) > 1 and not veto
        if fmask is None and not multi and not veto \
                and getattr(policy, "argmin_over_mask", False) \
                and isinstance(rule, StackingTreeRule) and not rule.drift:
            # exact, and the tree runs on the picks only (see lazy_act)
            action, checks = lazy_act(policy, rule, self.bin, first, obs, mass)
            if action is None:
                raise no_fit
            mask = None
            info = {"tree_checks": checks}  # picks the tree checked (1: the first was stable)
        else:
            mask = fmask if fmask is not None else rule.mask(self.bin, first, mass=mass)
            for o, x, y in veto:
                mask[o, x, y] = 0
                if first[0] == first[1]:
                    mask[1 - o, x, y] = 0
            if not mask.any():
                raise no_fit
            obs["mask"] = mask
        if multi:
            from bpp3d.search.lookahead import search as run_search

            planner, cfg = search
            action, info = run_search(planner, self.bin.copy(), grid, cfg, seed=seed)
            if action is not None and not mask[action]:
                action = None
        if action is None:  # a one-step lookahead simulates on the pallet itself
            action = decide(policy, self.bin, first, mass, obs, rule)
        o, x, y = (int(v) for v in action)
        if not (0 <= o < 2 and 0 <= x < self.bin.L and 0 <= y < self.bin.W) or \
                (mask is not None and not mask[o, x, y]):
            raise PalletError("internal", f"the policy chose an infeasible placement {action}")
        return (o, x, y), info

    # -- the robot's report ------------------------------------------------------------------
    def validate_place(self, item_cm, pos_cm, orientation) -> Box:
        """The box the robot reports, checked: inside the pallet, not overlapping a packed box,
        resting on the floor or on a box (within 2 × ``tol_cm``)."""
        return self.check_place(self.parse_box(item_cm, pos_cm, orientation))

    def parse_box(self, item_cm, pos_cm, orientation, kg=None, max_load_kg=None) -> Box:
        """The reported box, its fields checked but not its place on the pallet."""
        item = self.check_item(item_cm)
        if orientation not in (0, 1) or isinstance(orientation, bool):
            raise PalletError("bad_request", f"orientation must be 0 or 1, got {orientation!r}")
        pos = _vec3(pos_cm, "pos_cm")
        return Box(item, int(orientation), oriented_f(item, orientation), pos,
                   check_kg(kg, "kg"), check_kg(max_load_kg, "max_load_kg", zero_ok=True))

    def check_place(self, box: Box) -> Box:
        """``box`` if it is inside the pallet, overlaps no packed box and rests on the floor or
        on boxes (all within 2 × ``tol_cm``); else :class:`PalletError`."""
        pos, size = box.pos_cm, box.size_cm
        # twice the grid tolerance: a report carries the detection's size error and the give
        # of cartons pushed against each other, on top of what the grid rounds away
        tol = 2.0 * self.spec.tol_cm
        L, W, H = self.spec.bin_cm
        if pos[0] < -tol or pos[1] < -tol or pos[2] < -tol or pos[0] + size[0] > L + tol \
                or pos[1] + size[1] > W + tol or pos[2] + size[2] > H + tol:
            raise PalletError("out_of_bin", f"box {list(size)} cm at {list(pos)} leaves the "
                              f"{list(self.spec.bin_cm)} cm pallet")
        rest = 0.0
        for j, bx in enumerate(self.boxes):
            ox = _overlap(pos[0], size[0], bx.pos_cm[0], bx.size_cm[0])
            oy = _overlap(pos[1], size[1], bx.pos_cm[1], bx.size_cm[1])
            if ox <= 0.01 or oy <= 0.01:
                continue  # side by side
            top = bx.pos_cm[2] + bx.size_cm[2]
            oz = _overlap(pos[2], size[2], bx.pos_cm[2], bx.size_cm[2])
            if ox > tol and oy > tol and oz > tol:
                raise PalletError("overlap", f"box at {list(pos)} overlaps packed box {j} at "
                                  f"{list(bx.pos_cm)} by {oz:.2f} cm in height")
            if top <= pos[2] + tol:  # any overlap may carry it: the robot saw it rest there
                rest = max(rest, top)
        if pos[2] > rest + tol:
            raise PalletError("floating", f"box at {list(pos)} floats {pos[2] - rest:.2f} cm "
                              f"above its support at {rest:.2f} cm")
        return box

    def stable(self, box: Box, rule) -> bool:
        """The rule's verdict on the reported box (before it is added), taken on the fine
        twin: the box where it really is, resting where it really rests, its weight at its
        real centroid, every packed box with it. ``rule``: the rule for the fine twin's
        cells. A box the fine twin finds nothing under (it hangs over an edge it barely
        touches) is unstable."""
        f = self._fine_raster(box)
        if f is None:
            return False
        x, y, a, b, h, zr = f
        z = self.fine.z_at(x, y, a, b)
        if zr > 0 and z < zr - 1:  # reported resting on something the fine twin lacks there
            return False
        return bool(rule.feasible(self.fine, (a, b, h), 0, x, y,
                                  mass=self._fine_mass(box.item_cm, box.kg)))

    def _fine_mass(self, item_cm, kg: float | None = None) -> float:
        return _mass_units(item_cm, kg, self.fine_cm)

    def _fine_raster(self, box: Box):
        """``(x, y, a, b, h, z)`` of a reported box on the fine twin — each side shrunk by
        :data:`FINE_SHRINK_CM` and rounded to fine cells, ``h`` from where it rests on the
        fine height map to its real top, ``z`` its real bottom — or None if nothing is
        left of it there."""
        fc = self.fine_cm
        (x, y, z), (a, b, h) = box.pos_cm, box.size_cm
        H = self.fine.H
        x0, x1, y0, y1 = self._fine_span(x, y, a, b)
        if x1 <= x0 or y1 <= y0:
            return None
        top = min(H, _round_half_up((z + h) / fc))
        zg = self.fine.z_at(x0, y0, x1 - x0, y1 - y0)
        if top <= zg:
            return None
        return x0, y0, x1 - x0, y1 - y0, top - zg, _round_half_up(z / fc)

    def apply(self, box: Box) -> None:
        """Add a validated box to both views.

        On the grid the box is two rectangles: for *support*, the cells it covers fully (a
        15 cm box on 10 cm cells carries what is above it on one cell, not two), up to the
        last grid level its top reaches (a 15 cm tall box supports nothing at 20 cm); for
        *occupancy*, every cell it touches, raised to its top rounded up. Boxes planned later
        thus never collide with it, and never count on support it does not give."""
        r = self._raster(box)
        self.before = (self.bin.copy(), self.fine.copy())
        f = self._fine_raster(box)
        if f is not None:
            m = self._fine_mass(box.item_cm, box.kg)
            self.fine.place((f[2], f[3], f[4]), 0, f[0], f[1], mass=m, volume=m,
                            max_load=_load_units(box.max_load_kg, self.fine_cm))
        hm = self.bin.heightmap
        if r.h > 0:
            mass = self._mass(box.item_cm, box.kg)
            self.bin.place((r.a, r.b, r.h), 0, r.x, r.y, mass=mass, volume=mass,
                           max_load=_load_units(box.max_load_kg, self.c))
        # else: no room for it on the grid's levels (the grid is rounded up beneath it, or
        # its top lies within one level of its bottom): it only raises the height map
        ring = hm[r.ox0:r.ox1, r.oy0:r.oy1]
        np.maximum(ring, r.occupied, out=ring)
        self.boxes.append(box)

    def withdraw_last(self) -> Box:
        """Take the last box off the twin (the robot lifts it to place it again): the grid
        returns to its state before that box."""
        if not self.boxes or self.before is None:
            raise PalletError("no_correction", "no box to re-place on pallet "
                              f"{self.spec.pallet!r}")
        (self.bin, self.fine), self.before = self.before, None
        return self.boxes.pop()

    def correction_target(self, box: Box, policy, rule, seq: int, fine_rule=None,
                          fine_mask: bool = False) -> dict | None:
        """Where a box reported at an unstable (or refused) pose should go instead, on the
        grid without it: the planned pose if the plan was for this box and the robot missed
        it; else — the box was put where planned, and it is still not right there — a fresh
        plan with that placement vetoed. None when nothing else is left."""
        p = self.planned
        planned = p is not None and p.get("seq") == seq and p["item_cm"] == list(box.item_cm)
        if planned and not (p["orientation"] == box.orientation and all(
                abs(u - v) <= self.spec.tol_cm for u, v in zip(p["pos_cm"][:2], box.pos_cm[:2]))):
            return {"pos_cm": list(p["pos_cm"]), "orientation": int(p["orientation"]),
                    "size_cm": list(p["size_cm"])}
        veto = {(box.orientation, round(box.pos_cm[0] / self.c), round(box.pos_cm[1] / self.c))}
        try:
            q = self.plan([list(box.item_cm)], policy, rule, fine_rule=fine_rule, veto=veto,
                          fine_mask=fine_mask, kg=box.kg)
        except PalletError:
            return None
        return {"pos_cm": q["pos_cm"], "orientation": q["orientation"], "size_cm": q["size_cm"]}

    def _raster(self, box: Box) -> "_Raster":
        c, tol = self.c, min(self.spec.tol_cm, 0.49 * self.c)
        L, W, H = self.bin.size
        (x, y, z), (a, b, h) = box.pos_cm, box.size_cm
        ox0, ox1 = _outer(x, a, c, tol, L)
        oy0, oy1 = _outer(y, b, c, tol, W)
        ix0, ix1 = _inner(x, a, c, tol, ox0, ox1)
        iy0, iy1 = _inner(y, b, c, tol, oy0, oy1)
        zg = self.bin.z_at(ix0, iy0, ix1 - ix0, iy1 - iy0)
        occupied = min(H, math.ceil((z + h - tol) / c))   # the top, rounded up
        level = math.floor((z + h + tol) / c)             # the cell level it truly reaches
        # a top between two levels carries nothing: the box enters one level lower, so no
        # box planned on the (rounded-up) height map finds it as a support
        top = occupied if level >= occupied or self.spec.support == "rounded" else occupied - 1
        return _Raster(ix0, iy0, ix1 - ix0, iy1 - iy0, zg, top - zg, occupied,
                       ox0, ox1, oy0, oy1)

    def status(self) -> dict:
        return {"pallet": self.spec.pallet, "bin_cm": list(self.spec.bin_cm),
                "cell_cm": self.spec.cell_cm, "grid": list(self.bin.size),
                "items": len(self.boxes), "utilization": round(self.utilization, 6),
                "boxes": [b.to_dict() for b in self.boxes]}


@dataclass(frozen=True)
class _Raster:
    """A reported box on the grid: support rectangle (x, y, a, b) at height z with grid height
    h (≤ 0: not on the grid), the occupied cells [ox0, ox1) × [oy0, oy1) up to ``occupied``."""

    x: int
    y: int
    a: int
    b: int
    z: int
    h: int
    occupied: int
    ox0: int
    ox1: int
    oy0: int
    oy1: int


def _outer(x: float, a: float, c: float, tol: float, n: int) -> tuple[int, int]:
    """Cells [lo, hi) the span [x, x + a) touches by more than ``tol``."""
    lo = min(max(0, math.floor((x + tol) / c)), n - 1)
    return lo, min(n, max(lo + 1, math.ceil((x + a - tol) / c)))


def _inner(x: float, a: float, c: float, tol: float, lo: int, hi: int) -> tuple[int, int]:
    """Cells [lo, hi) the span covers fully (within ``tol``); if none, the one it covers most."""
    i0, i1 = max(lo, math.ceil((x - tol) / c)), min(hi, math.floor((x + a + tol) / c))
    if i1 > i0:
        return i0, i1
    cover = [min(x + a, (k + 1) * c) - max(x, k * c) for k in range(lo, hi)]
    k = lo + int(np.argmax(cover))
    return k, k + 1


def check_kg(v, what: str, zero_ok: bool = False) -> float | None:
    """A weight in kg from a request: None, or a finite number > 0 (≥ 0 if ``zero_ok``)."""
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or v < 0 or (v == 0 and not zero_ok):
        raise PalletError("bad_request", f"{what} must be a number {'≥' if zero_ok else '>'} 0 "
                          f"(kg), got {v!r}")
    return float(v)


def parse_limits(v) -> dict:
    """``open``'s optional ``limits``: ``max_kg`` (> 0), ``max_height_cm`` (> 0) and
    ``com_cm`` ``[x0, x1, y0, y1]`` (x0 ≤ x1, y0 ≤ y1), each optional."""
    if v is None:
        return {}
    if not isinstance(v, dict) or set(v) - {"max_kg", "max_height_cm", "com_cm"}:
        raise PalletError("bad_request", "limits must be an object with max_kg, max_height_cm "
                          "and/or com_cm [x0, x1, y0, y1]")
    out = {"max_kg": check_kg(v.get("max_kg"), "limits.max_kg")}
    h = v.get("max_height_cm")
    if h is not None and (isinstance(h, bool) or not isinstance(h, (int, float))
                          or not math.isfinite(h) or h <= 0):
        raise PalletError("bad_request", f"limits.max_height_cm must be a number > 0, got {h!r}")
    out["max_height_cm"] = None if h is None else float(h)
    c = v.get("com_cm")
    if c is not None:
        if not isinstance(c, list) or len(c) != 4 or any(
                isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                for x in c) or c[0] > c[1] or c[2] > c[3]:
            raise PalletError("bad_request", "limits.com_cm must be [x0, x1, y0, y1] in cm "
                              f"with x0 ≤ x1 and y0 ≤ y1, got {c!r}")
        c = tuple(float(x) for x in c)
    out["com_cm"] = c
    return out


def limit_options(spec: PalletSpec, cell_cm: float) -> list[str]:
    """The ``stacking_tree`` options (:class:`~bpp3d.stability.rules.PalletLimits`, in the
    units of a bin of ``cell_cm`` cells) for ``spec``'s pallet limits."""
    opts = []
    if spec.max_kg is not None:
        unit = mass_unit_kg(cell_cm / 100.0, REF_DENSITY_KG_M3)
        opts.append(f"max_weight={spec.max_kg / unit:.9g}")
    if spec.max_height_cm is not None:
        opts.append(f"max_height={spec.max_height_cm / cell_cm:.9g}")
    if spec.com_cm is not None:
        x0, x1, y0, y1 = (v / cell_cm for v in spec.com_cm)
        opts += [f"com_x0={x0:.9g}", f"com_x1={x1:.9g}", f"com_y0={y0:.9g}", f"com_y1={y1:.9g}"]
    return opts


def _mass_units(item_cm, kg: float | None, cell_cm: float) -> float:
    """A box's mass in the units of a bin of ``cell_cm`` cells: one cell at
    :data:`REF_DENSITY_KG_M3` weighs one unit, so a box without ``kg`` weighs its volume."""
    if kg is None:
        return float(np.prod(item_cm)) / cell_cm ** 3
    return kg / mass_unit_kg(cell_cm / 100.0, REF_DENSITY_KG_M3)


def _load_units(max_load_kg: float | None, cell_cm: float) -> float | None:
    """A load limit in the same units (None: no limit)."""
    return None if max_load_kg is None else \
        max_load_kg / mass_unit_kg(cell_cm / 100.0, REF_DENSITY_KG_M3)


def _round_half_up(v: float) -> int:
    return int(math.floor(v + 0.5))


def oriented_f(item, o: int) -> tuple[float, float, float]:
    l, w, h = (float(v) for v in item)
    return (l, w, h) if o == 0 else (w, l, h)


def _overlap(a0: float, la: float, b0: float, lb: float) -> float:
    return min(a0 + la, b0 + lb) - max(a0, b0)


def _vec3(v, what: str) -> tuple[float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 3 or \
            any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v):
        raise PalletError("bad_request", f"{what} must be three numbers, got {v!r}")
    vals = tuple(float(x) for x in v)
    if not all(math.isfinite(x) for x in vals):
        raise PalletError("bad_request", f"{what} must be finite, got {v!r}")
    return vals
