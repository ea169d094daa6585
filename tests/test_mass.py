"""Per-box mass and load limits (issue 26): the stacking tree's load flow (section 3.2) with
non-uniform masses and ``max_load``, checked on known scenes and against Bullet."""

import math

import numpy as np
import pytest

from bpp3d.core.bin import Bin, mass_unit_kg
from bpp3d.stability.rules import get_rule

RULE = get_rule("stacking_tree")            # the default: tree + whole-bin LP, limits on
TREE = get_rule("stacking_tree:lp=0")
NOLIM = get_rule("stacking_tree:load_limits=0")
SPLIT = get_rule("stacking_tree:load_bound=0")  # limits on the tree's split, not the bound


def upper_loads(b: Bin) -> np.ndarray:
    """Oracle for ``StackingTree.upper``, from the geometry alone: box j rests on box i when
    its bottom is i's top and their footprints overlap by a positive area; each box's bound
    is the mass of every box resting on it, directly or through others."""
    bx = b.boxes[:b.n]
    n = b.n
    on = np.zeros((n, n), dtype=bool)  # on[j, i]: j rests on i
    for j in range(n):
        for i in range(n):
            ox = min(bx[i, 0] + bx[i, 3], bx[j, 0] + bx[j, 3]) - max(bx[i, 0], bx[j, 0])
            oy = min(bx[i, 1] + bx[i, 4], bx[j, 1] + bx[j, 4]) - max(bx[i, 1], bx[j, 1])
            on[j, i] = bx[j, 2] == bx[i, 2] + bx[i, 5] and ox > 0 and oy > 0
    above = on.T.copy()  # above[i, j]: j rests on i, directly so far
    for _ in range(n):
        nxt = above | (above.astype(int) @ above.astype(int) > 0)
        if (nxt == above).all():
            break
        above = nxt
    return above.astype(float) @ b.mass[:n]


def random_bin(rng, n_items, limits: bool, rule=RULE):
    """Random feasible packing with densities in [0.5, 2] and (``limits``) a few fragile boxes
    (``max_load`` 5-60)."""
    b = Bin()
    for _ in range(n_items):
        item = rng.integers(1, 6, 3)
        m = float(np.prod(item)) * rng.uniform(0.5, 2.0)
        mask = rule.mask(b, item, mass=m)
        idx = np.flatnonzero(mask)
        if not len(idx):
            continue
        o, x, y = np.unravel_index(idx[rng.integers(len(idx))], mask.shape)
        cap = float(rng.uniform(5, 60)) if limits and rng.random() < 0.4 else None
        b.place(item, o, x, y, mass=m, max_load=cap)
    return b


