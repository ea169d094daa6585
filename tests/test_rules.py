"""Feasibility rules: mask ⇔ feasibility, the reference oracle, known-answer scenes."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bpp3d.core.bin import Bin
from bpp3d.stability.reference import reference_mask
from bpp3d.stability.rules import compute_mask, get_rule, heuristic_rule

from helpers import random_bin

RULES = ["none", "heuristic", "centroid"]


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(RULES), st.sampled_from(RULES))
def test_mask_equals_reference(seed, rule, scene_rule):
    rng = np.random.default_rng(seed)
    b = random_bin(rng, n_items=int(rng.integers(0, 30)), rule=scene_rule)
    item = rng.integers(1, 6, 3)
    assert (get_rule(rule).mask(b, item) == reference_mask(b, item, rule)).all()


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(RULES))
def test_mask_iff_feasible_single(seed, rule):
    rng = np.random.default_rng(seed)
    b = random_bin(rng, n_items=20)
    item = rng.integers(1, 6, 3)
    r = get_rule(rule)
    m = r.mask(b, item)
    for o in (0, 1):
        for x in range(10):
            for y in range(10):
                assert bool(m[o, x, y]) == r.feasible(b, item, o, x, y)


def test_mask_100_matches_reference_sample(rng):
    b = random_bin(rng, size=(100, 100, 100), n_items=25)
    item = np.array([30, 20, 20])
    for rule in ("none", "heuristic"):
        m = get_rule(rule).mask(b, item)
        r = get_rule(rule)
        for o, x, y in zip(rng.integers(0, 2, 300), rng.integers(0, 100, 300),
                           rng.integers(0, 100, 300)):
            assert bool(m[o, x, y]) == r.feasible(b, item, o, x, y)


def test_orientation_1_swaps_footprint():
    b = Bin(10, 10, 10)
    m = compute_mask(b, (7, 2, 1), "none")
    assert m[0, :4, :9].all() and not m[0, 4:].any() and not m[0, :, 9].any()
    assert m[1, :9, :4].all() and not m[1, :, 4:].any()


def test_centroid_known_scenes():
    b = Bin(10, 10, 10)
    b.place((4, 4, 2), 0, 0, 0)
    rule = get_rule("centroid")
    # 4x4 item over the support shifted by 1: centroid at (3, 2) inside support [0,4]x[0,4]
    assert rule.feasible(b, (4, 4, 1), 0, 1, 0)
    # shifted by 2: centroid at x=4, on the support's edge -> unstable equilibrium ...
    assert not rule.feasible(b, (4, 4, 1), 0, 2, 0)
    # ... admitted with margin 0; a 0.25 margin keeps shift 1 (1 cell inside), not more
    assert get_rule("centroid", margin=0.0).feasible(b, (4, 4, 1), 0, 2, 0)
    assert get_rule("centroid", margin=0.25).feasible(b, (4, 4, 1), 0, 1, 0)
    assert not get_rule("centroid", margin=1.5).feasible(b, (4, 4, 1), 0, 1, 0)
    assert not rule.feasible(b, (4, 4, 1), 0, 3, 0)
    # heuristic: shifted by 1 gives 75% support, 2 corners -> unstable
    assert not get_rule("heuristic").feasible(b, (4, 4, 1), 0, 1, 0)


def test_centroid_bridge_over_two_supports():
    b = Bin(10, 10, 10)
    b.place((2, 4, 3), 0, 0, 0)
    b.place((2, 4, 3), 0, 4, 0)
    rule = get_rule("centroid")
    # a 6x4 plank across a gap: centroid (3, 2) lies between supports, inside their hull
    assert rule.feasible(b, (6, 4, 1), 0, 0, 0)
    # heuristic: 16/24 = 67% supported with all 4 corners -> feasible under 60/80/95
    assert get_rule("heuristic").feasible(b, (6, 4, 1), 0, 0, 0)
    # ... but not with 70% required for 4 corners
    assert not heuristic_rule(0.7, 0.8, 0.95).feasible(b, (6, 4, 1), 0, 0, 0)
    # plank on the right support only (x in [4, 6]), centroid x = 7 over the void -> unstable
    assert not rule.feasible(b, (6, 4, 1), 0, 4, 0)
    # shifted so the centroid (x = 5) is over the right support -> stable
    assert rule.feasible(b, (6, 4, 1), 0, 2, 0)


def test_centroid_diagonal_supports_hull():
    b = Bin(10, 10, 10)
    b.place((1, 1, 2), 0, 0, 0)
    b.place((1, 1, 2), 0, 3, 3)
    rule = get_rule("centroid")
    # 4x4 item on two diagonal 1x1 posts: hull is a thin diagonal band through the centroid
    assert rule.feasible(b, (4, 4, 1), 0, 0, 0)
    b2 = Bin(10, 10, 10)
    b2.place((1, 1, 2), 0, 0, 0)
    b2.place((1, 1, 2), 0, 3, 0)
    # two posts along one edge: the hull is the strip y in [0, 1], centroid y = 2 outside
    assert not rule.feasible(b2, (4, 4, 1), 0, 0, 0)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.0, 0.1, 0.3, 0.5, 1.0]))
def test_centroid_margin_matches_reference(seed, margin):
    rng = np.random.default_rng(seed)
    b = random_bin(rng, n_items=int(rng.integers(0, 30)))
    item = rng.integers(1, 6, 3)
    assert (get_rule("centroid", margin=margin).mask(b, item)
            == reference_mask(b, item, "centroid", margin=margin)).all()


def test_floor_always_stable_and_unknown_rule():
    b = Bin()
    assert get_rule("heuristic").mask(b, (5, 5, 5)).sum() == 2 * 36
    with pytest.raises(ValueError, match="unknown stability rule"):
        get_rule("magic")
    with pytest.raises(ValueError):
        heuristic_rule(1.5)


def test_item_bigger_than_bin_has_empty_mask():
    assert compute_mask(Bin(), (11, 2, 2), "none")[0].sum() == 0
    assert compute_mask(Bin(), (11, 2, 2), "none")[1].sum() == 0
    assert compute_mask(Bin(), (2, 2, 11), "none").sum() == 0


def test_rule_options_in_name():
    r = get_rule("stacking_tree:margin=0.25")
    assert r.margin == 0.25
    assert list(get_rule("heuristic:r4=0.5,r3=0.85,r_any=0.95").params) == [0.5, 0.85, 0.95]
    for bad in ("centroid:margin", "centroid:margin=abc", "centroid:size=3"):
        with pytest.raises(ValueError, match="rule"):
            get_rule(bad)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([20, 30, 50]))
def test_default_tree_margin_is_the_scaled_explicit_one(seed, side):
    """On a bin ``side`` cells long the default stacking tree is the tree with
    ``margin = 0.06 · side / 10`` cells (a length), in its mask and single-LP verdicts; on
    10 cells it is 0.06 itself."""
    rng = np.random.default_rng(seed)
    b = random_bin(rng, size=(side, side, side), n_items=int(rng.integers(3, 20)),
                   rule="stacking_tree")
    item = rng.integers(1, 6, 3) * (side // 10)
    auto, set_ = get_rule("stacking_tree"), get_rule(f"stacking_tree:margin={0.06 * side / 10!r}")
    m = auto.mask(b.copy(), item)
    assert (m == set_.mask(b.copy(), item)).all()
    for o, x, y in zip(rng.integers(0, 2, 40), rng.integers(0, side, 40),
                       rng.integers(0, side, 40)):
        assert auto.feasible(b, item, int(o), int(x), int(y)) == bool(m[o, x, y])
    assert get_rule("stacking_tree").margin_on(Bin(10, 10, 10)) == 0.06


def test_a_rule_pickled_before_the_scaled_margin_keeps_its_cells(rng):
    """A stacking tree unpickled from a checkpoint of before (no ``margin_set``) masks as the
    rule with that margin in cells did."""
    import pickle

    b = random_bin(rng, size=(100, 100, 100), n_items=15, rule="stacking_tree")
    old = get_rule("stacking_tree")
    del old.__dict__["margin_set"]
    old = pickle.loads(pickle.dumps(old))
    item = np.array([30, 20, 20])
    assert old.margin_on(b) == 0.06
    assert (old.mask(b.copy(), item) == get_rule("stacking_tree:margin=0.06").mask(b.copy(),
                                                                                  item)).all()
