"""A simulated palletizing cell around the planning service (sections 4.1, 5.4, 5.7).

- **Detection terminal** (:class:`DepthCamera`): renders a top-down depth image of a box lying
  on the conveyor at a random offset and yaw, with Gaussian depth noise and dropped pixels, and
  measures the box from the image alone — segment the pixels above the belt, take the top
  plane's depth for the height, the minimum-area rectangle of the top plane for length and
  width. The true size never reaches the planner.
- **Robot terminal** (:class:`Robot`): executes each plan with placement drift (with
  probability ``p`` the box lands up to ``±d`` cm off target in x and y), drops it onto the
  real pallet (:class:`World`, in cm), reports the reached pose, and checks its straight
  approach from the entrance line for collisions with packed boxes.
- :func:`run_cell` packs sequences through a server and reports utilization, items,
  physics-checked stability (Bullet, on the real poses), collision rate, decision latency and
  the detection's size error.

Units are centimetres. On the real pallet (:class:`World`) a box that grazes a neighbour is
pushed clear of it, and overlaps up to 3 mm are left (cartons give; the physics model's 5 mm
rounded edges absorb them). The server's grid ignores spills up to its ``tol_cm`` (1 cm), which
the nudge (up to 1.5 cm) covers with the detection's size error on top.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field

import numpy as np


# ------------------------------------------------------------------------------ detection
@dataclass
class DepthCamera:
    """A depth camera ``distance_cm`` above the belt looking down, ``pixel_cm`` per pixel over
    a ``field_cm`` square; noise ``noise_cm`` (std) per pixel, ``dropout`` of pixels lost."""

    distance_cm: float = 150.0
    field_cm: float = 80.0
    pixel_cm: float = 0.25
    noise_cm: float = 0.2
    dropout: float = 0.01
    max_yaw_deg: float = 15.0

    def render(self, size_cm, rng: np.random.Generator) -> np.ndarray:
        """Depth image (cm from the camera; NaN where a pixel was lost) of a box of true size
        ``(l, w, h)`` lying on the belt, its ``l`` side roughly along the belt."""
        l, w, h = (float(v) for v in size_cm)
        n = int(round(self.field_cm / self.pixel_cm))
        c = (np.arange(n) + 0.5) * self.pixel_cm - self.field_cm / 2
        X, Y = np.meshgrid(c, c, indexing="ij")
        yaw = math.radians(rng.uniform(-self.max_yaw_deg, self.max_yaw_deg))
        reach = 0.5 * (abs(l * math.cos(yaw)) + abs(w * math.sin(yaw)))
        slack = max(0.0, self.field_cm / 2 - reach - 1.0)
        cx, cy = rng.uniform(-slack, slack, 2) * 0.5
        u = (X - cx) * math.cos(yaw) + (Y - cy) * math.sin(yaw)
        v = -(X - cx) * math.sin(yaw) + (Y - cy) * math.cos(yaw)
        inside = (np.abs(u) <= l / 2) & (np.abs(v) <= w / 2)
        depth = np.where(inside, self.distance_cm - h, self.distance_cm)
        depth = depth + rng.normal(0.0, self.noise_cm, depth.shape)
        depth[rng.random(depth.shape) < self.dropout] = np.nan
        return depth

    def measure(self, depth: np.ndarray) -> tuple[float, float, float]:
        """(l, w, h) in cm from a depth image: ``l`` the side nearer the belt's direction."""
        valid = np.isfinite(depth)
        above = valid & (depth < self.distance_cm - 1.0)  # the belt, less 1 cm (5 σ)
        if above.sum() < 16:
            raise ValueError("no box in the depth image")
        top = float(np.median(depth[above]))
        plane = valid & (np.abs(depth - top) < max(1.0, 5 * self.noise_cm))
        h = self.distance_cm - float(np.median(depth[plane]))
        ij = np.argwhere(plane).astype(np.float64) * self.pixel_cm
        pts = ij - ij.mean(axis=0)
        # minimum-area rectangle over yaw ∈ [-45°, 45°): extents of the projected pixel centres
        ang = np.radians(np.arange(-45.0, 45.0, 0.25))
        cs, sn = np.cos(ang), np.sin(ang)
        pu = np.outer(cs, pts[:, 0]) + np.outer(sn, pts[:, 1])
        pv = -np.outer(sn, pts[:, 0]) + np.outer(cs, pts[:, 1])
        eu = pu.max(axis=1) - pu.min(axis=1) + self.pixel_cm
        ev = pv.max(axis=1) - pv.min(axis=1) + self.pixel_cm
        k = int(np.argmin(eu * ev))
        return float(eu[k]), float(ev[k]), float(h)


