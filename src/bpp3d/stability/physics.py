"""Physics reference: does a packing stand up in a rigid-body simulator (PyBullet)?

The paper (section 5.3) labels placements with the Bullet simulator. Here every item is a
dynamic box (its own mass — a Bin's ``mass``, a placement's ``"mass"`` — and ∝ volume
where it has none), added in placement order onto a static floor (and
optionally four walls); after each addition the scene is stepped for up to ``settle_steps``
and an item that moved more than ``pos_tol`` cells or tilted more than ``tilt_tol_deg``
degrees marks that placement as the first unstable one.

- :class:`PhysicsChecker` — ``check(placements)`` for a whole sequence; ``scene(bin)`` builds a
  base state once (pre-settled, snapshot with ``saveState``) and labels many candidate
  placements on it; ``check_state(bin, extra)`` is the one-candidate shortcut;
  ``Scene.top_loads()`` reads each item's load from the contact forces on its top.
- :func:`check_loads` / :func:`check_record_loads` — each box with a finite ``max_load``
  (fragile cartons): Bullet's load on its top against its limit.
- :func:`validate_placements` / :func:`load_placements_jsonl` — sanity checks for
  ``bpp3d evaluate --save-placements`` files before any physics.
- :class:`PhysicsRule` — the mask rule ``physics`` (slow: one simulation per feasible LP).

pybullet is imported lazily, so importing this module costs nothing without it.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from bpp3d.core.bin import Bin, oriented
from bpp3d.stability.rules import Rule, none_rule, register_rule


# ---------------------------------------------------------------------------------------
# validation of placement files
# ---------------------------------------------------------------------------------------
class PlacementError(ValueError):
    """A placement list is not a physically meaningful packing (one-line message)."""


def _int3(v, what: str, i: int) -> tuple[int, int, int]:
    try:
        vals = [float(t) for t in v]
    except (TypeError, ValueError):
        raise PlacementError(f"placement {i}: {what} must be three numbers, got {v!r}") from None
    if len(vals) != 3 or any(not math.isfinite(t) or t != int(t) for t in vals):
        raise PlacementError(f"placement {i}: {what} must be three integers, got {v!r}")
    return int(vals[0]), int(vals[1]), int(vals[2])


def _boxes_from_dicts(placements: Sequence[dict]) -> np.ndarray:
    rows = []
    for i, p in enumerate(placements):
        if not isinstance(p, dict):
            raise PlacementError(f"placement {i}: expected an object, got {type(p).__name__}")
        for key in ("size", "pos"):
            if key not in p:
                raise PlacementError(f"placement {i}: missing {key!r}")
        size, pos = _int3(p["size"], "size", i), _int3(p["pos"], "pos", i)
        if min(size) <= 0:
            raise PlacementError(f"placement {i}: non-positive size {list(size)}")
        if "item" in p and "orientation" in p:
            item = _int3(p["item"], "item", i)
            o = p["orientation"]
            if o not in (0, 1) or oriented(item, o) != size:
                raise PlacementError(f"placement {i}: size {list(size)} is not item "
                                     f"{list(item)} under orientation {o!r}")
        rows.append(pos + size)
    return np.array(rows, dtype=np.int64).reshape(-1, 6)


def validate_placements(bin_size, placements: Sequence[dict]) -> None:
    """Raise :class:`PlacementError` naming the first bad item, else return ``None``.

    Checks, per item in order: integer size/pos, positive size, size = oriented item, inside
    the bin, no positive-volume overlap with an earlier item, and (for ``z > 0``) a supporter
    placed before it whose top equals ``z`` with positive xy-overlap.
    """
    try:
        L, W, H = (int(v) for v in bin_size)
    except (TypeError, ValueError):
        raise PlacementError(f"bin size must be three integers, got {bin_size!r}") from None
    bx = _boxes_from_dicts(placements)
    lo, sz = bx[:, :3], bx[:, 3:]
    hi = lo + sz
    lim = np.array([L, W, H])
    for i in range(len(bx)):
        if (lo[i] < 0).any() or (hi[i] > lim).any():
            raise PlacementError(f"placement {i}: box at {lo[i].tolist()} size "
                                 f"{sz[i].tolist()} leaves the bin {[L, W, H]}")
        if i == 0:
            if lo[0, 2] > 0:
                raise PlacementError(f"placement 0: floats at z={lo[0, 2]} over an empty bin")
            continue
        ov = np.minimum(hi[:i], hi[i]) - np.maximum(lo[:i], lo[i])  # (i, 3) overlaps
        hit = np.flatnonzero((ov > 0).all(axis=1))
        if len(hit):
            raise PlacementError(f"placement {i}: overlaps placement {int(hit[0])}")
        z = lo[i, 2]
        if z > 0:
            sup = (hi[:i, 2] == z) & (ov[:, 0] > 0) & (ov[:, 1] > 0)
            if not sup.any():
                later = [j for j in range(i + 1, len(bx)) if hi[j, 2] == z
                         and min(hi[j, 0], hi[i, 0]) > max(lo[j, 0], lo[i, 0])
                         and min(hi[j, 1], hi[i, 1]) > max(lo[j, 1], lo[i, 1])]
                why = (f" (only placement {later[0]}, placed later, is under it)" if later
                       else "")
                raise PlacementError(f"placement {i}: floats at z={z} with nothing directly "
                                     f"beneath it{why}")


def load_placements_jsonl(path, validate: bool = True) -> list[dict]:
    """Read a ``--save-placements`` file: one ``{"bin", "placements", "utilization"}`` per line.

    Returns the records (``bin`` as a tuple). Blank lines are skipped; a malformed line raises
    :class:`PlacementError` ``"<path>:<line>: ..."``; ``validate`` also runs
    :func:`validate_placements` on each record.
    """
    with open(path, encoding="utf-8") as f:
        return parse_placements_jsonl(f, str(path), validate)


def parse_placements_jsonl(lines, name: str = "<input>", validate: bool = True) -> list[dict]:
    """:func:`load_placements_jsonl` on any iterable of lines (an upload's text, say)."""
    out = []
    for ln, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{name}:{ln}"
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            raise PlacementError(f"{where}: invalid JSON ({e.msg} at column {e.colno})") \
                from None
        if not isinstance(rec, dict):
            raise PlacementError(f"{where}: expected a JSON object")
        for key in ("bin", "placements"):
            if key not in rec:
                raise PlacementError(f"{where}: missing {key!r}")
        b = rec["bin"]
        real = "cell_m" in rec  # real poses (a cell's file): float sizes in units of cell_m
        if real:
            c = rec["cell_m"]
            if isinstance(c, bool) or not isinstance(c, (int, float)) or not (
                    math.isfinite(c) and c > 0):
                raise PlacementError(f"{where}: 'cell_m' must be a positive number, got {c!r}")
            ok = isinstance(b, list) and len(b) == 3 and all(
                not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
                and v > 0 for v in b)
            what = "three positive numbers"
        else:
            ok = isinstance(b, list) and len(b) == 3 and all(
                isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in b)
            what = "three positive integers"
        if not ok:
            raise PlacementError(f"{where}: 'bin' must be {what}, got {b!r}")
        if not isinstance(rec["placements"], list):
            raise PlacementError(f"{where}: 'placements' must be a list")
        rec["bin"] = tuple(b)
        if validate:
            try:
                if real:
                    validate_real_poses(rec["bin"], rec["placements"],
                                        REAL_TOL_M / float(rec["cell_m"]))
                else:
                    validate_placements(rec["bin"], rec["placements"])
            except PlacementError as e:
                raise PlacementError(f"{where}: {e}") from None
        out.append(rec)
    return out


# ---------------------------------------------------------------------------------------
# input normalisation
# ---------------------------------------------------------------------------------------
def _as_boxes(obj) -> tuple[np.ndarray, np.ndarray]:
    """(boxes (N,6) int [x,y,z,a,b,c], masses (N,) — NaN where unknown) from any input form."""
    if isinstance(obj, Bin):
        n = obj.n
        return obj.boxes[:n].astype(np.int64), obj.mass[:n].astype(np.float64)
    if isinstance(obj, np.ndarray):
        arr = np.asarray(obj, dtype=np.int64).reshape(-1, 6)
        return arr, np.full(len(arr), np.nan)
    rows, masses = [], []
    for p in obj:
        if isinstance(p, dict):
            rows.append(list(p["pos"]) + list(p["size"]))
            masses.append(float(p["mass"]) if p.get("mass") is not None else np.nan)
        elif hasattr(p, "pos") and hasattr(p, "size"):  # core.bin.Placement
            rows.append(list(p.pos) + list(p.size))
            masses.append(float(getattr(p, "mass", np.nan)))
        else:
            rows.append(list(p)[:6])
            masses.append(np.nan)
    return (np.array(rows, dtype=np.int64).reshape(-1, 6), np.array(masses, dtype=np.float64))


def _z_on(boxes: np.ndarray, x: int, y: int, a: int, b: int) -> int:
    """Resting height of footprint [x,x+a)×[y,y+b) on the boxes."""
    if len(boxes) == 0:
        return 0
    ov = (np.minimum(boxes[:, 0] + boxes[:, 3], x + a) > np.maximum(boxes[:, 0], x)) & \
         (np.minimum(boxes[:, 1] + boxes[:, 4], y + b) > np.maximum(boxes[:, 1], y))
    return int((boxes[ov, 2] + boxes[ov, 5]).max()) if ov.any() else 0


# ---------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------
@dataclass
class PhysicsResult:
    """Outcome of :meth:`PhysicsChecker.check`. Displacements in cells, tilts in degrees.

    ``step_*`` lists have one entry per placement simulated (the run stops at the first
    unstable one). ``max_*`` cover all items over the whole run.
    """

    first_unstable: int | None
    moved_item: int | None
    max_displacement: float
    max_tilt_deg: float
    moved_items: tuple[int, ...] = ()
    step_displacement: list[float] = field(default_factory=list)
    step_tilt_deg: list[float] = field(default_factory=list)
    step_steps: list[int] = field(default_factory=list)
    step_seconds: list[float] = field(default_factory=list)

    @property
    def stable(self) -> bool:
        return self.first_unstable is None

    @property
    def seconds(self) -> float:
        return float(sum(self.step_seconds))


@dataclass(frozen=True)
class CandidateLabel:
    """One candidate on a base scene: ``stable`` iff no item (base or candidate) moved beyond
    tolerance. Base items are measured from their pre-settled poses, the candidate from its
    intended pose. ``moved_item`` is the worst offender and ``moved_items`` all items beyond
    tolerance (index ``n_base`` = the candidate)."""

    stable: bool
    moved_item: int | None
    max_displacement: float
    max_tilt_deg: float
    steps: int
    seconds: float
    moved_items: tuple[int, ...] = ()


# ---------------------------------------------------------------------------------------
# the checker
# ---------------------------------------------------------------------------------------
def _import_pybullet():
    """Import pybullet, swallowing the 'pybullet build time' line it prints on stderr."""
    import sys

    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):
        import pybullet
        return pybullet
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            try:
                import pybullet
            finally:
                os.dup2(saved, 2)
    finally:
        os.close(saved)
    return pybullet


