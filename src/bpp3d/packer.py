"""The library API for integrators: one pallet, planned in-process by the planning service.

:class:`Packer` holds one :class:`~bpp3d.service.server.PlanningService` — the object
``bpp3d serve`` puts on a socket — and one pallet on it, and speaks the service's protocol
(docs/protocol.md) through :meth:`~bpp3d.service.server.PlanningService.handle`: the same
plans, digital twin, stability verdicts and corrections as a robot cell gets over TCP, as
typed results. An error reply raises :class:`PackerError` (its ``code`` is the protocol's).

    from bpp3d import Packer

    packer = Packer(bin_cm=(100, 100, 100), cell_cm=10, policy="pretrained:rs-10")
    plan = packer.plan([[40, 30, 20], [20, 20, 30]])   # where the first box goes
    result = packer.place([40, 30, 20], plan)          # the pose the robot reached
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

PALLET = "packer"  # the id of the Packer's pallet on its service


class PackerError(ValueError):
    """A request the planner refused: ``code`` is the protocol's error code (``no_fit``: the
    box has no stable place left, the pallet is done; ``overlap``, ``floating``,
    ``out_of_bin``: a reported pose the twin cannot take; ``bad_request``, ...).
    ``correction``: where to put the box instead, when the refusal carries one."""

    def __init__(self, code: str, message: str, correction: "Correction | None" = None):
        super().__init__(message)
        self.code = code
        self.correction = correction


@dataclass(frozen=True)
class RobotPose:
    """A box's centre and yaw in the robot's frame (the pallet's pose applied)."""

    center_cm: tuple[float, float, float]
    yaw_deg: float


@dataclass(frozen=True)
class Placement:
    """Where the planner puts a box: its front-left-bottom corner ``pos_cm`` on the pallet,
    ``orientation`` (0: ``l`` along x, 1: turned 90°), ``size_cm`` as placed, the grid LP
    ``cell`` and level ``z_cell``, the pose in the robot's frame, and what the plan reply
    reports besides: ``k`` boxes seen, ``decision_ms``, ``tree_checks`` (picks the stacking
    tree checked), ``vetoed`` (picks the fine twin refused), ``search`` (the lookahead's
    statistics). ``item_cm``: the box planned; ``seq``: the index it gets when placed."""

    pos_cm: tuple[float, float, float]
    orientation: int
    size_cm: tuple[float, float, float]
    cell: tuple[int, int]
    z_cell: int
    item_cm: tuple[float, float, float]
    seq: int
    robot: RobotPose
    k: int
    decision_ms: float
    tree_checks: int | None = None
    vetoed: int | None = None
    search: dict[str, Any] | None = None

    @classmethod
    def from_reply(cls, r: dict, item_cm, seq: int) -> "Placement":
        return cls(_f3(r["pos_cm"]), int(r["orientation"]), _f3(r["size_cm"]),
                   (int(r["cell"][0]), int(r["cell"][1])), int(r["z_cell"]), _f3(item_cm), seq,
                   RobotPose(_f3(r["robot"]["center_cm"]), float(r["robot"]["yaw_deg"])),
                   int(r["k"]), float(r["decision_ms"]), r.get("tree_checks"), r.get("vetoed"),
                   r.get("search"))


@dataclass(frozen=True)
class Correction:
    """Where to re-place box ``seq`` (``attempt`` 1, 2, ...: the n-th correction of a box
    reported unstable, re-placed with ``replace``; 0: the report was refused, the box never
    entered the twin and is placed anew). ``reason``: ``unstable`` or the refusal's code."""

    seq: int
    attempt: int
    pos_cm: tuple[float, float, float]
    orientation: int
    size_cm: tuple[float, float, float]
    reason: str

    @classmethod
    def from_reply(cls, c: dict | None) -> "Correction | None":
        if c is None:
            return None
        return cls(int(c["seq"]), int(c["try"]), _f3(c["pos_cm"]), int(c["orientation"]),
                   _f3(c["size_cm"]), str(c["reason"]))


@dataclass(frozen=True)
class PlaceResult:
    """The verdict on a reported pose: ``stable`` (the rule's verdict on the fine twin; None
    for a ``duplicate`` report, already applied), the pallet's ``items`` and ``utilization``
    after it, ``corrections`` issued for this box so far and the pending ``correction``."""

    seq: int
    stable: bool | None
    items: int
    utilization: float
    corrections: int
    correction: Correction | None
    duplicate: bool = False


@dataclass(frozen=True)
class PackedBox:
    """A box on the pallet as reported: measured size, orientation, placed size, corner."""

    item_cm: tuple[float, float, float]
    orientation: int
    size_cm: tuple[float, float, float]
    pos_cm: tuple[float, float, float]


@dataclass(frozen=True)
class PackerState:
    """The pallet: size, planning cell and grid, boxes in report order, packed volume
    fraction, and the correction pending for the last box (if any)."""

    bin_cm: tuple[float, float, float]
    cell_cm: float
    grid: tuple[int, int, int]
    boxes: tuple[PackedBox, ...]
    utilization: float
    pending: Correction | None

    @property
    def items(self) -> int:
        return len(self.boxes)


class Packer:
    """Plans one pallet with the planning service of ``bpp3d serve``, in-process.

    ``bin_cm``: the pallet (each side a whole number of ``cell_cm`` cells, 5 to 200 of them);
    ``policy``: a heuristic name, ``pretrained:NAME`` (a model plays its grid or integer
    multiples of it) or a ``.pt`` file; ``stability``: the rule; ``lookahead``: the boxes the
    planner sees (k > 1: it searches their orders, ``search`` ``mcts`` or ``brute`` with
    ``simulations``); ``corrections``: per box, for poses reported unstable; ``origin_cm``,
    ``yaw_deg``: the pallet's pose in the robot's frame; ``warm_up``: compile the kernels now,
    so that no plan pays for it; ``limits``: the pallet's ``max_kg``, ``max_height_cm`` and
    ``com_cm`` window ``[x0, x1, y0, y1]`` (docs/protocol.md, ``open``). Bad options raise
    :class:`PackerError` (``bad_request``); a missing optional dependency
    :class:`~bpp3d.extras.MissingExtra`."""

    def __init__(self, bin_cm=(100, 100, 100), cell_cm: float = 10,
                 policy: str = "pretrained:rs-10", stability: str = "stacking_tree",
                 lookahead: int = 1, *, search: str = "mcts",
                 simulations: int = 100, tol_cm: float = 1.0, corrections: int = 3,
                 plan_on: str = "auto", drift_tolerance_cm: float = 0.0,
                 origin_cm=(0.0, 0.0, 0.0), yaw_deg: float = 0.0, warm_up: bool = True,
                 limits: Mapping | None = None):
        from bpp3d.service.pallet import MAX_VISIBLE
        from bpp3d.service.server import PlanningService

        if isinstance(lookahead, bool) or not isinstance(lookahead, int) or \
                not 1 <= lookahead <= MAX_VISIBLE:
            raise PackerError("bad_request", f"lookahead must be an integer in [1, "
                              f"{MAX_VISIBLE}], got {lookahead!r}")
        self.lookahead = lookahead
        try:
            cfg = None
            if lookahead > 1:
                from bpp3d.search.lookahead import SearchConfig

                if search not in ("mcts", "brute"):
                    raise ValueError(f"unknown search {search!r}; choose mcts or brute")
                cfg = SearchConfig(method=search, simulations=simulations)
            self.service = PlanningService(policy, stability, search=cfg, tol_cm=tol_cm,
                                           max_corrections=corrections,
                                           drift_cm=drift_tolerance_cm, plan_on=plan_on)
        except ImportError:
            raise
        except (ValueError, TypeError) as e:
            raise PackerError("bad_request", _line(e)) from None
        self._open = {"bin_cm": _plain(bin_cm), "cell_cm": _plain(cell_cm),
                      "pose": {"origin_cm": _plain(origin_cm), "yaw_deg": _plain(yaw_deg)}}
        if limits is not None:
            self._open["limits"] = {k: _plain(v) for k, v in dict(limits).items()}
        self._call("open", **self._open)
        if warm_up:
            self.service.warm_up()

    # -- the protocol ------------------------------------------------------------------------
    def _call(self, op: str, **fields) -> dict:
        r = self.service.handle({"op": op, "pallet": PALLET, **fields})
        if not r["ok"]:
            raise PackerError(r["code"], _line(r["error"]), Correction.from_reply(
                r.get("correction")))
        return r

    def plan(self, boxes_cm, *, time_budget_ms: float | None = None,
             kg: float | None = None) -> Placement:
        """Where the first of the visible boxes goes: ``boxes_cm`` is one box ``[l, w, h]``
        or the boxes in arrival order (the planner sees the first ``lookahead`` of them);
        ``kg``: the first box's weight (None: its volume at the reference density, 200
        kg/m³). Changes nothing: the pallet changes with :meth:`place`.
        ``PackerError("no_fit")`` when the box has no stable place left (packed boxes'
        load limits included)."""
        boxes = _plain(boxes_cm)
        if isinstance(boxes, list) and boxes and not isinstance(boxes[0], list):
            boxes = [boxes]
        if isinstance(boxes, list):
            boxes = boxes[:self.lookahead]
        req = {} if time_budget_ms is None else {"time_budget_ms": _plain(time_budget_ms)}
        if kg is not None:
            req["items_kg"] = [_plain(kg)] + [None] * (len(boxes) - 1) \
                if isinstance(boxes, list) else [_plain(kg)]
        r = self._call("plan", items_cm=boxes, **req)
        return Placement.from_reply(r, boxes[0], len(self.service.pallets[PALLET].boxes))

    def place(self, box_cm, pose, *, replace: bool | None = None, kg: float | None = None,
              max_load_kg: float | None = None) -> PlaceResult:
        """Report box ``box_cm`` (its measured size) at ``pose``: a :class:`Placement`, a
        :class:`Correction`, ``{"pos_cm": [x, y, z], "orientation": o}`` or ``(pos_cm, o)``
        — the pose the robot reached. The reply's ``correction``, if any, is where to put it
        again; report that with ``replace=True`` (the default for a :class:`Correction` of
        an unstable box, ``attempt`` ≥ 1). ``kg``: its weight; ``max_load_kg``: the most it
        may carry on its top (a fragile carton; None: no limit). A refused pose raises
        :class:`PackerError` with the code and, where one is left, a ``correction``."""
        if isinstance(pose, (Placement, Correction)):
            pos, o = pose.pos_cm, pose.orientation
        elif isinstance(pose, Mapping):
            pos, o = pose.get("pos_cm"), pose.get("orientation")
        elif isinstance(pose, (list, tuple)) and len(pose) == 2:
            pos, o = pose
        else:
            raise PackerError("bad_request", "pose must be a Placement, a Correction, "
                              "{'pos_cm': [x, y, z], 'orientation': o} or (pos_cm, o), got "
                              f"{type(pose).__name__}")
        if replace is None:
            replace = isinstance(pose, Correction) and pose.attempt >= 1
        req = {"item_cm": _plain(box_cm), "pos_cm": _plain(pos), "orientation": _plain(o)}
        if kg is not None:
            req["kg"] = _plain(kg)
        if max_load_kg is not None:
            req["max_load_kg"] = _plain(max_load_kg)
        if replace:
            pending = self.service.pallets[PALLET].pending
            req.update(replace=True, seq=pending["seq"] if pending else
                       len(self.service.pallets[PALLET].boxes) - 1)
        r = self._call("place", **req)
        return PlaceResult(int(r["seq"]), r.get("stable"), int(r["items"]),
                           float(r["utilization"]), int(r.get("corrections", 0)),
                           Correction.from_reply(r.get("correction")),
                           bool(r.get("duplicate", False)))

    # -- the pallet --------------------------------------------------------------------------
    @property
    def state(self) -> PackerState:
        """The pallet as the twin holds it (the poses reported)."""
        s = self._call("status")
        boxes = tuple(PackedBox(_f3(b["item_cm"]), int(b["orientation"]), _f3(b["size_cm"]),
                                _f3(b["pos_cm"])) for b in s["boxes"])
        return PackerState(_f3(s["bin_cm"]), float(s["cell_cm"]),
                           tuple(int(v) for v in s["grid"]), boxes, float(s["utilization"]),
                           Correction.from_reply(self.service.pallets[PALLET].pending))

    @property
    def utilization(self) -> float:
        """Packed (reported) volume over the pallet's."""
        return float(self._call("status")["utilization"])

    def to_jsonl(self) -> str:
        """The pallet as one line of a placements file with real poses (``"cell_m": 0.01``:
        centimetres), the format ``bpp3d physics-check`` and ``bpp3d render`` read."""
        s = self.state
        rec = {"bin": list(s.bin_cm), "cell_m": 0.01, "utilization": s.utilization,
               "placements": [{"item": list(b.item_cm), "orientation": b.orientation,
                               "pos": list(b.pos_cm), "size": list(b.size_cm)}
                              for b in s.boxes]}
        return json.dumps(rec) + "\n"

    def reset(self) -> None:
        """An empty pallet of the same size, on the same (warm) service."""
        self._call("close")
        self._call("open", **self._open)

    def __repr__(self) -> str:
        p = self.service.pallets[PALLET]
        return (f"Packer(bin_cm={list(p.spec.bin_cm)}, cell_cm={p.spec.cell_cm}, "
                f"policy={self.service.policy_name!r}, boxes={len(p.boxes)})")


def _f3(v) -> tuple[float, float, float]:
    return tuple(float(x) for x in v)


def _line(e) -> str:
    s = str(e).strip()
    return s.splitlines()[0] if s else type(e).__name__


def _plain(v):
    """``v`` with numpy arrays and scalars turned into lists and Python numbers (the service
    takes JSON's types); anything else as it is, for the service to judge."""
    import numpy as np

    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v
