"""Root parallelization of the lookahead MCTS (section 3.4; Chaslot et al. 2008).

``workers`` local processes each grow their own tree from the same root with no
communication; after every round the root children's statistics (visits, value sums) are
merged — each worker reports what it added since the last merge — and every tree adopts the
merged figures before the next round. The decision is the current item's placement in the
best legal order any worker found. Worker processes are spawned once and kept for later
decisions (``close_pools`` ends them).
"""

from __future__ import annotations

import math
import time

import numpy as np

_POOLS: dict = {}


def _serve(conn, policy, rule, mass_coef, alpha) -> None:
    import sys

    from bpp3d.search.lookahead import MCTS, Planner

    if "torch" in sys.modules:  # W workers on W cores: intra-op threads would oversubscribe
        sys.modules["torch"].set_num_threads(1)

    planner = Planner(policy, rule, mass_coef, alpha)
    tree, base = None, {}
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "root":
                _, b, items, cfg, seed = msg
                tree, base = MCTS(planner, b, items, cfg, seed), {}
                conn.send(True)
            elif msg[0] == "run":
                _, n, merged, lo, hi, until = msg
                if merged:
                    tree.set_root_stats(merged, lo, hi)
                    base = {j: merged[j] for j in merged if j in tree.root.children}
                tree.run(n, until)
                cur = tree.root_stats()
                delta = {j: tuple(c - o for c, o in zip(v, base.get(j, (0, 0.0, 0))))
                         for j, v in cur.items()}
                conn.send((delta, tree.best, tree.lo, tree.hi, tree.simulations, tree.legal))
            elif msg[0] == "close":
                break
    except (EOFError, KeyboardInterrupt):
        pass


class _Pool:
    def __init__(self, workers: int, policy, rule, mass_coef: float, alpha: float):
        from bpp3d import workers as W

        self.conns, self.procs = W.spawn(_serve, [(policy, rule, mass_coef, alpha)] * workers)

    def close(self) -> None:
        from bpp3d import workers as W

        W.stop(self.conns, self.procs, ("close",))


def _pool(planner, workers: int) -> _Pool:
    key = (id(planner.policy), repr(planner.rule_real), planner.mass_coef, planner.alpha, workers)
    pool = _POOLS.get(key)
    if pool is None:
        pool = _POOLS[key] = _Pool(workers, planner.policy, planner.rule_real,
                                   planner.mass_coef, planner.alpha)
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
    from bpp3d.search.lookahead import deadline

    start = time.monotonic()
    end = deadline(cfg, start)
    pool = _pool(planner, cfg.workers)
    for i, c in enumerate(pool.conns):
        c.send(("root", b, np.asarray(items), cfg, seed * 1000 + i))
    for c in pool.conns:
        c.recv()
    share = max(1, math.ceil(cfg.simulations / cfg.workers))  # each worker's simulations
    per = max(1, math.ceil(cfg.simulations / (cfg.workers * cfg.rounds)))
    done = [0] * cfg.workers
    merged: dict = {}
    lo, hi = math.inf, -math.inf
    best = (-math.inf, None, None)
    sims = legal = 0
    for r in range(cfg.rounds):
        until = math.inf if math.isinf(end) else start + (end - start) * (r + 1) / cfg.rounds
        for i, c in enumerate(pool.conns):
            n = per if math.isinf(end) else share - done[i]
            c.send(("run", max(n, 0), dict(merged), lo, hi, until))
        sims = legal = 0
        for i, c in enumerate(pool.conns):
            delta, wbest, wlo, whi, wsims, wlegal = c.recv()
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