# ------------------------------------------------------------------------------ the pallet
@dataclass
class World:
    """The real pallet: boxes ``[x, y, z, a, b, c]`` in cm, as they came to rest.

    A box lowered onto the pallet that grazes a neighbour — by up to ``nudge_cm`` — is pushed
    clear of it, as the carton's side slides down the neighbour's; a deeper overlap is
    landed on. Overlaps up to ``give_cm`` are left as they are (cartons give a little, and the
    physics model's 5 mm rounded edges absorb them)."""

    bin_cm: tuple[float, float, float]
    give_cm: float = 0.3
    nudge_cm: float = 1.5
    boxes: list = field(default_factory=list)

    def drop(self, x: float, y: float, a: float, b: float) -> float:
        """Resting height of a footprint lowered from above (overlaps ≤ give ignored)."""
        z = 0.0
        g = self.give_cm
        for bx in self.boxes:
            if _ov(x, a, bx[0], bx[3]) > g and _ov(y, b, bx[1], bx[4]) > g:
                z = max(z, bx[2] + bx[5])
        return z

    def settle(self, x: float, y: float, a: float, b: float, c: float):
        """Where a box lowered at (x, y) comes to rest: (x, y, z) after the nudges."""
        L, W, _ = self.bin_cm
        for _ in range(4):
            solid, grazing = 0.0, []
            for bx in self.boxes:
                ox, oy = _ov(x, a, bx[0], bx[3]), _ov(y, b, bx[1], bx[4])
                if ox <= self.give_cm or oy <= self.give_cm:
                    continue
                if min(ox, oy) > self.nudge_cm:
                    solid = max(solid, bx[2] + bx[5])
                else:
                    grazing.append((bx, ox, oy))
            hit = [g for g in grazing if g[0][2] + g[0][5] > solid + 1e-9]
            if not hit:
                break
            bx, ox, oy = hit[0]  # push out along the shallower overlap, away from it
            if ox <= oy:
                x += -ox if x + a / 2 < bx[0] + bx[3] / 2 else ox
            else:
                y += -oy if y + b / 2 < bx[1] + bx[4] / 2 else oy
            x, y = min(max(x, 0.0), L - a), min(max(y, 0.0), W - b)
        x, y = round(x, 2), round(y, 2)
        return x, y, self.drop(x, y, a, b)

    def collides(self, x, y, z, a, b, c, entrance: str = "+x") -> bool:
        """Does the straight horizontal approach from the entrance side to the pose, at the
        pose's height, cross a packed box?"""
        L, W, _ = self.bin_cm
        t = self.give_cm
        for bx in self.boxes:
            if bx[2] + bx[5] <= z + t or bx[2] >= z + c - t:
                continue  # below the box's bottom, or above its top
            if entrance in ("+x", "-x"):
                if _ov(y, b, bx[1], bx[4]) <= t:
                    continue
                lo, hi = (x, L) if entrance == "+x" else (0.0, x + a)
                if _ov(lo, hi - lo, bx[0], bx[3]) > t:
                    return True
            else:
                if _ov(x, a, bx[0], bx[3]) <= t:
                    continue
                lo, hi = (y, W) if entrance == "+y" else (0.0, y + b)
                if _ov(lo, hi - lo, bx[1], bx[4]) > t:
                    return True
        return False

    def slide(self, x, y, z, a, b, c, x_min: float = 0.0, y_min: float = 0.0):
        """Push a box resting at (x, y, z) towards −x until it touches a box beside it (one
        whose height range overlaps its own by more than the give), the pallet's edge or
        ``x_min``, then likewise towards −y; it then rests on what is beneath its new
        footprint. The robot passes its target as ``x_min, y_min``: it pushes back the drift
        away from the target, never past it (the plan may leave a gap there on purpose)."""
        g = self.give_cm
        side = [bx for bx in self.boxes
                if bx[2] + bx[5] > z + g and bx[2] < z + c - g]  # boxes at its height
        stop = max(0.0, x_min)
        for bx in side:
            if _ov(y, b, bx[1], bx[4]) > g and bx[0] + bx[3] <= x + g:
                stop = max(stop, bx[0] + bx[3])
        x = min(x, stop)
        stop = max(0.0, y_min)
        for bx in side:
            if _ov(x, a, bx[0], bx[3]) > g and bx[1] + bx[4] <= y + g:
                stop = max(stop, bx[1] + bx[4])
        y = min(y, stop)
        x, y = round(x, 2), round(y, 2)
        return x, y, self.drop(x, y, a, b)

    def add(self, x, y, z, a, b, c) -> None:
        self.boxes.append([x, y, z, a, b, c])

    @property
    def utilization(self) -> float:
        L, W, H = self.bin_cm
        return sum(bx[3] * bx[4] * bx[5] for bx in self.boxes) / (L * W * H)


