"""PyBullet physics reference: known scenes, determinism, placement-file validation."""

import json

import numpy as np
import pytest

pytest.importorskip("pybullet")

from bpp3d.core.bin import Bin  # noqa: E402
from bpp3d.stability.physics import (PhysicsChecker, PhysicsRule, PlacementError,  # noqa: E402
                                     load_placements_jsonl, validate_placements)
from bpp3d.stability.rules import RULES, get_rule  # noqa: E402

from helpers import random_bin  # noqa: E402


@pytest.fixture(scope="module")
def ck():
    with PhysicsChecker() as c:
        yield c


def P(x, y, z, a, b, c, **kw):
    return {"item": [a, b, c], "size": [a, b, c], "pos": [x, y, z], "orientation": 0, **kw}


# -- known scenes ------------------------------------------------------------------------
def test_floor_and_centred_and_bridge_are_stable(ck):
    assert ck.check([[2, 2, 0, 3, 4, 2]]).stable
    assert ck.check([[0, 0, 0, 6, 6, 2], [1, 1, 2, 4, 4, 3]]).stable
    bridge = [[0, 0, 0, 2, 4, 2], [4, 0, 0, 2, 4, 2], [0, 0, 2, 6, 4, 1]]
    r = ck.check(bridge)
    assert r.stable and r.max_displacement < 0.05 and r.max_tilt_deg < 1


def test_overhang_outside_support_tips(ck):
    # support x in [0, 4]; the top box's centroid at x = 5 (1 cell outside) and 4.5
    for x in (3, 2):
        top = [x, 0, 2, 5, 4, 2] if x == 2 else [x, 0, 2, 4, 4, 2]
        r = ck.check([[0, 0, 0, 4, 4, 2], top])
        assert r.first_unstable == 1 and r.moved_item == 1
        assert r.max_tilt_deg > ck.tilt_tol_deg or r.max_displacement > ck.pos_tol


def test_overhang_just_inside_is_stable():
    # a grid twice as fine (cell 5 cm): centroid 0.5 fine cell = 0.25 coarse cell inside
    with PhysicsChecker(cell_size=0.05) as c:
        assert c.check([[0, 0, 0, 8, 8, 4], [4, 0, 4, 7, 8, 4]]).stable   # centroid 7.5 < 8
        assert not c.check([[0, 0, 0, 8, 8, 4], [5, 0, 4, 7, 8, 4]]).stable  # 8.5 > 8


def test_load_tips_an_overhanging_lower_item(ck):
    S, A = P(0, 0, 0, 4, 4, 2), P(1, 0, 2, 5, 4, 1)   # A's centroid 0.5 cell inside S
    assert ck.check([S, A]).stable
    light = ck.check([S, A, P(5, 0, 3, 1, 4, 1, mass=4.0)])
    assert light.stable
    heavy = ck.check([S, A, P(5, 0, 3, 1, 4, 1, mass=40.0)])  # joint centroid past S's edge
    assert heavy.first_unstable == 2 and 1 in heavy.moved_items
    # uniform density, a bigger load: same via the candidate API, A (index 1) tips
    b = Bin(10, 10, 10)
    b.place((4, 4, 2), 0, 0, 0)
    b.place((5, 4, 1), 0, 1, 0)
    assert get_rule("centroid").feasible(b, (2, 4, 3), 0, 4, 0)  # the new item alone is fine
    sc = ck.scene(b)
    assert sc.base_label.stable
    lab = sc.label(((2, 4, 3), 0, 4, 0))
    assert not lab.stable and 1 in lab.moved_items
    assert sc.label(((1, 4, 1), 0, 5, 0)).stable
    assert not sc.label(((1, 4, 1), 0, 5, 0), mass=40).stable


def test_walls_catch_a_leaning_box():
    # centroid 0.5 cell past the support's edge, touching the wall at x = 6
    boxes = [[0, 0, 0, 4, 6, 2], [3, 0, 2, 3, 6, 4]]
    with PhysicsChecker() as c:
        assert c.check(boxes).first_unstable == 1
    with PhysicsChecker(walls=True) as c:
        with pytest.raises(ValueError):
            c.check(boxes)
        r = c.check(boxes, bin_size=(6, 6, 8))
    assert r.stable and r.max_displacement < 0.05  # leans on the wall, barely moves


# -- determinism and candidate labelling -------------------------------------------------
def test_deterministic(ck):
    b = random_bin(np.random.default_rng(3), n_items=18)
    r1, r2 = ck.check(b), ck.check(b)
    assert (r1.first_unstable, r1.moved_item, r1.max_displacement, r1.step_displacement,
            r1.step_tilt_deg, r1.step_steps) == \
           (r2.first_unstable, r2.moved_item, r2.max_displacement, r2.step_displacement,
            r2.step_tilt_deg, r2.step_steps)
    sc = ck.scene(b)
    fit = [tuple(int(v) for v in t) for t in np.argwhere(get_rule("none").mask(b, (2, 2, 2)))]
    c1, c2 = ((2, 2, 2),) + fit[0], ((2, 2, 2),) + fit[-1]
    a, _, again = sc.label(c1), sc.label(c2), sc.label(c1)
    assert (a.stable, a.max_displacement, a.max_tilt_deg, a.steps) == \
           (again.stable, again.max_displacement, again.max_tilt_deg, again.steps)
    with pytest.raises(ValueError, match="overlaps"):
        sc.label(list(b.boxes[0]))


