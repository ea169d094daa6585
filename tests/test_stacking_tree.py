"""Adaptive stacking tree (section 3.2): known scenes, oracle, incremental = rebuild."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bpp3d.core.bin import Bin
from bpp3d.stability.rules import get_rule
from bpp3d.stability.stacking_tree import StackingTree, distribute

from helpers import random_bin

TREE = get_rule("stacking_tree:lp=0")  # the plain tree of section 3.2 (the default adds lp=2)
CENTROID = get_rule("centroid")


def full_traversal(b: Bin):
    """Oracle: loads by one top-down pass over every item (the O(N²)-per-step method)."""
    n = b.n
    load = np.zeros(n)
    mom = np.zeros((n, 2))
    stable = True
    for s in range(n - 1, -1, -1):
        x, y, z, a, bb, _ = (int(v) for v in b.boxes[s])
        if z == 0:
            continue
        sups = []
        for t in range(s):
            tx, ty, tz, ta, tb, tc = (int(v) for v in b.boxes[t])
            if tz + tc != z:
                continue
            r = (max(x, tx), max(y, ty), min(x + a, tx + ta), min(y + bb, ty + tb))
            if r[2] > r[0] and r[3] > r[1]:
                sups.append((t, r))
        m = b.mass[s]
        G = m + load[s]
        g = (m * np.array([x + a / 2, y + bb / 2]) + mom[s]) / G
        pts = np.array([(rx, ry) for _, r in sups for rx in (r[0], r[2]) for ry in (r[1], r[3])],
                       dtype=float)
        if not _inside(g, pts):
            stable = False
        p = np.array([((r[0] + r[2]) / 2, (r[1] + r[3]) / 2) for _, r in sups])
        F = np.zeros(len(sups))
        distribute(g[0], g[1], G, p[:, 0].copy(), p[:, 1].copy(), len(sups), F)
        # each force acts in its contact rect, shifted so that Σ F q = G g (moment balance)
        shift = g - (F[:, None] * p).sum(0) / G
        for (t, r), f, pp in zip(sups, F, p):
            q = np.clip(pp + shift, [r[0], r[1]], [r[2], r[3]])
            load[t] += f
            mom[t] += f * q
    return load, mom, stable


def _inside(g, pts):
    """Hull membership, 1e-6 inside (the default margin), by scipy: an independent check."""
    from scipy.spatial import ConvexHull

    if len(pts) == 0:
        return False
    hull = ConvexHull(pts)
    return bool(np.all(hull.equations[:, :2] @ g + hull.equations[:, 2] <= -1e-6 + 1e-9))


def test_distribute_lever_and_total():
    F = np.zeros(2)
    distribute(1.0, 0.0, 10.0, np.array([0.0, 4.0]), np.array([0.0, 0.0]), 2, F)
    assert F.tolist() == pytest.approx([7.5, 2.5])
    F = np.zeros(3)
    # equilateral-ish symmetric case: centroid of three supports -> equal thirds
    px, py = np.array([0.0, 2.0, 1.0]), np.array([0.0, 0.0, np.sqrt(3)])
    distribute(1.0, np.sqrt(3) / 3, 9.0, px, py, 3, F)
    assert F.tolist() == pytest.approx([3, 3, 3], rel=1e-6)
    F = np.zeros(4)
    distribute(0.5, 0.5, 4.0, np.array([0.0, 1, 0, 1]), np.array([0.0, 0, 1, 1]), 4, F)
    assert F.sum() == pytest.approx(4) and (F >= 0).all()
    assert F.tolist() == pytest.approx([1, 1, 1, 1], rel=1e-6)


def test_bridge_over_two_supports():
    b = Bin()
    b.place((2, 4, 3), 0, 0, 0)
    b.place((2, 4, 3), 0, 6, 0)
    assert TREE.feasible(b, (8, 4, 1), 0, 0, 0)   # plank across, centroid in the middle
    b.place((8, 4, 1), 0, 0, 0)
    t = TREE.tree_of(b)
    forces = [f for _, _, f in t.supports(2)]
    assert forces == pytest.approx([16, 16])  # symmetric: half the plank's mass each


def test_overhang_just_inside_and_outside():
    b = Bin()
    b.place((3, 2, 2), 0, 0, 0)
    assert TREE.feasible(b, (5, 2, 1), 0, 0, 0)      # centroid 2.5 < 3: inside
    assert not TREE.feasible(b, (6, 2, 1), 0, 0, 0)  # centroid 3.0 on the edge: unstable
    assert get_rule("stacking_tree", margin=0.0).feasible(b, (6, 2, 1), 0, 0, 0)
    assert not get_rule("stacking_tree", margin=0.6).feasible(b, (5, 2, 1), 0, 0, 0)
    assert not TREE.feasible(b, (7, 2, 1), 0, 0, 0)  # centroid 3.5 outside


def test_tower_load_tips_a_lower_item():
    b = Bin()
    b.place((3, 2, 2), 0, 0, 0)   # post, x in [0, 3]
    b.place((5, 2, 1), 0, 0, 0)   # plank x in [0, 5], centroid 2.5: stable alone
    assert TREE.tree_of(b).stable
    # a 2x2x4 block on the plank's overhang: stable on the plank by itself (centroid rule) ...
    assert CENTROID.feasible(b, (2, 2, 4), 0, 3, 0)
    # ... but its mass pulls the plank's group centroid to (10·2.5 + 16·4)/26 ≈ 3.42 > 3
    assert not TREE.feasible(b, (2, 2, 4), 0, 3, 0)
    # a light block (virtual mass) does not tip it
    assert get_rule("stacking_tree", mass_coef=1e-6).feasible(b, (2, 2, 4), 0, 3, 0)
    # placing it anyway marks the stack unstable; undo restores
    b.place((2, 2, 4), 0, 3, 0)
    assert not TREE.tree_of(b).stable
    b.undo()
    assert TREE.tree_of(b).stable and TREE.feasible(b, (2, 2, 1), 0, 0, 0)


def test_many_supports():
    b = Bin()
    for x, y in [(0, 0), (0, 4), (4, 0), (4, 4)]:
        b.place((1, 1, 2), 0, x, y)
    assert TREE.feasible(b, (5, 5, 1), 0, 0, 0)
    b.place((5, 5, 1), 0, 0, 0)
    F = [f for _, _, f in TREE.tree_of(b).supports(4)]
    assert len(F) == 4 and sum(F) == pytest.approx(25) and min(F) > 0
    assert F == pytest.approx([25 / 4] * 4, rel=1e-6)
    # a heavy item at one corner still stands (hull is the whole top)
    assert TREE.feasible(b, (2, 2, 5), 0, 0, 0)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_incremental_equals_full_traversal(seed):
    rng = np.random.default_rng(seed)
    b = random_bin(rng, n_items=int(rng.integers(1, 30)), rule="centroid")
    t = StackingTree.build(b)
    load, mom, stable = full_traversal(b)
    assert t.load[: b.n] == pytest.approx(load, abs=1e-7)
    assert t.moment[: b.n] == pytest.approx(mom, abs=1e-7)
    # the tree's flag: every prefix was stable when placed (a later counterweight cannot undo
    # a tip-over), i.e. the oracle is stable on every prefix
    prefixes_stable, c = stable, b.copy()
    while c.n:
        c.undo()
        prefixes_stable = prefixes_stable and full_traversal(c)[2]
    assert t.stable == prefixes_stable


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.lists(st.booleans(), min_size=1, max_size=40))
def test_incremental_with_undo_equals_rebuild(seed, ops):
    rng = np.random.default_rng(seed)
    b = Bin()
    TREE.tree_of(b)
    for do_place in ops:
        if do_place or b.n == 0:
            item = rng.integers(1, 6, 3)
            m = CENTROID.mask(b, item)
            idx = np.flatnonzero(m)
            if len(idx):
                o, x, y = np.unravel_index(idx[rng.integers(len(idx))], m.shape)
                b.place(item, o, x, y)
        else:
            b.undo()
        c = b.copy()
        if rng.random() < 0.2 and c.n:
            c.undo()  # a copy's undo leaves the original alone
        fresh = StackingTree.build(b, TREE.margin, TREE.tilt, TREE.cop)  # as tree_of builds it
        t = b.tree
        assert t.n == b.n
        assert t.load[: b.n] == pytest.approx(fresh.load[: b.n], abs=1e-7)
        assert t.moment[: b.n] == pytest.approx(fresh.moment[: b.n], abs=1e-7)
        assert t.stable == fresh.stable
        assert (t.robust[: b.n] == fresh.robust[: b.n]).all()


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([10, 20]),
       st.sampled_from(["stacking_tree:lp=0", "stacking_tree:lp=0,tilt_deg=5",
                        "stacking_tree:lp=0,margin=0.3"]))
def test_mask_iff_placement_keeps_stack_stable(seed, R, spec):
    rng = np.random.default_rng(seed)
    rule = get_rule(spec)
    b = random_bin(rng, size=(R, R, R), n_items=int(rng.integers(5, 30)), rule=rule)
    assert rule.tree_of(b).stable
    item = rng.integers(1, 6, 3) * (R // 10)
    m = rule.mask(b, item)
    mc = CENTROID.mask(b, item)
    assert not (m & ~mc).any(), "the tree only removes LPs the centroid screen kept"
    cand = np.argwhere(mc)
    for o, x, y in cand[rng.permutation(len(cand))[:25]]:
        c = b.copy()
        c.place(item, o, x, y)
        assert bool(m[o, x, y]) == c.tree.stable, (o, x, y)


@pytest.mark.parametrize("lp", [0, 1, 2])
def test_tilt_margin_grows_with_height(lp):
    # margin = tan 5° · (z + h/2) ≈ 0.087 per cell, in the tree and in the LP that rescues
    rule = get_rule("stacking_tree", tilt_deg=5, lp=lp)
    low, high = Bin(), Bin()
    low.place((3, 2, 1), 0, 0, 0)
    high.place((3, 2, 8), 0, 0, 0)
    # a 5-long item reaching 2 cells past its support: centroid 0.5 cell inside the edge
    for b, ok in ((low, True), (high, False)):  # centroid at height 1.5: margin 0.13; 8.5: 0.74
        assert rule.feasible(b, (5, 2, 1), 0, 0, 0) == ok
        assert rule.mask(b, (5, 2, 1))[0, 0, 0] == ok
    assert TREE.feasible(high, (5, 2, 1), 0, 0, 0)      # the paper's test accepts it


def test_tilt_reaches_the_lp_rescue():
    """A box the tree rejects under tilt (an item below tips by the lean) is not rescued by an
    LP that ignores the lean: the LP shrinks each body's contacts by the same tilt margin."""
    from bpp3d.stability.equilibrium import rescue

    b = _scene(INDETERMINATE)
    c = INDETERMINATE
    t = get_rule("stacking_tree:lp=0").tree_of(b)
    lps = [(c["o"], c["x"], c["y"])]
    m = float(np.prod(c["item"]))
    assert rescue(b, t, c["item"], lps, m, TREE.margin)[0]           # no lean: held
    tilt = float(np.tan(np.radians(20)))  # a 20° lean: the contacts' margins outgrow them
    assert not rescue(b, t, c["item"], lps, m, TREE.margin, tilt=tilt)[0]


