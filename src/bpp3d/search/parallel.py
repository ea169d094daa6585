"""Root parallelization of the lookahead MCTS (section 3.4; Chaslot et al. 2008).

``workers`` local processes (or Ray actors, ``SearchConfig.ray``) each grow their own tree
from the same root with no communication; after every round the root children's statistics
(visits, value sums) are merged — each worker reports what it added since the last merge —
and every tree adopts the merged figures before the next round. The decision is the current
item's placement in the best legal order any worker found. Workers are started once and kept
for later decisions (``close_pools`` ends them).
"""

from __future__ import annotations

import math
import time

import numpy as np

from bpp3d.search.planner import MCTS, Planner, deadline

_POOLS: dict = {}


class _Worker:
    """One root-parallel worker: its own planner and tree (a local process or a Ray actor)."""

    def __init__(self, planner: Planner):
        import sys

        if "torch" in sys.modules:  # W workers on W cores: intra-op threads would oversubscribe
            sys.modules["torch"].set_num_threads(1)
        self.planner = planner  # a copy: pickled to the worker with its policy and rules
        self.tree, self.base = None, {}

    def root(self, b, items, cfg, seed) -> bool:
        self.tree, self.base = MCTS(self.planner, b, items, cfg, seed), {}
        return True

    def run(self, n, merged, lo, hi, seconds):
        """``n`` more simulations (none begun after ``seconds`` from now), starting from the
        merged root statistics; returns what this tree added since the last merge."""
        tree = self.tree
        until = time.monotonic() + seconds  # relative: a Ray actor's clock is its own
        if merged:
            tree.set_root_stats(merged, lo, hi)
            self.base = {j: merged[j] for j in merged if j in tree.root.children}
        tree.run(n, until)
        cur = tree.root_stats()
        delta = {j: tuple(c - o for c, o in zip(v, self.base.get(j, (0, 0.0, 0))))
                 for j, v in cur.items()}
        return delta, tree.best, tree.lo, tree.hi, tree.simulations, tree.legal


def _serve(conn, planner) -> None:
    w = _Worker(planner)
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "close":
                break
            conn.send(getattr(w, msg[0])(*msg[1:]))
    except (EOFError, KeyboardInterrupt):
        pass


class _Pool:
    """Worker processes on this machine; ``call`` sends, the returned function receives."""

    def __init__(self, workers: int, planner: Planner):
        from bpp3d import workers as W

        self.conns, self.procs = W.spawn(_serve, [(planner,)] * workers)

    def call(self, i: int, method: str, *args):
        self.conns[i].send((method, *args))
        return self.conns[i].recv

    def close(self) -> None:
        from bpp3d import workers as W

        W.stop(self.conns, self.procs, ("close",))


class _RayPool:
    """Worker actors on the Ray cluster this process is connected to (one CPU each)."""

    def __init__(self, workers: int, planner: Planner):
        import ray

        actor = ray.remote(num_cpus=1)(_Worker)
        ref = ray.put(planner)
        self.ray = ray
        self.actors = [actor.remote(ref) for _ in range(workers)]

    def call(self, i: int, method: str, *args):
        ref = getattr(self.actors[i], method).remote(*args)
        return lambda: self.ray.get(ref)

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)


def _pool(planner, workers: int, on_ray: bool = False):
    key = (id(planner.policy), repr(planner.rule_real), planner.mass_coef, planner.alpha,
           planner.virtual, workers, on_ray)
    pool = _POOLS.get(key)
    if pool is None:
        cls = _RayPool if on_ray else _Pool
        pool = _POOLS[key] = cls(workers, planner)
    return pool


def close_pools() -> None:
    for p in _POOLS.values():
        p.close()
    _POOLS.clear()


def root_parallel(planner, b, items, cfg, seed: int = 0):
    """Root-parallel MCTS: ``cfg.simulations`` in all, over ``cfg.workers`` processes and
    ``cfg.rounds`` merges. With ``cfg.time_budget`` round r ends (no simulation begins) at
    r/rounds of the budget, and a worker runs as many simulations as fit, up to its share of
    ``cfg.simulations``. Returns (action, info) like ``search``."""
    start = time.monotonic()
    end = deadline(cfg, start)
    pool = _pool(planner, cfg.workers, cfg.ray)
    for get in [pool.call(i, "root", b, np.asarray(items), cfg, seed * 1000 + i)
                for i in range(cfg.workers)]:
        get()
    share = max(1, math.ceil(cfg.simulations / cfg.workers))  # each worker's simulations
    per = max(1, math.ceil(cfg.simulations / (cfg.workers * cfg.rounds)))
    done = [0] * cfg.workers
    merged: dict = {}
    lo, hi = math.inf, -math.inf
    best = (-math.inf, None, None)
    for r in range(cfg.rounds):
        until = math.inf if math.isinf(end) else start + (end - start) * (r + 1) / cfg.rounds
        gets = []
        for i in range(cfg.workers):
            n = per if math.isinf(end) else share - done[i]
            gets.append(pool.call(i, "run", max(n, 0), dict(merged), lo, hi,
                                  until - time.monotonic()))
        sims = legal = 0
        for i, get in enumerate(gets):
            delta, wbest, wlo, whi, wsims, wlegal = get()
            done[i] = wsims
            for j, d in delta.items():
                m = merged.get(j, (0, 0.0, 0))
                merged[j] = (m[0] + d[0], m[1] + d[1], m[2] + d[2])
            lo, hi = min(lo, wlo), max(hi, whi)
            if wbest[0] > best[0]:
                best = wbest
            sims += wsims
            legal += wlegal
    v, act, order = best
    return act, {"value": v, "order": order, "orders": sims, "legal": legal,
                 "root": {int(j): m[0] for j, m in merged.items()}}