def test_physics_rule_mask():
    assert "physics" in RULES
    b = Bin(6, 6, 6)
    b.place((3, 3, 2), 0, 0, 0)
    rule = get_rule("physics")
    assert isinstance(rule, PhysicsRule)
    try:
        m = rule.mask(b, (3, 3, 1))
        assert m.shape == (2, 6, 6) and m.dtype == np.uint8
        assert m[0, 0, 0] and m[0, 1, 1] and m[0, 3, 3]   # on the box / on the floor
        assert not m[0, 2, 0] and not m[0, 0, 2]            # centroid 0.5 cell outside
        assert not m[0, 4].any() and not m[1, :, 4:].any()  # leaves the bin
        assert rule.feasible(b, (3, 3, 1), 0, 1, 1) and not rule.feasible(b, (3, 3, 1), 0, 2, 0)
    finally:
        rule.close()


# -- validation --------------------------------------------------------------------------
def test_validate_placements():
    ok = [P(0, 0, 0, 4, 4, 2), P(0, 0, 2, 2, 2, 2), P(4, 0, 0, 2, 2, 1)]
    validate_placements((10, 10, 10), ok)
    cases = [
        ([P(0, 0, 0, 4, 4, 2), P(2, 2, 1, 2, 2, 2)], "placement 1: overlaps placement 0"),
        ([P(0, 0, 0, 4, 4, 2), P(5, 5, 2, 2, 2, 2)], "placement 1: floats"),
        ([P(0, 0, 0, 4, 4, 2), P(4, 0, 2, 2, 2, 2)], "placement 1: floats"),  # edge contact
        ([P(0, 0, 0, 4, 4, 2), P(8, 0, 0, 3, 2, 2)], "placement 1: .*leaves the bin"),
        ([P(0, 0, 0, 4, 4, 2), P(0, 0, 9, 1, 1, 2)], "placement 1: .*leaves the bin"),
        ([P(0, 0, 0, 4, 4, 2), P(0, 0, 2, 0, 1, 1)], "placement 1: non-positive size"),
        ([P(0, 0, 0, 4, 4, 2), P(0, 0, 2, 1, 1, 1), P(5, 5, 1, 1, 1, 1)], "placement 2: floats"),
        ([P(0, 0, 1, 2, 2, 1), P(0, 0, 0, 2, 2, 1)], "placement 0: floats"),
    ]
    bad_orient = P(0, 0, 0, 3, 2, 1)
    bad_orient["orientation"] = 1
    cases.append(([bad_orient], "placement 0: size .* orientation"))
    for pl, msg in cases:
        with pytest.raises(PlacementError, match=msg):
            validate_placements((10, 10, 10), pl)


def test_load_placements_jsonl(tmp_path):
    b = Bin(10, 10, 10)
    b.place((4, 4, 2), 0, 0, 0)
    b.place((2, 3, 2), 1, 1, 1)
    rec = {"bin": [10, 10, 10], "placements": [p.to_dict() for p in b.placements()],
           "utilization": b.utilization}
    f = tmp_path / "p.jsonl"
    f.write_text(json.dumps(rec) + "\n\n" + json.dumps(rec) + "\n")
    recs = load_placements_jsonl(f)
    assert len(recs) == 2 and recs[0]["bin"] == (10, 10, 10)
    with PhysicsChecker() as c:
        assert c.check(recs[0]["placements"]).stable
    for text, msg in [("{not json", r"p.jsonl:2: invalid JSON"),
                      ('{"placements": []}', r"p.jsonl:2: missing 'bin'"),
                      ('{"bin": [10, 10], "placements": []}', r"p.jsonl:2: 'bin'"),
                      (json.dumps({"bin": [10, 10, 10], "placements": [P(0, 0, 3, 1, 1, 1)]}),
                       r"p.jsonl:2: placement 0: floats")]:
        f.write_text(json.dumps(rec) + "\n" + text + "\n")
        with pytest.raises(PlacementError, match=msg):
            load_placements_jsonl(f)


def test_load_beyond_contact_centre_tips_the_plank(ck):
    """The scene of test_stacking_tree's single-support case: physics agrees with the tree."""
    post, plank = [0, 0, 0, 3, 2, 2], [0, 0, 2, 4, 2, 1]
    assert ck.check([post, plank, [2, 0, 3, 3, 2, 2]]).stable
    r = ck.check([post, plank, [2, 0, 3, 3, 2, 4]])
    assert r.first_unstable == 2


@pytest.mark.parametrize("w, x, stands", [(21, 39, False), (20, 39, True)])
def test_default_margin_is_a_length_on_a_fine_grid(w, x, stands):
    """At 1 cm cells the default hull margin is 6 mm (0.6 cell), not 0.06 cell (0.6 mm): a box
    whose centroid is 5 mm inside its support's edge is rejected, where 0.06 cell would take
    it, and Bullet tips it over; 1 cm inside, every margin takes it and it stands."""
    b = Bin(100, 100, 100)
    b.place((50, 50, 20), 0, 0, 0)
    item = (w, 20, 10)
    rule = get_rule("stacking_tree")
    assert rule.margin_on(b) == pytest.approx(0.6) and rule.margin_on(Bin(10, 10, 10)) == 0.06
    assert get_rule("stacking_tree:margin=0.06").feasible(b, item, 0, x, 10)
    assert rule.feasible(b, item, 0, x, 10) is stands
    assert bool(rule.mask(b, item)[0, x, 10]) is stands
    c = b.copy()
    c.place(item, 0, x, 10)
    with PhysicsChecker.for_bin(100) as fine:
        assert fine.check(c.boxes[:c.n]).stable is stands