def test_stacking_tree_with_lp_is_the_default():
    from bpp3d.env.env import OnlineBPPEnv
    from bpp3d.stability.rules import StackingTreeRule

    for r in (get_rule(), get_rule("stacking_tree"), OnlineBPPEnv().rule):
        assert isinstance(r, StackingTreeRule) and r.name == "stacking_tree" and r.lp == 2
        assert r.mu == 0 and r.margin == TREE.margin


def test_rule_registered_and_env_runs():
    from bpp3d.env.env import OnlineBPPEnv

    env = OnlineBPPEnv(stability="stacking_tree:lp=0")  # the plain tree keeps its own verdict
    obs, _ = env.reset(seed=0)
    term, rng = False, np.random.default_rng(0)
    while not term:
        idx = np.flatnonzero(obs["mask"])
        obs, _, term, _, info = env.step(np.unravel_index(idx[rng.integers(len(idx))], (2, 10, 10)))
        assert not info.get("invalid")
    assert env.state.bin.tree.stable


def test_single_support_load_acts_at_the_loaded_centroid():
    """Eq. 1: a load on one support acts at the upper group's centroid, not at the centre of
    the contact rectangle (which would place it nearer the support and call this stable)."""
    b = Bin()
    b.place((3, 2, 2), 0, 0, 0)   # post, x in [0, 3]
    b.place((4, 2, 1), 0, 0, 0)   # plank x in [0, 4], mass 8, centroid 2
    # a 3x2x4 block at x in [2, 5] (mass 24, centroid 3.5) touches the plank on x in [2, 4]:
    # the plank's group centroid is (8·2 + 24·3.5) / 32 = 3.125 > 3, past the post's edge
    assert CENTROID.feasible(b, (3, 2, 4), 0, 2, 0)
    assert not TREE.feasible(b, (3, 2, 4), 0, 2, 0)
    # at the contact centre (x = 3) the group would sit at 2.75: the old, optimistic answer
    assert get_rule("stacking_tree", cop=0).feasible(b, (3, 2, 4), 0, 2, 0)
    # half the block's height: (16 + 12·3.5) / 20 = 2.9 < 3, it holds
    assert TREE.feasible(b, (3, 2, 2), 0, 2, 0)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_single_lp_feasible_equals_the_mask(seed):
    """``feasible`` evaluates one LP with the mask's own code path: the same verdicts."""
    rng = np.random.default_rng(seed)
    b = random_bin(rng, n_items=int(rng.integers(5, 30)), rule="centroid")
    item = rng.integers(1, 6, 3)
    m = TREE.mask(b, item)
    for o in (0, 1):
        for x in range(10):
            for y in range(10):
                assert bool(m[o, x, y]) == TREE.feasible(b, item, o, x, y)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["dblf", "hm", "br", "brf", "bph", "lsah"]))