def _ov(a0, la, b0, lb) -> float:
    return min(a0 + la, b0 + lb) - max(a0, b0)


@dataclass
class Robot:
    """Places boxes with drift: with probability ``drift_prob`` a box lands up to
    ``±drift_cm`` off target in x and y (uniform; the pallet's edge stops it). ``slide``: a
    compliant arm that, once the box is down, pushes it back towards its target, −x then −y,
    stopping at a neighbour, the pallet's edge or the target (:meth:`World.slide`)."""

    drift_cm: float = 0.0
    drift_prob: float = 0.0
    entrance: str = "+x"
    slide: bool = False

    def execute(self, world: World, plan: dict, true_item, rng: np.random.Generator):
        """Place the true box at ``plan`` (``pos_cm``, ``orientation``), with drift.
        Returns (pose, size, collided)."""
        o = int(plan["orientation"])
        l, w, h = (float(v) for v in true_item)
        a, b = (l, w) if o == 0 else (w, l)
        x0, y0 = float(plan["pos_cm"][0]), float(plan["pos_cm"][1])
        L, W, H = world.bin_cm
        x, y = x0, y0
        if self.drift_cm > 0 and rng.random() < self.drift_prob:
            x = round(min(max(x0 + rng.uniform(-self.drift_cm, self.drift_cm), 0.0), L - a), 1)
            y = round(min(max(y0 + rng.uniform(-self.drift_cm, self.drift_cm), 0.0), W - b), 1)
            # (the pallet's edge stops a box drifting off it)
        x, y, z = world.settle(x, y, a, b, h)
        if z + h > H + world.give_cm:  # drifted onto a stack too tall: the arm tries again,
            x, y, z = world.settle(x0, y0, a, b, h)  # on target (the twin keeps room there)
        if self.slide:
            x, y, z = world.slide(x, y, z, a, b, h, x0, y0)
        hit = world.collides(x, y, z, a, b, h, self.entrance)
        world.add(x, y, z, a, b, h)
        return (x, y, z), (a, b, h), hit


# ------------------------------------------------------------------------------ the cell
@dataclass
class CellConfig:
    dataset: str = "rs"
    episodes: int = 20
    bin_cm: float = 100.0
    cell_cm: float | None = None      # None: the server policy's grid, else bin_cm / 10
    lookahead: int = 1
    drift_cm: float = 0.0
    drift_prob: float = 0.0
    nonunit: bool = False
    seed: int = 0
    entrance: str = "+x"
    physics: bool = True
    corrections: int = 3              # re-placements a box may get on the service's word
    slide: bool = False               # the compliant arm's slide to contact (Robot.slide)


def sequences_cm(cfg: CellConfig) -> list[np.ndarray]:
    """The boxes' true sizes in cm: the dataset generated on a 1 cm grid of the pallet."""
    from bpp3d.core import datasets

    side = int(round(cfg.bin_cm))
    ss = datasets.generate(cfg.dataset, cfg.episodes, (side,) * 3, cfg.seed,
                           nonunit=cfg.nonunit)
    src = ss.true_sizes if ss.true_sizes is not None else ss.sequences
    return [np.asarray(s, dtype=np.float64) for s in src]