# -- the Bin ---------------------------------------------------------------------------------
def test_bin_stores_max_load_and_keeps_it_through_copy_refine_grow():
    b = Bin()
    assert not b.limited()
    p = b.place((2, 2, 2), 0, 0, 0, mass=3.0, max_load=12.0)
    assert p.max_load == 12.0 and p.to_dict()["max_load"] == 12.0
    q = b.place((2, 2, 2), 0, 4, 0)
    assert q.max_load == math.inf and "max_load" not in q.to_dict()  # the default, unchanged
    assert b.limited() and b.copy().max_load[0] == 12.0
    assert b.refined(2).max_load[0] == 12.0 * 8 and b.refined(2).mass[0] == 3.0 * 8
    for i in range(70):  # past the initial capacity of 64
        b.place((1, 1, 1), 0, 5 + i % 5, (i // 5) % 10)
    assert b.max_load[0] == 12.0 and np.isinf(b.max_load[1:b.n]).all()
    assert b.n_limited == 1 and b.copy().limited() and b.refined(2).limited()
    b.set_max_load(1, 5.0)
    assert b.n_limited == 2
    b.set_max_load(0, math.inf)
    b.set_max_load(1, math.inf)
    assert not b.limited()
    c = Bin()
    c.place((1, 1, 1), 0, 0, 0, max_load=1.0)
    c.undo()
    assert not c.limited()
    with pytest.raises(ValueError, match="max_load"):
        Bin().place((1, 1, 1), 0, 0, 0, max_load=-1)


def test_mass_unit_is_one_cell_at_the_physics_density():
    assert mass_unit_kg() == pytest.approx(0.2)            # 10 cm cells, 200 kg/m³
    assert mass_unit_kg(0.01, 500.0) == pytest.approx(5e-4)


# -- load limits in the mask -----------------------------------------------------------------
def test_a_fragile_box_rejects_a_heavy_box_directly_and_through_another():
    b = Bin()
    b.place((4, 4, 2), 0, 0, 0, max_load=20)   # fragile carton: 20 units (4 kg at 0.2 kg)
    assert RULE.feasible(b, (4, 4, 1), 0, 0, 0)            # 16 ≤ 20
    assert not RULE.feasible(b, (4, 4, 2), 0, 0, 0)        # 32 > 20
    assert RULE.feasible(b, (4, 4, 2), 0, 0, 0, mass=20)   # a light one (exactly the limit)
    assert not RULE.mask(b, (4, 4, 2))[0, 0, 0] and RULE.mask(b, (4, 4, 2), mass=19)[0, 0, 0]
    assert NOLIM.feasible(b, (4, 4, 2), 0, 0, 0)
    b.place((4, 4, 1), 0, 0, 0)                 # 16 on it, a sturdy box in between
    # transitively: 4 more reach the fragile box through the middle one (20: ok), 8 do not
    assert RULE.feasible(b, (2, 2, 1), 0, 1, 1) and not RULE.feasible(b, (2, 2, 2), 0, 1, 1)
    assert not TREE.feasible(b, (2, 2, 2), 0, 1, 1)
    assert NOLIM.feasible(b, (2, 2, 2), 0, 1, 1)
    b.set_max_load(0, 24)                        # a sturdier carton accepts it
    assert RULE.feasible(b, (2, 2, 2), 0, 1, 1)


def test_the_load_follows_the_lever_split_of_a_bridge():
    """Plank across two posts, the left one fragile, limits on the tree's split
    (``load_bound=0``): a box over the left post puts more than the limit on it, the same box
    over the right post does not (section 3.2, eq. 2-3)."""
    b = Bin()
    b.place((2, 4, 3), 0, 0, 0, max_load=20)
    b.place((2, 4, 3), 0, 6, 0)
    b.place((8, 4, 1), 0, 0, 0)                  # 32: 16 on each post
    assert SPLIT.tree_of(b).load[:2] == pytest.approx([16, 16])
    # (2, 4, 2), mass 16: at x=0 the group (48) sits at x=3, the left post takes 32
    assert not SPLIT.feasible(b, (2, 4, 2), 0, 0, 0)
    # at x=6 it sits at x=5: the left post takes 16
    assert SPLIT.feasible(b, (2, 4, 2), 0, 6, 0)
    m = SPLIT.mask(b, (2, 4, 2))
    assert not m[0, 0, 0] and m[0, 6, 0]
    assert NOLIM.mask(b, (2, 4, 2))[0, 0, 0]


def test_the_bound_charges_each_post_the_whole_weight_above_it():
    """The default rule checks the bound over every split: the plank and anything on it
    count whole on the fragile post, wherever they stand on the plank."""
    b = Bin()
    b.place((2, 4, 3), 0, 0, 0, max_load=60)
    b.place((2, 4, 3), 0, 6, 0)
    b.place((8, 4, 1), 0, 0, 0)                  # 32 on the plank
    t = RULE.tree_of(b)
    assert t.upper[:3] == pytest.approx([32, 32, 0]) and t.load[:2] == pytest.approx([16, 16])
    # a box of 28 anywhere on the plank: 60, at the limit; 29: over, even over the far post
    for x in (0, 6):
        assert RULE.feasible(b, (2, 4, 2), 0, x, 0, mass=28)
        assert not RULE.feasible(b, (2, 4, 2), 0, x, 0, mass=29)
        assert SPLIT.feasible(b, (2, 4, 2), 0, 6, 0, mass=29)   # the split: 30.5 on it
    m = RULE.mask(b, (2, 4, 2), mass=29)
    assert not m[0, :7, 0].any() and NOLIM.mask(b, (2, 4, 2), mass=29)[0, 6, 0]
    assert m[0, 8, 0]                                          # on the floor past the plank
    # a box beside the plank, on the floor, is not above the post
    assert RULE.feasible(b, (2, 4, 2), 0, 0, 4, mass=100)
    # the bound follows place and undo
    b.place((2, 4, 2), 0, 6, 0, mass=10)
    assert b.tree.upper[:4] == pytest.approx([42, 42, 10, 0])
    b.undo()
    assert b.tree.upper[:3] == pytest.approx([32, 32, 0])


@pytest.mark.parametrize("rule", ["bound", "split"])
def test_mask_accepts_exactly_the_placements_that_keep_every_load_under_its_limit(rule):
    """Oracle: place the item at each LP the unlimited rule accepts; the limited rule accepts
    it iff every packed box's load stays within its ``max_load`` — the geometric bound
    (``upper_loads``) for the default rule, the tree's committed loads for ``load_bound=0``.
    Also mask = feasible, the tree's incremental bound is the oracle's and never below the
    tree's split, and some LPs are rejected for a load (the comparison is not vacuous)."""
    r = RULE if rule == "bound" else SPLIT
    loads = upper_loads if rule == "bound" else (lambda c: c.tree.load[:c.n])
    n_rejected = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        b = random_bin(rng, 25, limits=True, rule=r)
        assert r.tree_of(b).upper[:b.n] == pytest.approx(upper_loads(b))
        assert (b.tree.load[:b.n] <= b.tree.upper[:b.n] * (1 + 1e-9) + 1e-9).all()
        assert (loads(b) <= b.max_load[:b.n] * (1 + 1e-9) + 1e-12).all()
        for _ in range(3):
            item = rng.integers(1, 6, 3)
            mass = float(np.prod(item)) * rng.uniform(0.5, 2.0)
            m = r.mask(b, item, mass=mass)
            m0 = NOLIM.mask(b, item, mass=mass)
            assert not (m & ~m0).any()
            for o, x, y in np.argwhere(m0):
                if item[0] == item[1] and o == 1:
                    continue
                c = b.copy()
                c.place(item, o, x, y, mass=mass)
                ok = bool((loads(c)[:b.n] <= c.max_load[:b.n] * (1 + 1e-9) + 1e-12).all())
                assert bool(m[o, x, y]) == ok, (seed, o, x, y)
                assert c.tree.upper[:c.n] == pytest.approx(upper_loads(c))
                c.undo()                                  # U follows the undo
                assert c.tree.upper[:b.n] == pytest.approx(b.tree.upper[:b.n])
                assert r.feasible(b, item, o, x, y, mass=mass) == ok
                n_rejected += not ok
    assert n_rejected > 0


@pytest.mark.parametrize("seed", range(4))
def test_no_limits_no_change(seed):
    """With every max_load = inf the option changes nothing (the default behaviour)."""
    rng = np.random.default_rng(100 + seed)
    b = random_bin(rng, 25, limits=False)
    for _ in range(3):
        item = rng.integers(1, 6, 3)
        assert (RULE.mask(b, item) == NOLIM.mask(b, item)).all()


def test_lp_rescue_does_not_override_a_load_limit():
    """An LP the tree rejects for tipping and the whole-bin LP rescues is still rejected when
    the tree's load flow overloads a fragile box (``load_bound=0``; under the bound the same
    holds by construction, it is checked before the tree): the equilibrium LP knows no
    limits."""
    rng = np.random.default_rng(7)
    found = 0
    for _ in range(60):
        b = random_bin(rng, 20, limits=False)
        item = rng.integers(1, 6, 3)
        rescued = SPLIT.mask(b, item) & ~TREE.mask(b, item)
        for o, x, y in np.argwhere(rescued)[:3]:
            c = b.copy()
            c.place(item, o, x, y)
            i = int(np.argmax(c.tree.load[:b.n] - b.tree.load[:b.n]))  # a box under it
            lim = b.copy()
            lim.set_max_load(i, 0.99 * c.tree.load[i])   # just under what it would carry
            assert not SPLIT.feasible(lim, item, o, x, y) and not SPLIT.mask(lim, item)[o, x, y]
            lim.set_max_load(i, 1.01 * c.tree.load[i])
            assert SPLIT.feasible(lim, item, o, x, y)
            found += 1
        if found >= 3:
            break
    assert found >= 1


def test_non_uniform_masses_drive_the_tree():
    """The tree weighs each box by its stored mass: a heavy top on a light overhanging plank
    tips it, a heavy plank holds a top that tips a light one."""
    def scene(plank_mass):
        b = Bin()
        b.place((4, 4, 2), 0, 0, 0)                      # post, x in [0, 4]
        b.place((5, 4, 1), 0, 1, 0, mass=plank_mass)     # plank x in [1, 6], centroid 3.5
        return b

    for rule in (TREE, RULE):
        assert rule.feasible(scene(20), (1, 4, 1), 0, 5, 0)              # uniform: stands
        assert not rule.feasible(scene(20), (1, 4, 1), 0, 5, 0, mass=40)  # heavy top: tips
        assert not rule.feasible(scene(8), (1, 4, 1), 0, 5, 0)           # light plank: tips
        assert not rule.feasible(scene(20), (1, 4, 3), 0, 5, 0)           # uniform: tips
        assert rule.feasible(scene(100), (1, 4, 3), 0, 5, 0)              # dense plank: stands


# -- against Bullet --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ck():
    pytest.importorskip("pybullet")
    from bpp3d.stability.physics import PhysicsChecker

    with PhysicsChecker() as c:
        yield c


# (top item, its mass, the plank's mass, stable?): see test_non_uniform_masses_drive_the_tree
VERDICTS = [((1, 4, 1), 4, 20, True), ((1, 4, 1), 40, 20, False), ((1, 4, 1), 8, 20, False),
            ((1, 4, 1), 4, 8, False), ((1, 4, 3), 12, 20, False), ((1, 4, 3), 12, 100, True)]


@pytest.mark.parametrize("top,m_top,m_plank,stable", VERDICTS)
def test_mass_changes_the_verdict_and_bullet_agrees(ck, top, m_top, m_plank, stable):
    b = Bin()
    b.place((4, 4, 2), 0, 0, 0)
    b.place((5, 4, 1), 0, 1, 0, mass=m_plank)
    assert TREE.feasible(b, top, 0, 5, 0, mass=m_top) == stable
    assert RULE.feasible(b, top, 0, 5, 0, mass=m_top) == stable
    sc = ck.scene(b)
    assert sc.base_label.stable
    assert sc.label((np.array(top), 0, 5, 0), mass=m_top).stable == stable
    # the same placement as a whole sequence from the Bin: its stored masses reach Bullet
    c = b.copy()
    c.place(top, 0, 5, 0, mass=m_top)
    assert ck.check(c).stable == stable


def _loads(ck, places):
    b = Bin()
    for item, x, y, kw in places:
        b.place(item, 0, x, y, **kw)
    sc = ck.scene(b)
    assert sc.base_label.stable
    return RULE.tree_of(b).load[:b.n].copy(), sc.top_loads()


def test_tree_loads_match_bullet_contact_forces_on_determinate_stacks(ck):
    # two boxes of different densities side by side on a bridge box
    tree, bullet = _loads(ck, [((6, 4, 1), 0, 0, {}), ((3, 4, 2), 0, 0, {"mass": 30}),
                               ((3, 4, 2), 3, 0, {"mass": 6})])
    assert tree == pytest.approx([36, 0, 0]) and bullet == pytest.approx(tree, abs=0.36)
    # a tower: the bottom box carries both above it
    tree, bullet = _loads(ck, [((4, 4, 2), 0, 0, {}), ((4, 4, 1), 0, 0, {"mass": 5}),
                               ((2, 2, 2), 1, 1, {"mass": 30})])
    assert tree == pytest.approx([35, 30, 0]) and bullet == pytest.approx(tree, abs=0.35)


@pytest.mark.parametrize("m_top,x_top", [(60, 5), (5, 1)])
def test_tree_loads_match_bullet_on_a_bridge_within_its_indeterminacy(ck, m_top, x_top):
    """Plank on two posts with a box on it: the posts' total load is determinate and matches
    to 1%; the split between them is statically indeterminate (any pressure over the two
    contact patches balances), the tree takes the lever rule at the patch centres and Bullet
    its solver's choice, which moves by up to 8% of the load with the order the posts were
    added in (docs/results/physics.md): within 10% of the plank's group mass."""
    tree, bullet = _loads(ck, [((2, 4, 3), 0, 0, {}), ((2, 4, 3), 0 + 6, 0, {}),
                               ((8, 4, 1), 0, 0, {}), ((2, 4, 2), x_top, 0, {"mass": m_top})])
    G = 32 + m_top
    assert tree[0] + tree[1] == pytest.approx(G)
    assert bullet[0] + bullet[1] == pytest.approx(G, rel=0.01)
    assert bullet[2] == pytest.approx(m_top, rel=0.01)
    assert bullet[:2] == pytest.approx(tree[:2], abs=0.1 * G)


def test_the_split_can_miss_a_load_bullet_puts_on_and_the_bound_cannot(ck):
    """A plank of 100 on three posts in a row, the first one fragile (limit 20): the tree's
    split gives the middle post nearly all and the first one 0, so the split accepts the
    plank; Bullet puts about a third on each post, over the limit; the bound rejects it. A
    plank of 18 the bound accepts, and Bullet keeps it within the limit."""
    b = Bin()
    b.place((2, 4, 3), 0, 0, 0, max_load=20)
    b.place((2, 4, 3), 0, 4, 0)
    b.place((2, 4, 3), 0, 8, 0)
    assert SPLIT.feasible(b, (10, 4, 1), 0, 0, 0, mass=100)
    assert not RULE.feasible(b, (10, 4, 1), 0, 0, 0, mass=100)
    assert RULE.feasible(b, (10, 4, 1), 0, 0, 0, mass=18)
    for m, over in ((100, True), (18, False)):
        c = b.copy()
        c.place((10, 4, 1), 0, 0, 0, mass=m)
        assert SPLIT.tree_of(c).load[0] < 20
        sc = ck.scene(c)
        assert sc.base_label.stable
        bullet = sc.top_loads()[0]
        assert (bullet > 20 * 1.05) if over else (bullet <= 20), bullet


# -- item densities ----------------------------------------------------------------------------
def test_density_draws_and_the_env_weighs_with_them():
    from bpp3d.core.items import Density
    from bpp3d.env.env import OnlineBPPEnv

    rng = np.random.default_rng(0)
    m = Density(0.5, 2.0).masses([10.0, 20.0, 30.0], rng)
    assert ((m >= [5, 10, 15]) & (m <= [20, 40, 60])).all()
    state = np.random.default_rng(0).bit_generator.state
    r2 = np.random.default_rng(0)
    assert Density.of(2.0).masses([3.0], r2).tolist() == [6.0]
    assert r2.bit_generator.state == state  # a constant density draws nothing
    with pytest.raises(ValueError):
        Density(2.0, 1.0)
    env = OnlineBPPEnv(density=(0.5, 2.0))
    obs, _ = env.reset(seed=3)
    s = env.state
    ratio = s.masses / s.volumes
    assert ((ratio >= 0.5) & (ratio <= 2.0)).all() and ratio.std() > 0.1
    for i in range(4):
        o, x, y = np.argwhere(obs["mask"])[0]
        assert (obs["mask"] == RULE.mask(s.bin, s.sequence[i], mass=s.masses[i])).all()
        obs, *_ = env.step((o, x, y))
    assert s.bin.mass[:4] == pytest.approx(s.masses[:4])
    assert s.bin.volume[:4] == pytest.approx(s.volumes[:4])  # the reward stays by volume
    # no density: the same sequences as before (no extra draws), masses = volumes
    plain, uni = OnlineBPPEnv(), OnlineBPPEnv(density=1.0)
    plain.reset(seed=5)
    uni.reset(seed=5)
    assert plain.state.masses is None and (plain.state.sequence == uni.state.sequence).all()
    assert plain.state.mass(0) == uni.state.mass(0) == plain.state.volumes[0]
    env.reset(options={"sequence": [[2, 2, 2], [1, 1, 1]], "masses": [80.0, 1.0]})
    assert env.state.mass(0) == 80.0


# -- pallet limits ---------------------------------------------------------------------------
def test_pallet_max_weight_and_height():
    b = Bin()
    b.place((5, 5, 2), 0, 0, 0, mass=50)
    r = get_rule("stacking_tree:max_weight=70")
    assert r.mask(b, (2, 2, 2), mass=20).any() and not r.mask(b, (2, 2, 2), mass=21).any()
    assert r.feasible(b, (2, 2, 2), 0, 6, 6, mass=20)
    assert not r.feasible(b, (2, 2, 2), 0, 6, 6, mass=21)
    h = get_rule("stacking_tree:max_height=4")
    m = h.mask(b, (2, 2, 2))
    assert m[0, 0, 0] and m[0, 6, 6]                   # tops at 4 and 2
    assert not h.mask(b, (2, 2, 3))[0, 0, 0] and h.mask(b, (2, 2, 3))[0, 6, 6]
    assert not h.feasible(b, (2, 2, 3), 0, 0, 0) and h.feasible(b, (2, 2, 3), 0, 6, 6)
    assert (get_rule("stacking_tree:max_height=10").mask(b, (2, 2, 3))
            == RULE.mask(b, (2, 2, 3))).all()


def test_pallet_centre_of_mass_rectangle():
    b = Bin()
    b.place((4, 5, 2), 0, 0, 0, mass=40)                # centre x = 2; floor free at y ≥ 5
    r = get_rule("stacking_tree:com_x0=3,com_x1=7")
    m = r.mask(b, (2, 2, 2), mass=40)
    # the pallet's centre x = (40·2 + 40·(x + 1)) / 80 ∈ [3, 7]  ⇔  x ≥ 3
    assert m[0, 3, 5] and not m[0, 2, 5] and m[0, 8, 5]
    assert (m == (RULE.mask(b, (2, 2, 2), mass=40) * (np.arange(10) >= 3)[None, :, None])).all()
    assert r.feasible(b, (2, 2, 2), 0, 3, 5, mass=40)
    assert not r.feasible(b, (2, 2, 2), 0, 2, 5, mass=40)
    # a light item cannot pull the centre across: nowhere feasible
    assert not r.mask(b, (1, 1, 1), mass=1).any()
    assert not r.mask(b, (1, 1, 1), mass=1.0)[0, 9, 9]
    with pytest.raises(ValueError, match="pallet"):
        get_rule("stacking_tree:com_x0=5,com_x1=4")


def test_load_limits_reach_the_drift_lattice():
    """With ``drift`` the rule checks the bin refined k×: limits scale with the masses."""
    b = Bin()
    b.place((4, 4, 2), 0, 0, 0, max_load=20)
    drift = get_rule("stacking_tree:drift=0.5")
    assert drift.drift_lattice()[0] > 1                     # a refined bin is checked
    assert drift.feasible(b, (2, 2, 1), 0, 1, 1, mass=20)
    assert not drift.feasible(b, (2, 2, 1), 0, 1, 1, mass=21)
    assert get_rule("stacking_tree:drift=0.5,load_limits=0").feasible(b, (2, 2, 1), 0, 1, 1,
                                                                      mass=21)


def test_recorded_placements_carry_drawn_masses_only():
    from bpp3d.agents.registry import get_policy
    from bpp3d.env.env import OnlineBPPEnv
    from bpp3d.evaluate import run_episode

    seq = np.array([[2, 2, 2], [3, 2, 1], [1, 1, 4]], dtype=np.int32)
    vol = np.prod(seq.astype(float), axis=1)
    plain = run_episode(OnlineBPPEnv(), get_policy("dblf"), seq, vol, record=True)
    assert plain.placements and all("mass" not in p for p in plain.placements)
    env = OnlineBPPEnv(density=(0.5, 2.0))
    dense = run_episode(env, get_policy("dblf"), seq, vol, record=True, seed=1)
    assert [p["mass"] for p in dense.placements] == pytest.approx(
        env.state.masses[:len(dense.placements)].tolist())