def test_lazy_act_picks_what_the_full_mask_picks(seed, name):
    """Policies that minimise over the mask choose the same LP from the centroid screen plus
    single-LP tree checks as from the full stacking-tree mask."""
    from bpp3d.agents.registry import get_policy
    from bpp3d.stability.rules import lazy_act

    rng = np.random.default_rng(seed)
    b = random_bin(rng, n_items=int(rng.integers(3, 30)), rule="centroid")
    item = rng.integers(1, 6, 3)
    pol = get_policy(name)
    obs = {"heightmap": b.heightmap.copy(), "boxes": item[None].astype(np.int32)}
    full = TREE.mask(b, item)
    action, _ = lazy_act(pol, TREE, b, item, obs)
    if not full.any():
        assert action is None
    else:
        assert action == tuple(int(v) for v in pol.act({**obs, "mask": full}))


# A candidate from the physics audit (seed 1): statically indeterminate, the tree's lever
# split tips an item beneath, physics keeps everything in place (0.007 cell, 0.1°).
INDETERMINATE = {"boxes": [[1, 2, 0, 3, 4, 1], [1, 0, 0, 5, 1, 3], [3, 6, 0, 3, 3, 2],
                           [8, 2, 0, 2, 4, 2], [2, 6, 2, 4, 3, 5], [5, 1, 0, 4, 1, 2],
                           [5, 1, 2, 4, 3, 1]],
                 "item": (5, 3, 5), "o": 0, "x": 1, "y": 0}