def place_box(client, world: World, robot: Robot, pid: str, i: int, item_cm, true_item,
              plan: dict, rng, max_tries: int) -> dict:
    """Box ``i`` onto the pallet: the robot places it at ``plan``, reports the pose it
    reached, and re-places it at each ``correction`` the service answers, up to
    ``max_tries`` times. Returns what happened: the final pose's drift from its target,
    the service's verdict, the corrections carried out, collisions, and ``refused`` (the
    service's message) when the last report was refused."""
    from bpp3d.service.client import ServiceError

    target, replace, tries, hits = plan, False, 0, 0
    while True:
        pos, size, hit = robot.execute(world, target, true_item, rng)
        hits += int(hit)
        req = {"pallet": pid, "item_cm": item_cm, "pos_cm": list(pos),
               "orientation": target["orientation"], "seq": i}
        try:
            r = client.call("place", **req, **({"replace": True} if replace else {}))
            corr, refused = r.get("correction"), None
        except ServiceError as err:
            corr, refused, r = err.reply.get("correction"), f"{err}", {}
        if corr is None or tries >= max_tries:
            break
        world.boxes.pop()  # the arm lifts it off and places it again
        tries += 1
        target = corr
        replace = replace or refused is None  # a refused box never entered the twin
    drift = [round(pos[0] - float(target["pos_cm"][0]), 2),
             round(pos[1] - float(target["pos_cm"][1]), 2)]
    return {"drift_cm": drift, "stable": r.get("stable"), "corrections": tries,
            "collisions": hits, "refused": refused, "orientation": int(target["orientation"])}


def finished_pallet(world: World, log: list[dict], physics: bool = True) -> dict:
    """One finished pallet's report: utilization, items, collisions, corrections and, with
    ``physics``, Bullet's verdict on the real poses (``stable``) and, for a pallet that does
    not stand, ``first_moved``: the first box that moved, the placement after which it did,
    its drift from its target and the service's verdict on it when it was reported."""
    ep = {"utilization": world.utilization, "items": len(world.boxes),
          "collisions": sum(g["collisions"] for g in log),
          "corrections": sum(g["corrections"] for g in log), "stable": None}
    if physics:
        from bpp3d.stability.physics import check_real_poses

        res = check_real_poses(world.boxes)  # Bullet on the real poses
        ep["stable"] = res.first_unstable is None
        if res.moved_item is not None:
            j = res.moved_item
            ep["first_moved"] = {"box": j, "after_placement": res.first_unstable,
                                 "drift_cm": log[j]["drift_cm"],
                                 "service_stable": log[j]["stable"],
                                 "corrections": log[j]["corrections"]}
    return ep


def pallet_record(world: World, log: list[dict], items) -> dict:
    """A finished pallet as a placements record (real poses in cm, ``cell_m`` 0.01; the
    schema of ``evaluate --save-placements``): ``items[k]`` is box k's true size."""
    return {"bin": list(world.bin_cm), "cell_m": 0.01, "utilization": world.utilization,
            "placements": [{"item": [float(v) for v in items[k]],
                            "orientation": g["orientation"], "pos": bx[:3], "size": bx[3:]}
                           for k, (g, bx) in enumerate(zip(log, world.boxes))]}


def _terminals(client, cfg: CellConfig, camera: DepthCamera | None):
    """The cell's camera and robot, the service's ``hello``, the planning cell (cm) and the
    cell's random generator."""
    hello = client.call("hello")
    cell = cfg.cell_cm
    if cell is None:
        grid = hello.get("grid")
        cell = cfg.bin_cm / (grid[0] if grid else 10)
    return (camera or DepthCamera(), Robot(cfg.drift_cm, cfg.drift_prob, cfg.entrance, cfg.slide),
            hello, cell, np.random.default_rng(cfg.seed))