# A cell's real poses are checked to 5 mm: the give of cartons pushed together (3 mm) and the
# rounding of reported poses fit inside it
REAL_TOL_M = 0.005


def _real_boxes(placements) -> np.ndarray:
    """(N, 6) float ``[x, y, z, a, b, c]`` from placement dicts with float ``pos``/``size``."""
    rows = []
    for i, p in enumerate(placements):
        if not isinstance(p, dict) or "pos" not in p or "size" not in p:
            raise PlacementError(f"placement {i}: expected an object with 'pos' and 'size'")
        try:
            v = [float(t) for t in list(p["pos"]) + list(p["size"])]
        except (TypeError, ValueError):
            raise PlacementError(f"placement {i}: pos and size must be numbers") from None
        if len(v) != 6 or not all(math.isfinite(t) for t in v):
            raise PlacementError(f"placement {i}: pos and size must be three finite numbers")
        if min(v[3:]) <= 0:
            raise PlacementError(f"placement {i}: non-positive size {v[3:]}")
        rows.append(v)
    return np.array(rows, dtype=np.float64).reshape(-1, 6)


def validate_real_poses(bin_size, placements, tol: float) -> None:
    """:func:`validate_placements` for real (float) poses, each test within ``tol``: inside the
    bin, no overlap deeper than ``tol`` with an earlier box, resting on the floor or on an
    earlier box whose top is within ``tol`` of its bottom."""
    L, W, H = (float(v) for v in bin_size)
    bx = _real_boxes(placements)
    lo, hi = bx[:, :3], bx[:, :3] + bx[:, 3:]
    lim = np.array([L, W, H])
    for i in range(len(bx)):
        if (lo[i] < -tol).any() or (hi[i] > lim + tol).any():
            raise PlacementError(f"placement {i}: box at {lo[i].tolist()} size "
                                 f"{bx[i, 3:].tolist()} leaves the bin {[L, W, H]}")
        if lo[i, 2] <= tol:
            continue
        ov = np.minimum(hi[:i], hi[i]) - np.maximum(lo[:i], lo[i])
        if len(ov) and ((ov > tol).all(axis=1)).any():
            j = int(np.flatnonzero((ov > tol).all(axis=1))[0])
            raise PlacementError(f"placement {i}: overlaps placement {j}")
        sup = (np.abs(hi[:i, 2] - lo[i, 2]) <= tol) & (ov[:, 0] > 0) & (ov[:, 1] > 0)
        if not sup.any():
            raise PlacementError(f"placement {i}: floats at z={lo[i, 2]:g} with nothing "
                                 "directly beneath it")


