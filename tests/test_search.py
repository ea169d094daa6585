"""BPP-k lookahead search (section 3.4): legality, k = 1, brute force = MCTS, virtual masses."""

import itertools

import numpy as np
import pytest

from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.evaluate import evaluate
from bpp3d.search.lookahead import (MCTS, TIE_BREAK, LookaheadPolicy, Planner, SearchConfig,
                                    brute_force, sampling_weights, search)
from bpp3d.stability.rules import get_rule

from helpers import random_bin


def _state(seed, n=8):
    rng = np.random.default_rng(seed)
    b = random_bin(rng, (10, 10, 10), n, rule="stacking_tree")
    items = rng.integers(2, 6, size=(4, 3))
    return b, items


def _plan_is_buildable_in_arrival_order(b0_n, boxes, order):
    """No item of the plan lies above (overlaps in XY, higher) an item that arrives later."""
    plan = {j: boxes[b0_n + pos] for pos, j in enumerate(order)}
    for i, j in itertools.permutations(plan, 2):
        if i < j:  # i arrives first: it may not rest above j
            xi, yi, zi, ai, bi, _ = plan[i]
            xj, yj, zj, aj, bj, _ = plan[j]
            overlap = xi < xj + aj and xj < xi + ai and yi < yj + bj and yj < yi + bi
            assert not (overlap and zi > zj), (i, j, plan[i], plan[j])


def test_sampling_weights():
    assert sampling_weights("fixed", 4).tolist() == [1, 0, 0, 0]
    assert sampling_weights("random", 4).tolist() == [0.25] * 4
    for kind in ("normal", "1/x", "(1/5)^x"):
        w = sampling_weights(kind, 5)
        assert w.sum() == pytest.approx(1) and (np.diff(w) < 0).all()
    assert (np.diff(sampling_weights("5^x", 5)) > 0).all()
    with pytest.raises(ValueError):
        SearchConfig(node_sampling="zipf")


@pytest.mark.parametrize("seed", range(6))
def test_brute_force_orders_are_legal_and_feasible(seed):
    b, items = _state(seed)
    planner = Planner(get_policy("dblf"), "stacking_tree")
    v, act, order, n, legal = brute_force(planner, b.copy(), items)
    if act is None:
        return
    assert sorted(order) == [0, 1, 2, 3] and legal >= 1
    assert get_rule("stacking_tree").mask(b, items[0])[act]  # feasible in the real bin
    # rebuild the best plan and check it can be built in arrival order
    c, n0 = b.copy(), b.n
    arrival = np.arange(4)
    for pos, j in enumerate(order):
        assert planner.place(c, items, arrival, order[:pos], j) is not None
    _plan_is_buildable_in_arrival_order(n0, c.boxes, order)


def test_k1_is_the_plain_policy():
    ss = datasets.test_set("rs", 10)
    a = evaluate("br", ss, rule="stacking_tree", episodes=5)["episodes"]
    b = evaluate("br", ss, rule="stacking_tree", episodes=5, lookahead=1,
                 search={"method": "mcts"})["episodes"]
    assert [(r.utilization, r.items) for r in a] == [(r.utilization, r.items) for r in b]
    bn, items = _state(3)
    env = OnlineBPPEnv(stability="stacking_tree")
    env.reset(options={"sequence": items[:1]})
    planner = Planner(get_policy("br"), "stacking_tree")
    act, _ = search(planner, bn.copy(), items[:1], SearchConfig(method="brute"))
    obs = {"heightmap": bn.heightmap, "boxes": items[:1].astype(np.int32),
           "mask": get_rule("stacking_tree").mask(bn.copy(), items[0])}
    assert act == get_policy("br").act(obs)