def _scene(case):
    b = Bin()
    for x, y, z, a, bb, h in case["boxes"]:
        b.place((a, bb, h), 0, x, y)
        assert b.boxes[b.n - 1, 2] == z
    return b


def test_equilibrium_lp_rejects_a_plain_overhang():
    """No force distribution holds a box whose centroid is off its only support."""
    b = Bin()
    b.place((2, 2, 2), 0, 0, 0)
    lp = get_rule("stacking_tree:lp=2")
    assert not lp.feasible(b, (5, 2, 1), 0, 0, 0)      # centroid 2.5 beyond the post's 2
    assert lp.feasible(b, (3, 2, 1), 0, 0, 0)          # centroid 1.5: on it


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["stacking_tree:lp=1", "stacking_tree:lp=2",
                                                   "stacking_tree:lp=2,mu=0.25"]))
def test_lp_mask_iff_feasible_and_only_adds_to_the_tree(seed, name):
    rng = np.random.default_rng(seed)
    b = random_bin(rng, n_items=int(rng.integers(5, 25)), rule="stacking_tree")
    item = rng.integers(1, 6, 3)
    r = get_rule(name)
    m, t = r.mask(b, item), TREE.mask(b, item)
    assert (m >= t).all()                                      # the LP only rescues
    assert (m <= get_rule("centroid", margin=TREE.margin).mask(b, item)).all()
    for o in (0, 1):
        for x in range(10):
            for y in range(10):
                assert bool(m[o, x, y]) == r.feasible(b, item, o, x, y)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.0, 0.25]))
