"""BPP-k lookahead (section 3.4): virtual placement orders of the k visible items, searched.

A *virtual order* is a permutation of the current item (arrival index 0) and the next k−1. The
base policy places the items in that order on a copy of the bin; the order's value is the
accumulated reward plus the critic's value of the end state; the decision is the current
item's placement in the best order. Items are still *placed* in arrival order: only item 0's
placement is decided, and a virtual plan must be buildable in arrival order, so an item may
never rest on (lie above) an item that arrives after it. Virtual items (every item but the
current one) enter the stacking tree with mass × ``mass_coef`` (default 1e-6), so they cannot
make the real item look stable or unstable. An order is legal only if every item gets a
feasible placement. When *no* order is legal (the last several decisions of an episode:
34 of 123 on four RS sequences at k = 10, measured), ``partial`` plans (the default) still
decide: an item with no placement is skipped, and the plan is worth the rewards of the
items that arrive before the first skipped one — those the real episode would place before
it ends (plus a small tie-break, ``partial_value``). A legal order always beats a partial
one (its critic value is clamped at 0, as returns are). With ``partial=False`` the plain
policy decides then, as before.

Search: ``brute`` enumerates every order (depth-first, prefixes shared, illegal prefixes
pruned); ``mcts`` runs UCT over partial orders whose expansion (and rollout) samples the next
item by its sorted arrival index ``x`` among the unselected ones with weights ``5^x``,
``random``, ``1/x``, ``normal`` (N(0,1) density, the default), ``(1/5)^x`` or ``fixed`` (the
earliest). Root parallelization: ``workers`` trees grown from the same root without
communication; after every round their root children's statistics are merged
(:mod:`bpp3d.search.parallel`).

This module is the planner and the two searches (``brute_force``, ``MCTS``);
:mod:`bpp3d.search.lookahead` makes them a decision (``search``) and a policy
(``LookaheadPolicy``), and is where all of it is imported from.

Batching (``batch`` > 1): a tree runs its simulations ``batch`` at a time. The descents are
made one after another, each raising the visit counts of its path at once (a virtual loss:
the next descent tends elsewhere); then the rollouts of all of them are built in lockstep,
depth by depth, the base policy deciding each depth's new placements in one forward pass,
and their end states are valued in one critic pass. A network decides 8 states in about
twice the time of one, so a decision costs less than half (docs/results/lookahead.md).
``batch=1`` is plain serial UCT.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from bpp3d.core.bin import Bin
from bpp3d.stability.rules import Rule, get_rule

SAMPLINGS = ("normal", "random", "1/x", "5^x", "(1/5)^x", "fixed")
VIRTUAL_RULES = ("same", "tree")


@dataclass
class SearchConfig:
    method: str = "mcts"          # mcts | brute
    simulations: int = 200        # MCTS simulations per decision (all workers together)
    workers: int = 1              # root-parallel trees (local processes; 1 = serial)
    ray: bool = False             # the workers are actors on the connected Ray cluster
    node_sampling: str = "normal"
    c_uct: float = 1.0
    mass_coef: float = 1e-6       # virtual items' mass coefficient (section 3.4)
    rounds: int = 4               # merges of the root statistics (root parallelization)
    batch: int = 8                # simulations in lockstep, policy calls batched (1: serial)
    buildable: bool = True        # a virtual plan must be buildable in arrival order
    partial: bool = True          # no legal order: score plans by the items placed before
                                  # the first that fails (False: the plain policy decides)
    time_budget: float = 0.0      # seconds of search per decision (0: none); ``simulations``
                                  # still caps it. A batch, once begun, is finished.
    virtual_rule: str = "same"    # the rule of the virtual items and the critic's masks:
                                  # "same" (the real rule's) | "tree" (the plain stacking tree)
    seed: int = 0

    def __post_init__(self):
        if self.method not in ("mcts", "brute"):
            raise ValueError(f"unknown search {self.method!r}; choose mcts or brute")
        if self.node_sampling not in SAMPLINGS:
            raise ValueError(f"unknown node sampling {self.node_sampling!r}; "
                             f"choose from {', '.join(SAMPLINGS)}")
        if self.simulations < 1 or self.workers < 1 or self.rounds < 1 or self.batch < 1:
            raise ValueError("simulations, workers, rounds and batch must be ≥ 1")
        if not 0 < self.mass_coef <= 1:
            raise ValueError("mass_coef must be in (0, 1]")
        if not (self.time_budget >= 0 and math.isfinite(self.time_budget)):
            raise ValueError("time_budget must be ≥ 0 seconds")
        if self.virtual_rule not in VIRTUAL_RULES:
            raise ValueError(f"unknown virtual rule {self.virtual_rule!r}; "
                             f"choose {' or '.join(VIRTUAL_RULES)}")


@functools.lru_cache(maxsize=None)
def sampling_weights(kind: str, n: int) -> np.ndarray:
    """Weights of sorted arrival indices x = 0..n−1 (the node-sampling table of section 5.5).
    Cached: the array is shared, read-only."""
    x = np.arange(n, dtype=float)
    if kind == "normal":
        w = np.exp(-0.5 * x * x)
    elif kind == "random":
        w = np.ones(n)
    elif kind == "1/x":
        w = 1.0 / (x + 1.0)
    elif kind == "5^x":
        w = 5.0 ** (x - x.max()) if n else x
    elif kind == "(1/5)^x":
        w = 0.2 ** x
    elif kind == "fixed":
        w = (x == 0).astype(float)
    else:
        raise ValueError(f"unknown node sampling {kind!r}")
    w = w / w.sum() if n else w
    w.flags.writeable = False
    return w


# ---------------------------------------------------------------------------------------------
# one virtual placement
# ---------------------------------------------------------------------------------------------
def _blocked_lps(blocked: np.ndarray, a: int, b: int) -> np.ndarray:
    """LPs (x, y) of an a×b footprint that overlap a blocked cell (2-D prefix sums)."""
    L, W = blocked.shape
    S = np.zeros((L + 1, W + 1), dtype=np.int32)
    S[1:, 1:] = blocked.cumsum(0).cumsum(1)
    out = np.ones((L, W), dtype=bool)
    if a <= L and b <= W:
        win = S[a:, b:] - S[:-a, b:] - S[a:, :-b] + S[:-a, :-b]
        out[: L - a + 1, : W - b + 1] = win > 0
    return out


class Planner:
    """Places items of a virtual order with a base policy and scores finished orders.

    ``policy.act(obs)`` picks a placement; ``policy.value(obs)`` (optional) is the critic.
    Without a critic an order's value is its accumulated reward alone.

    The current item is judged by the real rule. The virtual items (and the masks the critic
    sees at an end state) by the same stacking-tree rule with the virtual mass coefficient,
    or with ``virtual="tree"`` by the plain tree (``lp=0``: no equilibrium-LP rescue). The
    plain tree accepts a subset of what the rescue accepts, so a plan stays buildable under
    the real rule; the shipped models were trained under a plain tree, and it saves the
    virtual items' equilibrium LPs (their cost: docs/results/lookahead.md).
    """

    def __init__(self, policy, rule: str | Rule = "stacking_tree", mass_coef: float = 1e-6,
                 reward_alpha: float = 10.0, virtual: str = "same"):
        if virtual not in VIRTUAL_RULES:
            raise ValueError(f"unknown virtual rule {virtual!r}; choose "
                             f"{' or '.join(VIRTUAL_RULES)}")
        self.policy = policy
        base = get_rule(rule)
        self.rule_real = base
        self.virtual = virtual
        if hasattr(base, "mass_coef"):
            from bpp3d.stability.rules import StackingTreeRule

            lp = base.lp if virtual == "same" else 0
            self.rule_virtual = StackingTreeRule(mass_coef=mass_coef,
                                                 margin=base.margin if base.margin_set else None,
                                                 tilt_deg=base.tilt_deg, cop=base.cop,
                                                 lp=lp, mu=base.mu if lp == 2 else 0.0)
        else:
            self.rule_virtual = base
        self.mass_coef = float(mass_coef)
        self.alpha = float(reward_alpha)
        self.has_value = hasattr(policy, "value")
        self.calls = 0

    @classmethod
    def from_config(cls, policy, rule: str | Rule, cfg: SearchConfig) -> "Planner":
        """The planner a search under ``cfg`` uses: its virtual mass coefficient and rule."""
        return cls(policy, rule, cfg.mass_coef, virtual=cfg.virtual_rule)

    def _mask(self, b: Bin, items: np.ndarray, arrival: np.ndarray, order: tuple, j: int):
        """Feasible and order-legal LPs of item ``j`` on ``b`` (which holds the items of
        ``order``, placed in that order, last on top of the bin's stack)."""
        item = items[j]
        rule = self.rule_real if j == 0 else self.rule_virtual
        mask = rule.mask(b, item).astype(bool)
        later = [i for i in order if arrival[i] > arrival[j]]
        if later:  # never above an item that arrives after this one
            n0 = b.n - len(order)
            blocked = np.zeros((b.L, b.W), dtype=bool)
            for pos, i in enumerate(order):
                if arrival[i] > arrival[j]:
                    x, y, _, a, bb, _ = b.boxes[n0 + pos]
                    blocked[x:x + a, y:y + bb] = True
            l, w = int(item[0]), int(item[1])
            mask[0] &= ~_blocked_lps(blocked, l, w)
            mask[1] &= ~_blocked_lps(blocked, w, l)
        return mask

    def place_many(self, jobs: list) -> list:
        """``place`` for several (bin, items, arrival, order, j) at once: the base policy
        decides all of them in one batched call when it has ``act_batch``."""
        out: list = [None] * len(jobs)
        todo, obs = [], []
        for n, (b, items, arrival, order, j) in enumerate(jobs):
            mask = self._mask(b, items, arrival, order, j)
            if mask.any():
                todo.append(n)
                obs.append({"heightmap": b.heightmap,
                            "boxes": np.asarray(items[j], np.int32)[None],
                            "mask": mask.astype(np.uint8)})
        if not todo:
            return out
        act_batch = getattr(self.policy, "act_batch", None)
        acts = act_batch(obs) if act_batch is not None and len(obs) > 1 else \
            [self.policy.act(o) for o in obs]
        self.calls += len(obs)
        for n, ob, (o, x, y) in zip(todo, obs, acts):
            b, items, _, _, j = jobs[n]
            if not ob["mask"][o, x, y]:
                raise RuntimeError(f"base policy chose an infeasible virtual placement "
                                   f"{(o, x, y)}")
            item = items[j]
            vol = float(np.prod(item))
            b.place(item, o, x, y, mass=vol * (1.0 if j == 0 else self.mass_coef))
            out[n] = (self.alpha * vol / (b.L * b.W * b.H), (int(o), int(x), int(y)))
        return out

    def place(self, b: Bin, items: np.ndarray, arrival: np.ndarray, order: tuple, j: int):
        """Place item ``j`` (index into ``items``) on ``b`` in place, after the items of
        ``order`` (already on ``b``, in that order). Returns (reward, action) or None when it
        has no legal feasible placement."""
        return self.place_many([(b, items, arrival, order, j)])[0]

    def end_value(self, b: Bin, items: np.ndarray) -> float:
        """Critic value of the end state, averaged over the k items as stand-ins for the
        unseen next one (the visible items are draws from the same item distribution)."""
        return self.end_values([b], items)[0]

    def end_values(self, bins: list, items: np.ndarray) -> list[float]:
        """``end_value`` of several end states, in one batched critic call when the policy
        has ``values``."""
        if not self.has_value or not bins:
            return [0.0] * len(bins)
        masks = [np.stack([self.rule_virtual.mask(b, it) for it in items]) for b in bins]
        batch = getattr(self.policy, "values", None)
        if batch is not None and len(bins) > 1:
            return [float(v) for v in batch([b.heightmap for b in bins], items, masks)]
        return [float(self.policy.value(b.heightmap, items, m)) for b, m in zip(bins, masks)]


# ---------------------------------------------------------------------------------------------
# brute force
# ---------------------------------------------------------------------------------------------
TIE_BREAK = 1e-3


def partial_value(rew, fail: int) -> float:
    """A partial plan's value: the rewards of the items that arrive before the first skipped
    one (``fail``), which the real episode places before it ends; plus ``TIE_BREAK`` × the
    rewards of the later items the plan still fits, so that among plans that end at the same
    item the one with room to spare wins. The later items fill at most the bin, so the
    tie-break is at most α · 1e-3: less than the reward of any item larger than a thousandth
    of the bin, never worth one more item placed."""
    return float(sum(rew[:fail]) + TIE_BREAK * sum(rew[fail + 1:]))


def order_value(rew, fail: int, end_value: float, partial: bool) -> float:
    """A finished order's value from each item's reward (0 if not placed) and the first
    skipped item ``fail`` (len(rew): none): the rewards plus the critic's ``end_value`` when
    every item is placed (clamped at 0 with ``partial``, so a legal order beats every partial
    one), else ``partial_value``."""
    if fail == len(rew):
        return float(sum(rew)) + (max(end_value, 0.0) if partial else end_value)
    return partial_value(rew, fail)


def brute_force(planner: Planner, b: Bin, items: np.ndarray, buildable: bool = True,
                partial: bool = True):
    """Every virtual order, depth-first with shared prefixes. Returns
    (best value, action of item 0, best order, orders evaluated, legal orders).
    Without ``partial`` an illegal prefix is pruned; with it an item that has no placement is
    skipped and the order is scored as a partial plan (module docstring)."""
    k = len(items)
    arrival = np.arange(k) if buildable else np.zeros(k, dtype=int)
    best = [-math.inf, None, None]
    counts = [0, 0]

    def rec(order: tuple, placed: tuple, rew: tuple, fail: int, act0):
        if len(order) == k:
            counts[0] += 1
            counts[1] += fail == k
            v = order_value(rew, fail, planner.end_value(b, items) if fail == k else 0.0,
                            partial)
            if v > best[0] and act0 is not None:
                best[:] = [v, act0, order]
            return
        for j in range(k):
            if j in order:
                continue
            r = planner.place(b, items, arrival, placed, j)
            if r is None:
                if partial:
                    rec(order + (j,), placed, rew, min(fail, j), act0)
                else:
                    counts[0] += 1  # an illegal prefix: every completion of it is illegal
                continue
            rew2 = rew[:j] + (r[0],) + rew[j + 1:]
            rec(order + (j,), placed + (j,), rew2, fail, r[1] if j == 0 else act0)
            b.undo()

    rec((), (), (0.0,) * k, k, None)
    return best[0], best[1], best[2], counts[0], counts[1]


# ---------------------------------------------------------------------------------------------
# MCTS
# ---------------------------------------------------------------------------------------------
class Node:
    __slots__ = ("order", "children", "untried", "N", "W", "NL", "dead")

    def __init__(self, order, k):
        self.order = order
        self.children: dict[int, Node] = {}
        self.untried = [j for j in range(k) if j not in order]
        self.N = 0      # visits
        self.W = 0.0    # sum of legal values
        self.NL = 0     # legal visits
        self.dead = False


class _State(NamedTuple):
    """A memoized prefix of a virtual order."""
    bin: Bin
    act0: tuple | None    # item 0's placement, once placed
    placed: tuple         # the items on ``bin``, in placement order
    fail: int             # the first skipped item (arrival index); k: none
    rew: tuple            # each item's reward, 0 if not placed


class MCTS:
    """UCT over partial virtual orders (one tree; root parallelization merges several).

    The base policy is deterministic, so a prefix always leads to the same bin: every prefix
    reached (by the tree or by a rollout) is built once and memoized, as is every finished
    order's value. A memoized state is a ``_State``, or None for an illegal prefix (only
    without ``partial``: with it an item with no placement is skipped)."""

    def __init__(self, planner: Planner, b: Bin, items: np.ndarray, cfg: SearchConfig,
                 seed: int = 0):
        self.p, self.items, self.cfg = planner, np.asarray(items), cfg
        self.k = len(items)
        self.arrival = np.arange(self.k)
        # what the placements see: without the buildability rule no item counts as later
        self.arrival_rule = self.arrival if cfg.buildable else np.zeros(self.k, dtype=int)
        self.rng = np.random.default_rng(seed)
        self.root = Node((), self.k)
        self.memo: dict[tuple, _State | None] = {(): _State(b.copy(), None, (), self.k,
                                                            (0.0,) * self.k)}
        self.values: dict[tuple, float] = {}
        self.best = (-math.inf, None, None)
        self.lo, self.hi = math.inf, -math.inf
        self.legal = 0
        self.simulations = 0

    def _child(self, parent, j: int, b: Bin, r):
        """The state after ``parent`` and item ``j``, placed on ``b`` (r = (reward, action))
        or not placeable (r None)."""
        if r is None:
            if not self.cfg.partial:
                return None
            return parent._replace(fail=min(parent.fail, j))
        return _State(b, r[1] if j == 0 else parent.act0, parent.placed + (j,), parent.fail,
                      parent.rew[:j] + (r[0],) + parent.rew[j + 1:])

    def _state(self, order: tuple):
        """The memoized state after ``order`` (class docstring); None if illegal."""
        if order in self.memo:
            return self.memo[order]
        parent = self._state(order[:-1])
        res = None
        if parent is not None:
            b = parent.bin.copy()
            r = self.p.place(b, self.items, self.arrival_rule, parent.placed, order[-1])
            res = self._child(parent, order[-1], b, r)
        self.memo[order] = res
        return res

    def _value(self, st: _State, end_value: float) -> float:
        return order_value(st.rew, st.fail, end_value, self.cfg.partial)

    def _sample(self, candidates: list[int], unselected: list[int]) -> int:
        """An item of ``candidates`` by the node-sampling weights of its sorted arrival index
        among ``unselected``."""
        rank = {j: r for r, j in enumerate(sorted(unselected))}  # item j arrives j-th
        w = sampling_weights(self.cfg.node_sampling, len(unselected))
        cw = np.array([w[rank[j]] for j in candidates])
        total = cw.sum()
        if total <= 0:  # e.g. "fixed" once the earliest is taken: the earliest candidate
            return min(candidates, key=lambda j: rank[j])
        # rng.choice(len(candidates), p=cw / total) without its checks: the same draw
        cdf = (cw / total).cumsum()
        cdf /= cdf[-1]
        return candidates[int(cdf.searchsorted(self.rng.random(), side="right"))]

    def _descend(self):
        """UCT descent from the root to a leaf, expanding one untried child on the way.
        Returns (path, leaf, the expanded child or None). The child's state is not built
        yet (its ``dead`` flag is set once it is)."""
        node, path, fresh = self.root, [self.root], None
        while len(node.order) < self.k:
            if node.untried:
                unselected = [j for j in range(self.k) if j not in node.order]
                j = self._sample(node.untried, unselected)
                node.untried.remove(j)
                fresh = node.children[j] = Node(node.order + (j,), self.k)
                path.append(fresh)
                node = fresh
                break
            kids = [c for c in node.children.values() if not c.dead]
            if not kids:
                node.dead = True  # every continuation is illegal
                break
            node = max(kids, key=lambda c: self._uct(path[-1], c))
            path.append(node)
        return path, node, fresh

    def _completion(self, order: tuple, legal=None):
        """``order`` completed by node sampling; None as soon as a prefix fails ``legal``."""
        rest = [j for j in range(self.k) if j not in order]
        while rest:
            j = self._sample(rest, rest)
            order = order + (j,)
            rest.remove(j)
            if legal is not None and not legal(order):
                return None
        return order

    def _rollout(self, node: Node):
        """Complete the order by sampling; (value, act0, order) or None if illegal."""
        order = self._completion(node.order, lambda o: self._state(o) is not None)
        if order is None:
            return None
        st = self.memo[order]
        if order not in self.values:
            v = self.p.end_value(st.bin, self.items) if st.fail == self.k else 0.0
            self.values[order] = self._value(st, v)
        return self.values[order], st.act0, order

    def _uct(self, parent: Node, child: Node) -> float:
        if child.NL == 0:
            q = 0.0
        else:
            q = child.W / child.NL
            q = (q - self.lo) / (self.hi - self.lo) if self.hi > self.lo else 0.5
            q *= child.NL / child.N  # illegal completions count as the worst value
        return q + self.cfg.c_uct * math.sqrt(math.log(parent.N + 1) / (child.N + 1e-9))

    def _backup(self, path: list, res) -> None:
        """Add a simulation's result to its path (visit counts are raised by the caller)."""
        if res is None:
            return
        v, act0, order = res
        self.legal += self.memo[order].fail == self.k  # every item placed
        self.lo, self.hi = min(self.lo, v), max(self.hi, v)
        if v > self.best[0] and act0 is not None:
            self.best = (v, act0, order)
        for n in path:
            n.W += v
            n.NL += 1

    def simulate(self) -> None:
        self.simulations += 1
        path, node, fresh = self._descend()
        if fresh is not None:
            fresh.dead = self._state(fresh.order) is None
        res = None if node.dead else self._rollout(node)
        for n in path:
            n.N += 1
        self._backup(path, res)

    def run(self, n: int, deadline: float = math.inf) -> None:
        """Up to ``n`` simulations, none begun after ``deadline`` (``time.monotonic()``) but
        the tree's first, so that a search always decides."""
        if self.cfg.batch > 1:
            return self._run_batched(n, deadline)
        for _ in range(n):
            if self.root.dead or (self.simulations and time.monotonic() >= deadline):
                break
            self.simulate()

    # -- batched simulations ----------------------------------------------------------------
    def _build(self, orders: list) -> None:
        """Memoize every prefix of ``orders``, depth by depth, each depth's new placements
        decided in one batched policy call."""
        for d in range(1, self.k + 1):
            keys, jobs = [], []
            for o in orders:
                if len(o) < d or o[:d] in self.memo:
                    continue
                pre = o[:d]
                parent = self.memo[pre[:-1]]  # built at depth d − 1, or illegal (None)
                if parent is None:
                    self.memo[pre] = None
                    continue
                self.memo[pre] = ()  # claimed: a prefix shared by two orders is built once
                keys.append((pre, parent))
                jobs.append((parent.bin.copy(), self.items, self.arrival_rule, parent.placed,
                             pre[-1]))
            for (pre, parent), job, r in zip(keys, jobs, self.p.place_many(jobs)):
                self.memo[pre] = self._child(parent, pre[-1], job[0], r)

    def _run_batched(self, n: int, deadline: float = math.inf) -> None:
        """``n`` simulations, ``cfg.batch`` at a time: descents in sequence, each raising its
        path's visit counts at once (a virtual loss, so the next descent tends elsewhere),
        then all their rollouts built in lockstep and their end states valued together.
        No batch is begun after ``deadline`` but the tree's first."""
        done = 0
        while done < n and not self.root.dead and (not self.simulations
                                                     or time.monotonic() < deadline):
            sel, fresh = [], []
            for _ in range(min(self.cfg.batch, n - done)):
                if self.root.dead:
                    break
                path, node, f = self._descend()
                done += 1
                self.simulations += 1
                for nd in path:
                    nd.N += 1
                if f is not None:
                    fresh.append(f)
                sel.append((path, None if node.dead else self._completion(node.order)))
            self._build([o for _, o in sel if o is not None])
            for f in fresh:
                f.dead = self.memo[f.order] is None
            ends = list(dict.fromkeys(o for _, o in sel if o is not None
                                      and self.memo.get(o) is not None
                                      and o not in self.values))
            full = [o for o in ends if self.memo[o].fail == self.k]  # only these need the critic
            crit = dict(zip(full, self.p.end_values([self.memo[o].bin for o in full],
                                                    self.items)))
            for o in ends:
                self.values[o] = self._value(self.memo[o], crit.get(o, 0.0))
            for path, o in sel:
                ok = o is not None and self.memo.get(o) is not None
                self._backup(path, (self.values[o], self.memo[o].act0, o) if ok else None)

    # -- root parallelization ---------------------------------------------------------------
    def root_stats(self) -> dict[int, tuple[int, float, int]]:
        return {j: (c.N, c.W, c.NL) for j, c in self.root.children.items() if not c.dead}

    def set_root_stats(self, merged: dict[int, tuple[int, float, int]], lo: float,
                       hi: float) -> None:
        """Adopt merged root-children statistics (children this tree has not expanded yet
        stay untried: their subtrees live in the other workers)."""
        for j, (N, W, NL) in merged.items():
            c = self.root.children.get(j)
            if c is not None and not c.dead:
                c.N, c.W, c.NL = N, W, NL
        self.root.N = sum(c.N for c in self.root.children.values())
        self.lo, self.hi = min(self.lo, lo), max(self.hi, hi)


def deadline(cfg: SearchConfig, start: float | None = None) -> float:
    """The ``time.monotonic()`` by which a search that began at ``start`` (now) stops
    beginning simulations: ``cfg.time_budget`` later, or never."""
    if cfg.time_budget <= 0:
        return math.inf
    return (time.monotonic() if start is None else start) + cfg.time_budget