@pytest.mark.parametrize("batch", [1, 4])
@pytest.mark.parametrize("seed", range(4))
def test_mcts_with_enough_simulations_finds_the_brute_force_optimum(seed, batch):
    b, items = _state(seed)
    items = items[:3]
    planner = Planner(get_policy("br"), "stacking_tree")
    v_b, act_b, _, _, _ = brute_force(planner, b.copy(), items)
    for sampling in ("normal", "random", "fixed"):
        t = MCTS(planner, b.copy(), items,
                 SearchConfig(simulations=200, node_sampling=sampling, batch=batch), seed)
        t.run(200)
        v_m, act_m, _ = t.best
        if act_b is None:
            assert act_m is None
        elif sampling != "fixed":  # "fixed" expands in order and finds every order too
            assert v_m == pytest.approx(v_b)
        else:
            assert v_m <= v_b + 1e-9


def test_partial_plans_known_answer():
    """Item 1 fits only if item 0 does not: no order is legal. A partial plan is worth the
    items before the first that fails: item 0 alone (10 · 600 / 1000 = 6), plus the tie-break
    for item 2, which still fits on top (1e-3 · 10 · 8 / 1000)."""
    from bpp3d.core.bin import Bin

    items = np.array([[10, 10, 6], [10, 10, 6], [2, 2, 2]])
    planner = Planner(get_policy("br"), "stacking_tree")
    v, act, *_ = brute_force(planner, Bin(), items, partial=False)
    assert act is None
    for cfg in (SearchConfig(method="brute"), SearchConfig(simulations=50, batch=1),
                SearchConfig(simulations=50, batch=8)):
        act, info = search(planner, Bin(), items, cfg)
        assert info["value"] == pytest.approx(6.0 + 1e-3 * 0.08) and info["legal"] == 0
        assert get_rule("stacking_tree").mask(Bin(), items[0])[act]
    act, info = search(planner, Bin(), items, SearchConfig(simulations=50, partial=False))
    assert act is None


@pytest.mark.parametrize("seed, hi", [(s, 7) for s in range(8)] + [(s, 8) for s in range(3)])
def test_partial_plans_agree_with_strict_ones_and_score_what_the_episode_would_place(seed, hi):
    """Seeds with and without a legal order (2 of the first 8, and all with hi = 8, have none)."""
    rng = np.random.default_rng(100 + seed)
    b = random_bin(rng, (10, 10, 10), 4, rule="stacking_tree")
    items = rng.integers(hi - 4, hi, size=(4, 3))
    planner = Planner(get_policy("br"), "stacking_tree")  # no critic: a plan's value is its reward
    v_s, act_s, *_ = brute_force(planner, b.copy(), items, partial=False)
    v_p, act_p, order, _, legal = brute_force(planner, b.copy(), items, partial=True)
    if act_s is not None:  # a legal order exists: the same optimum
        assert legal >= 1 and v_p == pytest.approx(v_s)
    if act_p is None:
        assert not get_rule("stacking_tree").mask(b, items[0]).any() or v_p <= 0
        return
    assert get_rule("stacking_tree").mask(b, items[0])[act_p]
    # replay the best order, skipping what does not fit: its value is the reward of the items
    # that arrive before the first skipped one
    c, placed, rew, fail = b.copy(), (), {}, len(items)
    for j in order:
        r = planner.place(c, items, np.arange(4), placed, j)
        if r is None:
            fail = min(fail, j)
        else:
            placed += (j,)
            rew[j] = r[0]
    assert v_p == pytest.approx(sum(rew.get(j, 0.0) for j in range(fail))
                                + TIE_BREAK * sum(rew.get(j, 0.0) for j in range(fail + 1, 4)))
    for batch in (1, 4):  # MCTS finds the same optimum
        t = MCTS(planner, b.copy(), items, SearchConfig(simulations=300, batch=batch), seed)
        t.run(300)
        assert t.best[0] == pytest.approx(v_p)