def check_real_poses(boxes_cm) -> "PhysicsResult":
    """Bullet on a cell's real poses (``[x, y, z, a, b, c]`` rows in cm), placed one by one
    on a 1 mm grid with the physical tolerances of the 10 cm-cell defaults: 2.5 cm position
    tolerance, 5 mm rounded edges, 0.1 mm vertical gap, 5 mm/s rest speed. The cell
    (``bpp3d cell``) and ``bpp3d physics-check`` of its files give the same verdicts."""
    boxes = np.rint(np.asarray(boxes_cm, dtype=np.float64).reshape(-1, 6) * 10).astype(np.int64)
    if len(boxes) == 0:
        return PhysicsResult(None, None, 0.0, 0.0)
    with PhysicsChecker(cell_size=0.001, pos_tol=25.0, edge_margin=5.0, margin=0.1,
                        rest_lin=5.0) as chk:
        return chk.check(boxes)


def check_record(rec: dict, walls: bool = False) -> "PhysicsResult":
    """Replay one record of a placements file: grid placements with a checker for the bin,
    a cell's real poses (``cell_m`` set) with :func:`check_real_poses`."""
    if "cell_m" in rec:
        if walls:
            raise PlacementError("--walls is for grid files; a cell's file holds real poses")
        cm = _real_boxes(rec["placements"]) * (float(rec["cell_m"]) * 100.0)
        return check_real_poses(cm)
    with PhysicsChecker.for_bin(rec["bin"][0], walls=walls) as ck:
        return ck.check(rec["placements"], bin_size=rec["bin"])


