"""BPP-k lookahead (section 3.4) as a decision and as a policy: :func:`search`, one search over
the virtual orders of the visible items (serial, or root-parallel), and
:class:`LookaheadPolicy`, a base policy that decides by it.

The method is described in :mod:`bpp3d.search.planner` (the planner, brute force, MCTS; all
re-exported here) and :mod:`bpp3d.search.parallel` (root parallelization).
"""

from __future__ import annotations

import numpy as np

from bpp3d.agents.heuristics import Policy
from bpp3d.core.bin import Bin
from bpp3d.env.types import visible
from bpp3d.search.parallel import root_parallel
from bpp3d.search.planner import (MCTS, SAMPLINGS, TIE_BREAK, VIRTUAL_RULES, Node, Planner,
                                  SearchConfig, brute_force, deadline, order_value,
                                  partial_value, sampling_weights)
from bpp3d.stability.rules import Rule

__all__ = ["MCTS", "SAMPLINGS", "TIE_BREAK", "VIRTUAL_RULES", "LookaheadPolicy", "Node",
           "Planner", "SearchConfig", "brute_force", "deadline", "order_value",
           "partial_value", "sampling_weights", "search"]


def search(planner: Planner, b: Bin, items: np.ndarray, cfg: SearchConfig, seed: int = 0):
    """The current item's placement after searching virtual orders of ``items`` (k×3, the
    current item first). Returns (action, info) — action None when no order is legal."""
    items = np.asarray(items, dtype=np.int64)
    if len(items) == 1 or cfg.method == "brute":
        v, act, order, n_orders, n_legal = brute_force(planner, b, items, cfg.buildable,
                                                       cfg.partial)
        return act, {"value": v, "order": order, "orders": n_orders, "legal": n_legal}
    if cfg.workers > 1:
        return root_parallel(planner, b, items, cfg, seed)
    t = MCTS(planner, b, items, cfg, seed)
    t.run(cfg.simulations, deadline(cfg))
    v, act, order = t.best
    return act, {"value": v, "order": order, "orders": t.simulations, "legal": t.legal}


# ---------------------------------------------------------------------------------------------
# as a policy
# ---------------------------------------------------------------------------------------------

class LookaheadPolicy(Policy):
    """A base policy made BPP-k by searching virtual orders of the visible items. Needs the
    environment's bin (``bind(env)``; ``evaluate`` does it); with one visible item it is the
    base policy itself."""

    def __init__(self, base, cfg: SearchConfig | None = None, rule: str | Rule = "stacking_tree"):
        self.base, self.cfg = base, cfg or SearchConfig()
        self.planner = Planner.from_config(base, rule, self.cfg)
        self.name = f"{getattr(base, 'name', 'policy')}+{self.cfg.method}"
        self.env = None
        self.seed, self.t = self.cfg.seed, 0
        self.fallbacks = 0
        self.simulations: list[int] = []  # per search: MCTS simulations (brute: orders)
        self.last_info: dict = {}

    def bind(self, env) -> None:
        self.env = env

    def reset(self, seed: int | None = None) -> None:
        self.base.reset(seed)
        self.seed, self.t = (self.cfg.seed if seed is None else int(seed)), 0

    def act(self, obs):
        items = np.asarray(visible(obs))
        items = items[items.any(axis=1)]
        self.t += 1
        if len(items) <= 1 or self.env is None:
            return self.base.act(obs)
        act, info = search(self.planner, self.env.state.bin.copy(), items, self.cfg,
                           seed=self.seed * 100_003 + self.t)
        self.last_info = info
        self.simulations.append(int(info["orders"]))
        if act is None or not obs["mask"][act]:  # no legal order: the plain policy decides
            self.fallbacks += 1
            return self.base.act(obs)
        return act