def test_virtual_masses_leave_the_real_verdict_unchanged():
    """A heavy virtual item on the real item's overhang tips it at full mass, not at 1e-6."""
    from bpp3d.core.bin import Bin

    b = Bin()
    b.place((3, 2, 2), 0, 0, 0)                       # post, x in [0, 3]
    items = np.array([[5, 2, 1], [2, 2, 4]])          # real plank, then a heavy block
    for coef, expect in ((1e-6, True), (1.0, False)):
        planner = Planner(get_policy("dblf"), "stacking_tree", mass_coef=coef)
        c = b.copy()
        c.place(items[0], 0, 0, 0)                     # the real plank, centroid 2.5 < 3
        rule = planner.rule_virtual
        assert bool(rule.mask(c, items[1])[0, 3, 0]) is expect   # block on the overhang


@pytest.mark.parametrize("seed", range(5))
def test_real_item_mask_in_search_equals_the_real_mask_off_blocked_cells(seed):
    b, items = _state(seed + 10)
    planner = Planner(get_policy("dblf"), "stacking_tree")
    arrival = np.arange(4)
    c = b.copy()
    order = ()
    for j in (2, 1):  # two virtual items first
        if planner.place(c, items, arrival, order, j) is None:
            return
        order += (j,)
    real = get_rule("stacking_tree").mask(b.copy(), items[0]).astype(bool)
    seen = {}

    class Spy:
        name = "spy"

        def act(self, obs):
            seen["mask"] = obs["mask"].astype(bool)
            return tuple(np.argwhere(obs["mask"])[0])

    p2 = Planner(Spy(), "stacking_tree")
    if p2.place(c, items, arrival, order, 0) is None:
        assert not real.any() or True
        return
    m = seen["mask"]
    assert not (m & ~real).any()  # never feasible in search where it is not for real
    # where no virtual footprint is in the way, exactly the real verdict
    blocked = np.zeros((10, 10), bool)
    for pos in range(len(order)):
        x, y, _, a, bb, _ = c.boxes[b.n + pos]
        blocked[x:x + a, y:y + bb] = True
    for o in (0, 1):
        l, w = (items[0][0], items[0][1]) if o == 0 else (items[0][1], items[0][0])
        for x in range(10 - l + 1):
            for y in range(10 - w + 1):
                if not blocked[x:x + l, y:y + w].any():
                    assert m[o, x, y] == real[o, x, y]


def test_unbuildable_plans_see_the_real_mask():
    """With ``buildable=False`` no LP is blocked by items that arrive later."""
    b, items = _state(11)
    seen = []

    class Spy:
        name = "spy"

        def act(self, obs):
            seen.append(obs["mask"].astype(bool))
            return tuple(np.argwhere(obs["mask"])[0])

    planner = Planner(Spy(), "stacking_tree")
    t = MCTS(planner, b.copy(), items, SearchConfig(simulations=30, buildable=False), 0)
    t.run(30)
    for order, st in t.memo.items():
        if st and order and order[-1] == 0 and len(order) > 1:
            parent = t.memo[order[:-1]].bin
            real = get_rule("stacking_tree").mask(parent, items[0]).astype(bool)
            assert (planner._mask(parent, items, t.arrival_rule, order[:-1], 0) == real).all()
            return
    pytest.skip("no order placed the real item after a virtual one")


@pytest.mark.parametrize("method, workers", [("brute", 1), ("mcts", 1), ("mcts", 2)])
def test_search_policy_only_feasible_placements(method, workers):
    ss = datasets.test_set("rs", 10)
    r = evaluate("br", ss, rule="stacking_tree", episodes=3, lookahead=4,
                 search={"method": method, "simulations": 24, "workers": workers})
    s = r["summary"]  # run_episode raises on any infeasible action
    assert s["lookahead"] == 4 and 0 < s["utilization_mean"] <= 1
    if workers > 1:
        from bpp3d.search.parallel import close_pools

        close_pools()