def run_cell(client, cfg: CellConfig, progress=None, camera: DepthCamera | None = None,
             record: bool = False) -> dict:
    """Pack ``cfg.episodes`` sequences through the planning service behind ``client``.

    Each episode reports its utilization, items, collisions, corrections, Bullet's verdict
    on the real poses and, for a pallet that does not stand, ``first_moved``: the first box
    that moved, the placement after which it did, its drift from its target and the service's
    verdict on it when it was reported."""
    from bpp3d.service.client import ServiceError

    camera, robot, hello, cell, rng = _terminals(client, cfg, camera)
    episodes, rtts, server_ms, size_err, rejected = [], [], [], [], []
    placements_out = []
    for e, seq in enumerate(sequences_cm(cfg)):
        pid = f"cell-{cfg.seed}-{e}-{os.getpid()}-{time.monotonic_ns()}"  # unique per run
        client.call("open", pallet=pid, bin_cm=[cfg.bin_cm] * 3, cell_cm=cell)
        world = World((cfg.bin_cm,) * 3)
        measured: list = []
        log: list[dict] = []  # one entry per box on the pallet
        for i in range(len(seq)):
            while len(measured) < min(len(seq), i + cfg.lookahead):  # boxes entering view
                true = seq[len(measured)]
                m = camera.measure(camera.render(true, rng))
                measured.append([round(v, 2) for v in m])
                size_err.append(np.abs(np.array(m) - true))
            t0 = time.perf_counter()
            try:
                plan = client.call("plan", pallet=pid, items_cm=measured[i:i + cfg.lookahead])
            except ServiceError as err:
                if err.code == "no_fit":
                    break
                raise
            rtts.append((time.perf_counter() - t0) * 1e3)
            server_ms.append(plan["decision_ms"])
            got = place_box(client, world, robot, pid, i, measured[i], seq[i], plan, rng,
                            cfg.corrections)
            log.append(got)
            if got["refused"] is not None:  # the twin refuses the real pose: the cell stops
                rejected.append(f"pallet {e} box {i}: {got['refused']}")  # this pallet (an
                break                                                     # operator steps in)
        client.call("close", pallet=pid)
        ep = finished_pallet(world, log, cfg.physics)
        episodes.append(ep)
        if record:
            placements_out.append(pallet_record(world, log, seq))
        if progress:
            progress(ep)
    n_place = sum(ep["items"] for ep in episodes)
    err = np.array(size_err) if size_err else np.zeros((1, 3))
    out = {
        "config": {k: v for k, v in cfg.__dict__.items()} | {"cell_cm": cell},
        "server": {k: hello.get(k) for k in ("policy", "stability", "version", "support",
                                              "corrections", "plan_on", "drift_tolerance_cm")},
        "utilization_mean": float(np.mean([ep["utilization"] for ep in episodes])),
        "utilization_std": float(np.std([ep["utilization"] for ep in episodes])),
        "items_mean": float(np.mean([ep["items"] for ep in episodes])),
        "collision_rate": sum(ep["collisions"] for ep in episodes) / max(1, n_place),
        "corrections_per_pallet": float(np.mean([ep["corrections"] for ep in episodes])),
        "physics_stable_bins": (float(np.mean([ep["stable"] for ep in episodes]))
                                if cfg.physics else None),
        "latency_ms": {"median": float(np.median(rtts)) if rtts else None,
                       "p99": float(np.percentile(rtts, 99)) if rtts else None},
        "server_decision_ms_median": float(np.median(server_ms)) if server_ms else None,
        "size_error_cm": {"mean": float(err.mean()), "p99": float(np.percentile(err, 99)),
                          "max": float(err.max()),
                          "mean_lwh": [float(v) for v in err.mean(axis=0)]},
        "rejected_reports": len(rejected), "rejected": rejected[:10],
        "episodes": episodes,
    }
    if record:
        out["placements"] = placements_out
    return out