#: Default tolerance of the load check: a box counts "over by more than the tolerance" when
#: Bullet's top load exceeds ``(1 + LOAD_TOL) · max_load``. Where a box above stands on
#: several supports its split among them is statically indeterminate and Bullet's solver
#: picks one of many (the tree's split differs from it by a median 16–21%,
#: docs/results/physics.md), so the strict count also counts that noise.
LOAD_TOL = 0.05


@dataclass
class LoadCheck:
    """Outcome of :func:`check_loads`: loads and limits in the bin's mass unit, per box."""

    loads: np.ndarray        # (N,) Bullet's load on each box's top
    max_loads: np.ndarray    # (N,) each box's limit (inf: none)
    tol: float
    stands: bool = True      # the whole packing, built at once and pre-settled, kept every
                             # box within tolerance (Scene.base_label; not the box-by-box
                             # replay of PhysicsChecker.check)

    @property
    def limited(self) -> int:
        """Boxes with a finite limit."""
        return int(np.isfinite(self.max_loads).sum())

    @property
    def over_boxes(self) -> tuple[int, ...]:
        """Boxes whose load exceeds their limit at all (a 1e-6 unit slack for float noise)."""
        return tuple(int(i) for i in np.flatnonzero(self.loads > self.max_loads + 1e-6))

    @property
    def over_tol_boxes(self) -> tuple[int, ...]:
        """Boxes whose load exceeds ``(1 + tol)`` times their limit."""
        return tuple(int(i) for i in np.flatnonzero(
            self.loads > self.max_loads * (1 + self.tol) + 1e-6))

    @property
    def worst_ratio(self) -> float:
        """The largest load / limit over the limited boxes (0 without any)."""
        f = np.isfinite(self.max_loads)
        if not f.any():
            return 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(self.max_loads[f] > 0, self.loads[f] / self.max_loads[f],
                         np.where(self.loads[f] > 1e-6, np.inf, 0.0))
        return float(r.max())


def _max_loads(placements) -> np.ndarray:
    """Each placement's ``max_load`` (inf where it has none); bad values raise."""
    out = []
    for i, p in enumerate(placements):
        v = p.get("max_load") if isinstance(p, dict) else getattr(p, "max_load", None)
        if v is None:
            out.append(math.inf)
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0:
            raise PlacementError(f"placement {i}: 'max_load' must be a number ≥ 0, got {v!r}")
        out.append(float(v))
    return np.array(out, dtype=np.float64)


def check_loads(checker: "PhysicsChecker", placements, bin_size=None, tol: float = LOAD_TOL,
                steps: int = 240) -> LoadCheck:
    """Bullet's load on each box's top (:meth:`Scene.top_loads`: the whole packing built,
    pre-settled, contact normal forces averaged over ``steps`` steps) against its
    ``max_load``."""
    if not tol >= 0:
        raise ValueError(f"load tolerance must be ≥ 0, got {tol}")
    lim = _max_loads(placements.placements() if isinstance(placements, Bin) else placements)
    sc = checker.scene(placements, bin_size)
    loads = sc.top_loads(steps) if len(lim) else np.zeros(0)
    return LoadCheck(loads, lim, float(tol), bool(sc.base_label.stable))


def check_record_loads(rec: dict, walls: bool = False, tol: float = LOAD_TOL) -> LoadCheck:
    """:func:`check_loads` on one record of a grid placements file."""
    if "cell_m" in rec:
        raise PlacementError("the load check is for grid files; a cell's file holds real poses")
    with PhysicsChecker.for_bin(rec["bin"][0], walls=walls) as ck:
        return check_loads(ck, rec["placements"], rec["bin"], tol)