def test_fast_whole_bin_lp_equals_one_highs_lp_per_placement(seed, mu):
    """``rescue`` (rigid-group and stored collapse certificates before HiGHS) answers every
    tree-rejected LP exactly as a fresh whole-bin LP for that placement alone; with friction
    (the rigid group only where its contacts are coplanar) too, and friction only adds."""
    from bpp3d.stability.equilibrium import equilibrium_exists, rescue
    from bpp3d.stability.rules import KernelRule

    rng = np.random.default_rng(seed)
    b = random_bin(rng, n_items=int(rng.integers(5, 30)), rule="stacking_tree")
    item = rng.integers(1, 6, 3)
    t = TREE.tree_of(b)
    screen = KernelRule.mask(TREE, b, item).copy()
    lps = np.argwhere(screen & (TREE.mask(b, item) == 0))
    m = float(np.prod(item))
    got = rescue(b, t, item, lps, m, TREE.margin, mu=mu)
    want = [equilibrium_exists(b, t, item, int(o), int(x), int(y), m, TREE.margin, whole=True,
                               mu=mu) for o, x, y in lps]
    assert got.tolist() == want
    if mu:
        assert (got >= rescue(b, t, item, lps, m, TREE.margin)).all()


def test_rigid_group_certificate_rejects_a_tower_tipped_from_above():
    """A post with a plank balanced on it: a heavy box on the plank's end moves the centroid
    of plank and box (5.07) past the post (4 to 5); a light one (4.75) does not."""
    from bpp3d.stability.equilibrium import rescue

    b = Bin()
    b.place((1, 1, 3), 0, 4, 4)         # a thin post
    b.place((3, 1, 1), 0, 3, 4)         # a plank centred on it
    t = TREE.tree_of(b)
    assert not rescue(b, t, (1, 1, 4), [(0, 5, 4)], 4.0, TREE.margin)[0]
    assert not get_rule("stacking_tree:lp=2").feasible(b, (1, 1, 4), 0, 5, 4)
    assert rescue(b, t, (1, 1, 1), [(0, 5, 4)], 1.0, TREE.margin)[0]
    assert get_rule("stacking_tree:lp=2").feasible(b, (1, 1, 1), 0, 5, 4)


def test_hull_depth_sign_and_degenerate_hulls():
    from bpp3d.core.kernels import hull_depth

    sq = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    assert hull_depth(1.0, 1.0, sq, 4) == pytest.approx(1.0)
    assert hull_depth(3.0, 1.0, sq, 4) == pytest.approx(-1.0)
    line = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    assert np.isnan(hull_depth(1.0, 0.0, line, 3))


def test_lp_option_is_0_1_or_2():
    with pytest.raises(ValueError, match="lp must be 0, 1 or 2"):
        get_rule("stacking_tree:lp=3")


@pytest.mark.parametrize("flag", ["cop", "landing", "load_limits", "load_bound"])
def test_flag_options_are_0_or_1(flag):
    with pytest.raises(ValueError, match=f"{flag} must be 0 or 1, got 2"):
        get_rule(f"stacking_tree:{flag}=2")
    assert getattr(get_rule(f"stacking_tree:{flag}=0"), flag) is False


# seed 3 of the audit, candidate 147: a 1×5×3 box (index 8) stands on a support under its far
# end only; the candidate bridges it and a corner post. No vertical force distribution keeps
# box 8 up (its loaded centroid is 0.45 cell off its support), yet physics holds everything
# (0.075° tilt): friction where the candidate rests on box 8 and on the post makes a frame.
FRAME = {"boxes": [[0, 0, 0, 1, 1, 5], [4, 6, 0, 5, 4, 5], [3, 2, 0, 4, 4, 3], [0, 4, 0, 3, 4, 2],
                   [1, 2, 0, 1, 2, 4], [4, 6, 5, 3, 4, 2], [3, 3, 3, 1, 5, 5], [4, 0, 3, 5, 5, 3],
                   [2, 2, 2, 1, 5, 3], [9, 2, 0, 1, 4, 2], [6, 2, 6, 1, 1, 3], [0, 6, 2, 2, 3, 4],
                   [7, 6, 5, 3, 4, 5]],
         "item": [3, 3, 3], "o": 0, "x": 0, "y": 0}


def _physics_holds(b, c) -> bool:
    pytest.importorskip("pybullet")
    from bpp3d.stability.physics import PhysicsChecker

    with PhysicsChecker() as chk:
        return chk.check_state(b, (c["item"], c["o"], c["x"], c["y"])).stable