def run_cell_pallets(client, cfg: CellConfig, pallets: int, stream: int,
                     choice: str = "first_fit", progress=None,
                     camera: DepthCamera | None = None, record: bool = False) -> dict:
    """A cell that fills ``pallets`` pallets at once from one stream of ``stream`` boxes
    (the ``cfg.dataset`` sequences of seed ``cfg.seed`` one after another; ``cfg.episodes``
    is not used): each box is planned over every open
    pallet (``plan`` with ``pallets``, ``pallet_choice`` ``choice``) and placed on the one
    the service picks; the pallets are listed in opening order, so ``first_fit`` is the
    classic first fit. When none takes it, the service names the pallet to close; the cell
    closes it, opens a fresh one in its place and plans again (a box that fits no empty
    pallet either is skipped: ``unplaced``). A pallet whose real pose the twin refuses is
    closed there (an operator steps in). Every closed pallet is replayed in Bullet
    (:func:`finished_pallet`). Reports pallets used against the volume lower bound
    ``ceil(Σ placed volume / pallet volume)``."""
    from bpp3d.service.client import ServiceError

    camera, robot, hello, cell, rng = _terminals(client, cfg, camera)
    # a sequence fills a pallet: ≥ 8 boxes of sides ≤ half (as generator.draw_stream)
    src = CellConfig(**{**cfg.__dict__, "episodes": int(stream) // 8 + 1})
    boxes = [b for seq in sequences_cm(src) for b in seq][:int(stream)]
    tag = f"cell-{cfg.seed}-{os.getpid()}-{time.monotonic_ns()}"
    opened = 0
    slots: list[dict] = []

    def fresh() -> dict:
        nonlocal opened
        pid = f"{tag}-{opened}"
        opened += 1
        client.call("open", pallet=pid, bin_cm=[cfg.bin_cm] * 3, cell_cm=cell)
        return {"pid": pid, "opened": opened, "world": World((cfg.bin_cm,) * 3), "log": [],
                "items": []}

    closed, records, rtts, unplaced, rejected = [], [], [], 0, []

    def close(slot: dict) -> None:
        client.call("close", pallet=slot["pid"])
        if slot["world"].boxes:
            ep = finished_pallet(slot["world"], slot["log"], cfg.physics)
            closed.append(ep)
            if record:
                records.append(pallet_record(slot["world"], slot["log"], slot["items"]))
            if progress:
                progress(ep)

    slots = [fresh() for _ in range(pallets)]
    measured: list = []
    for i in range(len(boxes)):
        while len(measured) < min(len(boxes), i + cfg.lookahead):
            m = camera.measure(camera.render(boxes[len(measured)], rng))
            measured.append([round(v, 2) for v in m])
        plan = None
        for attempt in range(2):
            t0 = time.perf_counter()
            try:
                order = sorted(slots, key=lambda q: q["opened"])  # first opened first
                plan = client.call("plan", pallets=[q["pid"] for q in order],
                                   items_cm=measured[i:i + cfg.lookahead], pallet_choice=choice)
                rtts.append((time.perf_counter() - t0) * 1e3)
                break
            except ServiceError as err:
                if err.code != "no_fit" or "close" not in err.reply:
                    raise
                if attempt:  # not even on a fresh pallet
                    break
                k = next(j for j, q in enumerate(slots) if q["pid"] == err.reply["close"])
                close(slots[k])
                slots[k] = fresh()
        if plan is None:
            unplaced += 1  # fits no empty pallet
            continue
        slot = next(q for q in slots if q["pid"] == plan["pallet"])
        got = place_box(client, slot["world"], robot, slot["pid"], len(slot["log"]),
                        measured[i], boxes[i], plan, rng, cfg.corrections)
        slot["log"].append(got)
        slot["items"].append(boxes[i])
        if got["refused"] is not None:
            rejected.append(f"box {i} on {slot['pid']}: {got['refused']}")
            slot["world"].boxes.pop()  # never entered the twin: the operator takes it off
            slot["log"].pop()
            slot["items"].pop()
            k = slots.index(slot)
            close(slot)
            slots[k] = fresh()
    for q in slots:
        close(q)
    L = W = H = cfg.bin_cm
    placed = sum(ep["utilization"] for ep in closed) * L * W * H
    bound = max(1, math.ceil(placed / (L * W * H) - 1e-9))
    util = np.array([ep["utilization"] for ep in closed])
    out = {
        "config": {k: v for k, v in cfg.__dict__.items()} | {"cell_cm": cell,
                                                              "pallets": pallets,
                                                              "stream": stream,
                                                              "pallet_choice": choice},
        "server": {k: hello.get(k) for k in ("policy", "stability", "version", "support",
                                              "corrections", "plan_on", "drift_tolerance_cm")},
        "pallets_used": len(closed), "lower_bound": bound, "ratio": len(closed) / bound,
        "utilization_mean": float(util.mean()) if len(util) else 0.0,
        "utilization_se": float(util.std(ddof=1) / np.sqrt(len(util))) if len(util) > 1 else 0.0,
        "boxes_placed": int(sum(ep["items"] for ep in closed)), "unplaced": unplaced,
        "physics_stable_pallets": (float(np.mean([ep["stable"] for ep in closed]))
                                   if cfg.physics and closed else None),
        "corrections_per_pallet": float(np.mean([ep["corrections"] for ep in closed]))
        if closed else 0.0,
        "collision_rate": sum(ep["collisions"] for ep in closed) /
        max(1, sum(ep["items"] for ep in closed)),
        "latency_ms": {"median": float(np.median(rtts)) if rtts else None,
                       "p99": float(np.percentile(rtts, 99)) if rtts else None},
        "rejected_reports": len(rejected), "rejected": rejected[:10],
        "pallets": closed,
    }
    if record:
        out["placements"] = records
    return out