class PhysicsChecker:
    """PyBullet stability checker on its own DIRECT client (close it, or use ``with``).

    Units: ``cell_size`` metres per grid cell; ``density`` kg/m³ (an item of mass ``m`` in the
    bin's units — volume in cells by default — weighs ``density·cell³·m`` kg); ``pos_tol`` in
    cells; velocities for the rest test in cells/s and rad/s. Boxes are shrunk by ``margin``
    cells per side so that touching boxes do not start interpenetrating, and horizontally by
    ``edge_margin`` (default 0.05 cell): real cartons have rounded edges, so a box whose
    centroid is exactly over a support edge — an unstable equilibrium an ideal simulation may
    keep indefinitely — tips, as it does at the first nudge in a real cell. Heights are not
    shrunk (that would open gaps and let stacks drop).

    Each settle runs at most ``settle_steps`` (default 1920 = 2 s at 960 Hz: boxes balanced on
    a support edge need 1-2 s to tip in Bullet) and stops early once an item exceeds a
    tolerance, or once every item is at rest (``rest_lin``/``rest_ang``) at ``rest_checks``
    consecutive samples after ``min_steps``; poses are sampled every ``check_every`` steps and
    the tolerances apply to the maximum over the samples. Stopping at rest also keeps
    Bullet's slow creep of stacks on narrow supports (~0.01 cell/s) from piling up.

    Time step 1/960 s, a quarter of pybullet's default: at 240 Hz loaded stacks on narrow
    supports sag and lean by solver error (15 of 2000 audit labels change going to 960 Hz).
    200 solver iterations (pybullet's default is 50): with 50, boxes whose loaded centroid
    is within a few hundredths of a cell of a support edge sometimes topple from solver
    error alone. Going from 50 to 200 iterations changes 6 of the 14,000 audit labels, and
    going on to 400 changes 1 (``scripts/stability_analysis.py convergence``, and
    docs/results/physics.md). Tolerances: ``pos_tol=0.25`` cell and
    ``tilt_tol_deg=1``. Items physics keeps where they were put tilt 0.2° (99th percentile
    of 2000 audit candidates); a box that
    tilts more has tipped and come to rest leaning on a neighbour — not the pose the robot
    placed, and not a support the height map (or the paper's model) knows of.
    """

    def __init__(self, cell_size: float = 0.1, density: float = 200.0, friction: float = 0.5,
                 time_step: float = 1 / 960, settle_steps: int = 1920, pos_tol: float = 0.25,
                 tilt_tol_deg: float = 1.0, walls: bool = False, solver_iterations: int = 200,
                 maximal_coordinates: bool = False, margin: float = 1e-3,
                 edge_margin: float = 0.05, check_every: int = 32, min_steps: int = 128,
                 rest_lin: float = 0.05,
                 rest_ang: float = 0.02, rest_checks: int = 2, presettle_steps: int | None = None,
                 early_exit: bool = True, use_mass: bool = True, gravity: float = 9.81):
        if cell_size <= 0 or density <= 0 or time_step <= 0 or settle_steps < 1:
            raise ValueError("cell_size, density, time_step must be > 0 and settle_steps >= 1")
        self.cell_size, self.density, self.friction = float(cell_size), float(density), \
            float(friction)
        self.time_step, self.settle_steps = float(time_step), int(settle_steps)
        self.pos_tol, self.tilt_tol_deg = float(pos_tol), float(tilt_tol_deg)
        self.walls, self.solver_iterations = bool(walls), int(solver_iterations)
        self.maximal_coordinates, self.margin = bool(maximal_coordinates), float(margin)
        if not edge_margin >= 0:
            raise ValueError("edge_margin must be ≥ 0 cells")
        self.edge_margin = max(float(edge_margin), self.margin)
        self.check_every, self.min_steps = max(1, int(check_every)), int(min_steps)
        self.rest_lin, self.rest_ang = float(rest_lin), float(rest_ang)
        self.rest_checks = max(1, int(rest_checks))
        self.presettle_steps = self.settle_steps if presettle_steps is None \
            else int(presettle_steps)
        self.use_mass, self.gravity = bool(use_mass), float(gravity)
        self.early_exit = bool(early_exit)
        self._p = None
        self._cid = -1
        self._bodies: list[int] = []
        self._shapes: dict[tuple, int] = {}
        self._scene: Scene | None = None

    @classmethod
    def for_bin(cls, side_cells: int, side_m: float = 1.0, **kw) -> "PhysicsChecker":
        """A checker for a bin ``side_cells`` wide spanning ``side_m`` metres (the paper's
        pallet: 1 m): the tolerances and the edge margin keep their physical size (2.5 cm,
        5 mm — the defaults' values at 10 cells per metre) at any resolution."""
        cell = side_m / side_cells
        kw.setdefault("pos_tol", 0.025 / cell)
        kw.setdefault("edge_margin", min(0.49, 0.005 / cell))
        return cls(cell_size=cell, **kw)

    # -- client ---------------------------------------------------------------------------
    def _client(self):
        if self._p is None:
            self._p = _import_pybullet()
        if self._cid < 0:
            self._cid = self._p.connect(self._p.DIRECT)
            if self._cid < 0:
                raise RuntimeError("pybullet: could not open a DIRECT client")
        return self._p, self._cid

    def close(self) -> None:
        """Disconnect the client (idempotent)."""
        if self._cid >= 0 and self._p is not None:
            try:
                self._p.disconnect(physicsClientId=self._cid)
            except Exception:  # already gone
                pass
        self._cid = -1
        self._scene = None

    def __enter__(self) -> "PhysicsChecker":
        self._client()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # -- scene building -----------------------------------------------------------------
    def _reset(self, bin_size=None) -> None:
        p, cid = self._client()
        self._scene = None
        p.resetSimulation(physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=self.time_step,
                                    numSolverIterations=self.solver_iterations,
                                    deterministicOverlappingPairs=1, physicsClientId=cid)
        p.setGravity(0, 0, -self.gravity, physicsClientId=cid)
        self._bodies = []
        self._shapes = {}
        floor = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid),
                                  physicsClientId=cid)
        p.changeDynamics(floor, -1, lateralFriction=self.friction, physicsClientId=cid)
        if self.walls:
            if bin_size is None:
                raise ValueError("walls=True needs the bin size (pass bin_size= or a Bin)")
            c = self.cell_size
            L, W, H = (float(v) for v in bin_size)
            t = 1.0  # wall thickness, cells
            for cx, cy, hx, hy in ((-t / 2, W / 2, t / 2, W / 2 + t),
                                   (L + t / 2, W / 2, t / 2, W / 2 + t),
                                   (L / 2, -t / 2, L / 2 + t, t / 2),
                                   (L / 2, W + t / 2, L / 2 + t, t / 2)):
                s = p.createCollisionShape(p.GEOM_BOX, halfExtents=[hx * c, hy * c, H / 2 * c],
                                           physicsClientId=cid)
                w = p.createMultiBody(0, s, basePosition=[cx * c, cy * c, H / 2 * c],
                                      physicsClientId=cid)
                p.changeDynamics(w, -1, lateralFriction=self.friction, physicsClientId=cid)

    def _mass_kg(self, box, mass) -> float:
        m = float(mass) if (self.use_mass and mass is not None and np.isfinite(mass)) \
            else float(box[3] * box[4] * box[5])
        if m <= 0:
            raise ValueError(f"item mass must be positive, got {mass}")
        return self.density * self.cell_size ** 3 * m

    def _shape(self, a, b, c) -> int:
        key = (int(a), int(b), int(c))
        s = self._shapes.get(key)
        if s is None:
            p, cid = self._client()
            e, h, k = self.margin, self.edge_margin, self.cell_size
            h = min(h, 0.49 * min(a, b))  # a box keeps a core however fine the grid
            s = p.createCollisionShape(p.GEOM_BOX, halfExtents=[(a / 2 - h) * k, (b / 2 - h) * k,
                                                                (c / 2 - e) * k],
                                       physicsClientId=cid)
            self._shapes[key] = s
        return s

    def _add(self, box, mass) -> int:
        p, cid = self._client()
        x, y, z, a, b, c = (float(v) for v in box)
        k = self.cell_size
        bid = p.createMultiBody(self._mass_kg(box, mass), self._shape(a, b, c),
                                basePosition=[(x + a / 2) * k, (y + b / 2) * k, (z + c / 2) * k],
                                useMaximalCoordinates=self.maximal_coordinates,
                                physicsClientId=cid)
        p.changeDynamics(bid, -1, lateralFriction=self.friction,
                         activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
                         physicsClientId=cid)
        return bid

    def _poses(self, bodies) -> tuple[np.ndarray, np.ndarray]:
        """Positions (cells) and body z-axes (unit vectors) of ``bodies``."""
        p, cid = self._client()
        pos = np.empty((len(bodies), 3))
        zax = np.empty((len(bodies), 3))
        for i, b in enumerate(bodies):
            q_pos, (qx, qy, qz, qw) = p.getBasePositionAndOrientation(b, physicsClientId=cid)
            pos[i] = q_pos
            zax[i] = (2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy))
        return pos / self.cell_size, zax

    def _at_rest(self, bodies) -> bool:
        p, cid = self._client()
        vl, va = self.rest_lin * self.cell_size, self.rest_ang
        for b in bodies:
            v, w = p.getBaseVelocity(b, physicsClientId=cid)
            if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > vl * vl or \
                    w[0] * w[0] + w[1] * w[1] + w[2] * w[2] > va * va:
                return False
        return True

    def _settle(self, bodies, ref_pos, ref_z, steps=None, early=None, stop_on_violation=True):
        """Step until rest / violation / ``steps``.

        Returns per-body (max displacement, max tilt) over the sampled times, and steps run.
        """
        p, cid = self._client()
        steps = self.settle_steps if steps is None else int(steps)
        early = self.early_exit if early is None else early
        done, calm = 0, 0
        dmax = np.zeros(len(bodies))
        tmax = np.zeros(len(bodies))
        while True:
            n = min(self.check_every, steps - done)
            for _ in range(n):
                p.stepSimulation(physicsClientId=cid)
            done += n
            pos, zax = self._poses(bodies)
            np.maximum(dmax, np.linalg.norm(pos - ref_pos, axis=1), out=dmax)
            cos = np.clip(np.einsum("ij,ij->i", zax, ref_z), -1.0, 1.0)
            np.maximum(tmax, np.degrees(np.arccos(cos)), out=tmax)
            if done >= steps or not early:
                if done >= steps:
                    return dmax, tmax, done
                continue
            if stop_on_violation and ((dmax > self.pos_tol).any()
                                      or (tmax > self.tilt_tol_deg).any()):
                return dmax, tmax, done
            calm = calm + 1 if self._at_rest(bodies) else 0
            if done >= self.min_steps and calm >= self.rest_checks:
                return dmax, tmax, done

    def _violators(self, disp, tilt) -> tuple[int | None, tuple[int, ...]]:
        """(worst item, all items) beyond tolerance."""
        bad = (disp > self.pos_tol) | (tilt > self.tilt_tol_deg)
        if not bad.any():
            return None, ()
        score = np.where(bad, np.maximum(disp / self.pos_tol, tilt / self.tilt_tol_deg), -1)
        return int(np.argmax(score)), tuple(int(i) for i in np.flatnonzero(bad))

    # -- public API ---------------------------------------------------------------------
    def check(self, placements, bin_size=None) -> PhysicsResult:
        """Add the items one by one in order, settling after each; stop at the first unstable.

        ``placements``: a :class:`Bin`, a list of placement dicts / ``Placement`` objects, or an
        (N, 6) array of ``[x, y, z, a, b, c]``. Displacements are measured from each item's
        intended (placed) pose. ``bin_size`` is needed only with ``walls``.
        """
        boxes, masses = _as_boxes(placements)
        if bin_size is None and isinstance(placements, Bin):
            bin_size = placements.size
        self._reset(bin_size)
        n = len(boxes)
        ref_pos = np.empty((n, 3))
        ref_pos[:, :2] = boxes[:, :2] + boxes[:, 3:5] / 2
        ref_pos[:, 2] = boxes[:, 2] + boxes[:, 5] / 2
        ref_z = np.tile([0.0, 0.0, 1.0], (n, 1))
        res = PhysicsResult(None, None, 0.0, 0.0)
        for i in range(n):
            t0 = time.perf_counter()
            self._bodies.append(self._add(boxes[i], masses[i]))
            disp, tilt, steps = self._settle(self._bodies, ref_pos[:i + 1], ref_z[:i + 1])
            res.step_seconds.append(time.perf_counter() - t0)
            res.step_steps.append(int(steps))
            res.step_displacement.append(float(disp.max()))
            res.step_tilt_deg.append(float(tilt.max()))
            res.max_displacement = max(res.max_displacement, float(disp.max()))
            res.max_tilt_deg = max(res.max_tilt_deg, float(tilt.max()))
            j, moved = self._violators(disp, tilt)
            if j is not None:
                res.first_unstable, res.moved_item, res.moved_items = i, j, moved
                break
        return res

    def scene(self, base, bin_size=None) -> "Scene":
        """Build ``base`` once (items added in order, then pre-settled together) for labelling
        many candidates with :meth:`Scene.label`. Replaces any earlier scene of this checker."""
        return Scene(self, base, bin_size)

    def check_state(self, bin_or_placements, extra_item=None, bin_size=None):
        """Label one candidate on an (assumed stable) state; see :meth:`Scene.label`.

        ``extra_item``: ``(item, o, x, y)`` (z from the state), a placement dict, a
        ``Placement`` or ``[x, y, z, a, b, c]``. Without it, returns the base's own
        :class:`CandidateLabel` (did the pre-settle keep every item within tolerance?).
        """
        sc = self.scene(bin_or_placements, bin_size)
        if extra_item is None:
            return sc.base_label
        return sc.label(extra_item)