@pytest.mark.parametrize("case, rejects, accepts", [
    # an indeterminate stack: the lever split fails it, a force distribution holds it
    (INDETERMINATE, ["stacking_tree:lp=0"], "stacking_tree"),
    # a frame: no vertical forces hold it, friction does (and 0.01 of it is too little)
    (FRAME, ["stacking_tree:lp=2", "stacking_tree:lp=2,mu=0.01"], "stacking_tree:lp=2,mu=0.25"),
])
def test_equilibrium_lp_accepts_stacks_physics_keeps(case, rejects, accepts):
    c = case
    b = _scene(c)
    args = (c["item"], c["o"], c["x"], c["y"])
    for name in rejects:
        assert not get_rule(name).feasible(b, *args)
    r = get_rule(accepts)
    assert r.feasible(b, *args) and r.mask(b, c["item"])[c["o"], c["x"], c["y"]]
    assert _physics_holds(b, c)


def test_friction_lp_still_rejects_a_plain_overhang():
    """Friction cannot hold a box whose centroid is off its only support, or tip a tower."""
    b = Bin()
    b.place((2, 2, 2), 0, 0, 0)
    fr = get_rule("stacking_tree:lp=2,mu=0.25")
    assert not fr.feasible(b, (5, 2, 1), 0, 0, 0)
    assert fr.feasible(b, (3, 2, 1), 0, 0, 0)
    b = Bin()
    b.place((1, 1, 3), 0, 4, 4)
    b.place((3, 1, 1), 0, 3, 4)
    assert not fr.feasible(b, (1, 1, 4), 0, 5, 4)
    assert fr.feasible(b, (1, 1, 1), 0, 5, 4)


def test_mu_needs_lp_2():
    with pytest.raises(ValueError, match="mu .friction. needs lp=2"):
        get_rule("stacking_tree:lp=0,mu=0.25")
    with pytest.raises(ValueError, match="mu .friction. needs lp=2"):
        get_rule("stacking_tree:lp=1,mu=0.25")
    assert get_rule("stacking_tree:mu=0.25").lp == 2  # the default
    with pytest.raises(ValueError, match="mu must be in"):
        get_rule("stacking_tree:lp=2,mu=-1")


def test_direct_highs_answers_with_a_farkas_certificate():
    """The direct HiGHS call: feasible systems say so; an infeasible one comes back with a y
    that proves it (Aᵀy ≤ 0 and bᵀy > 0: no f ≥ 0 has A f = b)."""
    from bpp3d.stability.equilibrium import _highs, _highs_feasible

    if _highs is None:  # pragma: no cover - scipy without its HiGHS binding
        pytest.skip("scipy has no bundled HiGHS binding")
    A = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 1.0]])
    assert _highs_feasible(A, np.array([1.0, 2.0]), 1e-9) == (True, None)
    ok, y = _highs_feasible(A, np.array([1.0, -1.0]), 1e-9)  # f₂ + f₃ = −1 with f ≥ 0
    assert ok is False
    assert (y @ A).max() <= 1e-9 and y @ np.array([1.0, -1.0]) > 0


@pytest.mark.parametrize("mu", [0.0, 0.25])
def test_linprog_fallback_gives_the_same_masks(monkeypatch, mu):
    """Without scipy's HiGHS binding the LP runs through linprog's phase 1: same verdicts."""
    from bpp3d.stability import equilibrium

    rng = np.random.default_rng(7)
    rule = get_rule("stacking_tree", mu=mu)
    cases = []
    for _ in range(6):
        b = random_bin(rng, n_items=int(rng.integers(8, 25)), rule="centroid")
        cases.append((b, rng.integers(1, 6, 3)))
    want = [rule.mask(b.copy(), item) for b, item in cases]
    monkeypatch.setattr(equilibrium, "_highs", None)
    for (b, item), w in zip(cases, want):
        assert (rule.mask(b.copy(), item) == w).all()


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([10, 30]), st.sampled_from([0.0, 0.25]))
def test_warm_started_highs_gives_the_fresh_models_masks(seed, R, mu):
    """One HiGHS model reused across a mask's LPs (item columns swapped, last basis kept)
    answers every LP as a fresh model per LP does."""
    from bpp3d.stability.equilibrium import WholeBinEquilibrium

    rng = np.random.default_rng(seed)
    b = random_bin(rng, size=(R, R, R), n_items=int(rng.integers(8, 30)),
                   rule=str(rng.choice(["centroid", "stacking_tree"])))
    item = rng.integers(1, 6, 3) * (R // 10)
    rule = get_rule("stacking_tree", mu=mu)
    warm = rule.mask(b.copy(), item)
    try:
        WholeBinEquilibrium.warm = False
        cold = rule.mask(b.copy(), item)
    finally:
        WholeBinEquilibrium.warm = True
    assert (warm == cold).all()