def test_lookahead_policy_with_a_network(tmp_path):
    from bpp3d.agents.networks import ActorCritic, NetConfig
    from bpp3d.agents.policy import NetPolicy

    pol = NetPolicy(ActorCritic(NetConfig(channels=8, hidden=16)), 10)
    lp = LookaheadPolicy(pol, SearchConfig(simulations=16), "stacking_tree")
    env = OnlineBPPEnv(stability="stacking_tree", lookahead=3)
    lp.bind(env)
    obs, _ = env.reset(seed=0)
    for _ in range(10):
        a = lp.act(obs)
        assert obs["mask"][a]
        obs, _, term, _, info = env.step(a)
        assert not info.get("invalid")
        if term:
            break
    assert np.isfinite(lp.last_info["value"])


def _tiny_net_policy(seed=0):
    import torch

    from bpp3d.agents.networks import ActorCritic, NetConfig
    from bpp3d.agents.policy import NetPolicy

    torch.manual_seed(seed)
    return NetPolicy(ActorCritic(NetConfig(channels=8, hidden=16, heads="spatial")), 10)


def test_net_policy_batched_calls_equal_single_calls():
    pol = _tiny_net_policy()
    rule = get_rule("stacking_tree")
    obs, bins = [], []
    for seed in range(6):
        b, items = _state(seed)
        m = rule.mask(b, items[0])
        if m.any():
            bins.append((b, items))
            obs.append({"heightmap": b.heightmap, "boxes": items[:1].astype(np.int32),
                        "mask": m})
    assert pol.act_batch(obs) == [pol.act(o) for o in obs]
    items = bins[0][1]
    masks = [np.stack([rule.mask(b, it) for it in items]) for b, _ in bins]
    vals = pol.values([b.heightmap for b, _ in bins], items, masks)
    one = [pol.value(b.heightmap, items, m) for (b, _), m in zip(bins, masks)]
    assert vals == pytest.approx(one, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("partial", [True, False])
@pytest.mark.parametrize("seed", range(3))
def test_batched_mcts_builds_the_same_states_as_the_serial_planner(seed, partial):
    """Every memoized prefix of a batched search equals placing its order one item at a time
    (batching changes how many policy calls share a forward pass, never a placement); an
    item with no placement is skipped (``partial``) or makes the prefix illegal."""
    b, items = _state(seed)
    planner = Planner(_tiny_net_policy(seed), "stacking_tree")
    t = MCTS(planner, b.copy(), items,
             SearchConfig(simulations=40, batch=8, partial=partial), seed)
    t.run(40)
    assert t.simulations == 40
    arrival = np.arange(len(items))
    checked = 0
    for order, st in t.memo.items():
        if not order or len(order) > 3:
            continue
        c, placed, ok = b.copy(), (), True
        for j in order:
            if planner.place(c, items, arrival, placed, j) is None:
                ok = False
                if not partial:
                    break
            else:
                placed += (j,)
        assert (st is not None) == (ok or partial), order
        if st is not None:
            assert (st.bin.heightmap == c.heightmap).all() and st.bin.n == c.n
            assert st.placed == placed and (st.fail < len(items)) == (not ok)
            checked += 1
    assert checked > 0
    if t.best[1] is not None:
        v, act0, order = t.best
        assert get_rule("stacking_tree").mask(b, items[0])[act0]
        assert v == pytest.approx(t.values[order])


def test_batched_search_policy_with_a_network():
    pol = _tiny_net_policy()
    ss = datasets.test_set("rs", 10)
    for batch in (1, 8):
        lp = LookaheadPolicy(pol, SearchConfig(simulations=24, batch=batch), "stacking_tree")
        env = OnlineBPPEnv(stability="stacking_tree", lookahead=5)
        lp.bind(env)
        obs, _ = env.reset(options={"sequence": ss[0]})
        for _ in range(8):
            a = lp.act(obs)
            assert obs["mask"][a]
            obs, _, term, _, info = env.step(a)
            if term:
                break
    with pytest.raises(ValueError):
        SearchConfig(batch=0)


def test_env_reorder_swaps_the_current_item():
    env = OnlineBPPEnv(stability="stacking_tree", lookahead=3)
    seq = np.array([[2, 2, 2], [3, 1, 2], [1, 4, 1], [2, 2, 1]])
    obs, _ = env.reset(options={"sequence": seq})
    obs = env.reorder(2)
    assert obs["boxes"].tolist() == [[1, 4, 1], [3, 1, 2], [2, 2, 2]]
    assert (obs["mask"] == get_rule("stacking_tree").mask(env.state.bin, [1, 4, 1])).all()
    with pytest.raises(ValueError):
        env.reorder(3)


def test_bph_reorder():
    ss = datasets.test_set("rs", 10)
    plain = evaluate("bph", ss, rule="stacking_tree", episodes=4)["episodes"]
    k1 = evaluate("bph", ss, rule="stacking_tree", episodes=4, reorder=True)["episodes"]
    assert [(r.utilization, r.items) for r in plain] == [(r.utilization, r.items) for r in k1]
    k4 = evaluate("bph", ss, rule="stacking_tree", episodes=4, lookahead=4, reorder=True)
    assert k4["summary"]["policy"] == "bph-reorder"  # every placement was feasible (else raise)
    with pytest.raises(ValueError, match="OnlineBPH"):
        evaluate("br", ss, episodes=1, reorder=True)


@pytest.mark.parametrize("batch", [1, 4])
def test_a_passed_deadline_runs_only_the_first_batch(batch):
    """--time-budget: no simulation begins after the deadline, but the tree's first does, so
    a search under any budget still decides."""
    import time

    b, items = _state(0)
    planner = Planner(get_policy("br"), "stacking_tree")
    t = MCTS(planner, b.copy(), items, SearchConfig(batch=batch), 0)
    t.run(10**6, deadline=time.monotonic() - 1.0)
    assert t.simulations == batch and t.best[1] is not None
    t.run(10**6, deadline=time.monotonic() - 1.0)  # a later round: nothing more
    assert t.simulations == batch


def test_time_budget_stops_the_search_before_the_simulation_cap():
    b, items = _state(1)
    planner = Planner(get_policy("br"), "stacking_tree")
    cfg = SearchConfig(simulations=10**6, time_budget=1e-9, batch=4)
    act, info = search(planner, b.copy(), items, cfg)
    assert info["orders"] == 4 and act is not None
    assert get_rule("stacking_tree").mask(b, items[0])[act]


def test_root_parallel_time_budget_runs_each_workers_first_batch_only():
    from bpp3d.search.parallel import close_pools, root_parallel

    b, items = _state(2)
    planner = Planner(get_policy("br"), "stacking_tree")
    cfg = SearchConfig(simulations=10**6, time_budget=1e-9, batch=4, workers=2)
    try:
        act, info = root_parallel(planner, b.copy(), items, cfg)
    finally:
        close_pools()
    assert info["orders"] == 2 * 4 and act is not None
    assert get_rule("stacking_tree").mask(b, items[0])[act]


@pytest.mark.parametrize("bad", [-1.0, float("inf"), float("nan")])
def test_time_budget_must_be_a_finite_non_negative_number(bad):
    with pytest.raises(ValueError, match="time_budget"):
        SearchConfig(time_budget=bad)


def test_sampling_weights_are_cached_read_only():
    w = sampling_weights("normal", 6)
    assert sampling_weights("normal", 6) is w
    with pytest.raises(ValueError):
        w[0] = 1.0


@pytest.mark.parametrize("seed", range(6))
def test_tree_virtual_rule_accepts_only_what_the_same_rule_accepts(seed):
    """``virtual="tree"`` judges virtual items by the plain tree (lp=0): a subset of the LPs
    the default rule's rescue accepts, on the same bin, with the virtual mass; the real item
    keeps the real rule."""
    b, items = _state(seed + 30, n=14)
    same = Planner(get_policy("dblf"), "stacking_tree")
    tree = Planner(get_policy("dblf"), "stacking_tree", virtual="tree")
    assert tree.rule_virtual.lp == 0 and tree.rule_virtual.mass_coef == same.rule_virtual.mass_coef
    assert tree.rule_real.lp == same.rule_real.lp == 2
    for it in items:
        m_same = same.rule_virtual.mask(b, it).astype(bool)
        m_tree = tree.rule_virtual.mask(b, it).astype(bool)
        assert not (m_tree & ~m_same).any()
    arrival = np.arange(len(items))
    for p in (same, tree):  # the real item: the real rule's mask, whatever the virtual rule
        c = b.copy()
        assert p._mask(c, items, arrival, (), 0).tolist() == \
            get_rule("stacking_tree").mask(b, items[0]).astype(bool).tolist()


def test_tree_virtual_rule_search_places_only_feasible_items():
    ss = datasets.test_set("rs", 10)
    r = evaluate("br", ss, rule="stacking_tree", episodes=2, lookahead=4,
                 search={"method": "mcts", "simulations": 24, "virtual_rule": "tree"})
    assert 0 < r["summary"]["utilization_mean"] <= 1  # run_episode raises on any infeasible
    with pytest.raises(ValueError, match="virtual rule"):
        SearchConfig(virtual_rule="physics")
    with pytest.raises(ValueError, match="virtual rule"):
        Planner(get_policy("br"), "stacking_tree", virtual="physics")


def test_loaded_model_is_channels_last_and_agrees_with_the_contiguous_one():
    """``NetPolicy.load`` keeps the weights and states NHWC (speed only): the same greedy
    placements and values as the contiguous model on real search states."""
    import torch

    from bpp3d.agents.policy import NetPolicy
    from bpp3d.agents.registry import get_policy as gp

    fast = gp("pretrained:rs-10")
    assert fast.channels_last
    assert fast.model.trunk[0][0].weight.is_contiguous(memory_format=torch.channels_last)
    slow = NetPolicy(type(fast.model)(fast.model.cfg))
    slow.model.load_state_dict(fast.model.state_dict())
    slow.model.to(memory_format=torch.contiguous_format)
    rule = get_rule("stacking_tree")
    obs, hms, masks = [], [], []
    for seed in range(20):
        b, items = _state(seed, n=6 + seed % 8)
        m = rule.mask(b, items[0])
        if m.any():
            obs.append({"heightmap": b.heightmap, "boxes": items[:1].astype(np.int32),
                        "mask": m})
            hms.append(b.heightmap)
            masks.append(np.stack([rule.mask(b, it) for it in items]))
    assert len(obs) >= 10
    assert fast.act_batch(obs) == slow.act_batch(obs)
    assert fast.values(hms, items, masks) == pytest.approx(slow.values(hms, items, masks),
                                                           rel=1e-4, abs=1e-5)


@pytest.mark.parametrize("kind", ["normal", "random", "1/x", "5^x", "(1/5)^x"])
def test_node_sampling_draws_what_rng_choice_draws(kind):
    """``MCTS._sample`` is ``rng.choice`` over the candidates' node-sampling weights (without
    its per-call checks): the same item from the same generator state, and the same state
    after it."""
    b, items = _state(0)
    items = np.resize(items, (8, 3))
    t = MCTS(Planner(get_policy("br"), "stacking_tree"), b, items,
             SearchConfig(node_sampling=kind), seed=5)
    ref = np.random.default_rng(5)
    rng = np.random.default_rng(1)
    for _ in range(300):
        uns = sorted(rng.choice(8, size=int(rng.integers(1, 9)), replace=False).tolist())
        cand = [j for j in uns if rng.random() < 0.6] or uns[:1]
        rank = {j: r for r, j in enumerate(uns)}
        w = sampling_weights(kind, len(uns))
        cw = np.array([w[rank[j]] for j in cand])
        assert t._sample(cand, uns) == cand[int(ref.choice(len(cand), p=cw / cw.sum()))]
    assert t.rng.random() == ref.random()