class Scene:
    """A base state built once on a checker's client; each :meth:`label` adds one candidate,
    settles, removes it and restores the snapshot, so labels do not depend on their order.

    The base items are dynamic (a candidate's weight can tip them). They are added, then
    settled together for up to ``presettle_steps``; ``base_label`` says whether that kept
    them within tolerance of their intended poses (if not, labels on this base are suspect).
    """

    def __init__(self, checker: PhysicsChecker, base, bin_size=None):
        self.checker = ck = checker
        boxes, masses = _as_boxes(base)
        if bin_size is None and isinstance(base, Bin):
            bin_size = base.size
        self.boxes, self.masses = boxes, masses
        self.bin = base if isinstance(base, Bin) else None
        self.bin_size = None if bin_size is None else tuple(int(v) for v in bin_size)
        self.n_base = n = len(boxes)
        t0 = time.perf_counter()
        ck._reset(self.bin_size)
        p, cid = ck._client()
        for i in range(n):
            ck._bodies.append(ck._add(boxes[i], masses[i]))
        self.bodies = list(ck._bodies)
        if n:
            ref = np.empty((n, 3))
            ref[:, :2] = boxes[:, :2] + boxes[:, 3:5] / 2
            ref[:, 2] = boxes[:, 2] + boxes[:, 5] / 2
            disp, tilt, steps = ck._settle(self.bodies, ref, np.tile([0.0, 0, 1], (n, 1)),
                                           steps=ck.presettle_steps, stop_on_violation=False)
            j, moved = ck._violators(disp, tilt)
            self.base_label = CandidateLabel(j is None, j, float(disp.max()), float(tilt.max()),
                                             int(steps), time.perf_counter() - t0, moved)
        else:
            self.base_label = CandidateLabel(True, None, 0.0, 0.0, 0, 0.0)
        self.ref_pos, self.ref_z = ck._poses(self.bodies)
        self._state = p.saveState(physicsClientId=cid)
        ck._scene = self

    def top_loads(self, steps: int = 240) -> np.ndarray:
        """Each base item's load from Bullet: the normal forces of its contacts with the items
        resting on it (contact normal within 60° of vertical), summed, averaged over ``steps``
        steps from the pre-settled state, divided by ``g`` and by the kilograms per mass unit
        — in the bin's mass unit, as ``StackingTree.load`` (section 3.2). The state is
        restored afterwards."""
        ck = self.checker
        if ck._scene is not self:
            raise RuntimeError("this scene was replaced by a newer one on the same checker")
        p, cid = ck._client()
        index = {b: i for i, b in enumerate(self.bodies)}
        acc = np.zeros(self.n_base)
        try:
            for _ in range(int(steps)):
                p.stepSimulation(physicsClientId=cid)
                for i, b in enumerate(self.bodies):
                    for c in p.getContactPoints(bodyA=b, physicsClientId=cid):
                        # c[2]: the other body; c[7]: the normal on it, pointing at ours;
                        # c[9]: the normal force. Downward: the other body rests on ours
                        if c[2] in index and c[7][2] < -0.5:
                            acc[i] += c[9]
        finally:
            p.restoreState(self._state, physicsClientId=cid)
        unit = ck.density * ck.cell_size ** 3 * ck.gravity
        return acc / max(1, int(steps)) / unit

    def candidate_box(self, cand) -> tuple[np.ndarray, float]:
        """``[x, y, z, a, b, c]`` and mass (NaN: by volume) of a candidate in any accepted form."""
        if isinstance(cand, dict) or (hasattr(cand, "pos") and hasattr(cand, "size")):
            b, m = _as_boxes([cand])
            return b[0], m[0]
        cand = list(cand)
        if len(cand) == 4 and np.ndim(cand[0]) == 1:  # (item, o, x, y)
            item, o, x, y = cand
            a, b, c = oriented(item, int(o))
            x, y = int(x), int(y)
            z = self.bin.z_at(x, y, a, b) if self.bin is not None else _z_on(self.boxes, x, y, a, b)
            return np.array([x, y, z, a, b, c], dtype=np.int64), np.nan
        return np.asarray(cand[:6], dtype=np.int64), np.nan

    def _check_candidate(self, box) -> None:
        lo, sz = box[:3], box[3:]
        if (sz <= 0).any() or (lo < 0).any() or (
                self.bin_size is not None and (lo + sz > np.asarray(self.bin_size)).any()):
            raise ValueError(f"candidate {box.tolist()} is empty or leaves the bin "
                             f"{self.bin_size}")
        if self.n_base:
            b = self.boxes
            ov = (np.minimum(b[:, :3] + b[:, 3:], lo + sz) > np.maximum(b[:, :3], lo)).all(axis=1)
            if ov.any():
                raise ValueError(f"candidate {box.tolist()} overlaps base item "
                                 f"{int(np.flatnonzero(ov)[0])}")

    def label(self, cand, mass: float | None = None) -> CandidateLabel:
        """Stable iff, after adding ``cand`` and settling, nothing moved beyond tolerance.

        ``cand``: ``(item, o, x, y)`` (z from the base), a placement dict, a ``Placement`` or
        ``[x, y, z, a, b, c]``; ``mass`` overrides its mass (bin units).
        """
        ck = self.checker
        if ck._scene is not self:
            raise RuntimeError("this scene was replaced by a newer one on the same checker")
        p, cid = ck._client()
        t0 = time.perf_counter()
        box, m = self.candidate_box(cand)
        self._check_candidate(box)
        if mass is not None:
            m = mass
        bid = ck._add(box, m)
        bodies = self.bodies + [bid]
        ref_pos = np.vstack([self.ref_pos, [box[0] + box[3] / 2, box[1] + box[4] / 2,
                                            box[2] + box[5] / 2]])
        ref_z = np.vstack([self.ref_z, [0.0, 0.0, 1.0]])
        try:
            disp, tilt, steps = ck._settle(bodies, ref_pos, ref_z)
        finally:
            p.removeBody(bid, physicsClientId=cid)
            p.restoreState(self._state, physicsClientId=cid)
        j, moved = ck._violators(disp, tilt)
        return CandidateLabel(j is None, j, float(disp.max()), float(tilt.max()), int(steps),
                              time.perf_counter() - t0, moved)

    def label_many(self, cands: Iterable) -> list[CandidateLabel]:
        return [self.label(c) for c in cands]


# ---------------------------------------------------------------------------------------
# the mask rule
# ---------------------------------------------------------------------------------------
class PhysicsRule(Rule):
    """Mask by simulation: every containment-feasible LP is labelled by a
    :class:`PhysicsChecker` scene of the current bin. Slow by nature (small audits only)."""

    name = "physics"

    def __init__(self, **checker_options):
        self.options = checker_options
        self._checker: PhysicsChecker | None = None

    @property
    def checker(self) -> PhysicsChecker:
        if self._checker is None:
            self._checker = PhysicsChecker(**self.options)
        return self._checker

    def mask(self, bin, item, out=None, z_out=None, mass=None):
        out = none_rule().mask(bin, item, out, z_out)
        idx = np.argwhere(out)
        if len(idx) == 0:
            return out
        sc = self.checker.scene(bin)
        for o, x, y in idx:
            out[o, x, y] = sc.label((np.asarray(item), int(o), int(x), int(y)), mass=mass).stable
        return out

    def feasible(self, bin, item, o, x, y, mass=None):
        if not bin.fits(item, o, x, y):
            return False
        return self.checker.scene(bin).label((np.asarray(item), int(o), int(x), int(y)),
                                             mass=mass).stable

    def close(self) -> None:
        if self._checker is not None:
            self._checker.close()

    def __repr__(self) -> str:
        return f"PhysicsRule({', '.join(f'{k}={v!r}' for k, v in self.options.items())})"


register_rule("physics", PhysicsRule)  # imported by bpp3d.stability, so always registered
