"""Drift-robust feasibility (``stacking_tree:drift=D``): known answers with Bullet on the
drifted poses, and the mask against an explicit check of every offset of its lattice."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bpp3d.core.bin import Bin
from bpp3d.stability.rules import StackingTreeRule, get_rule


def test_a_box_at_the_edge_of_its_support_is_rejected_at_drift_and_accepted_without():
    """A 3-cell box 2 cells onto a 4-cell support: its centroid is 0.5 cell inside the edge.
    Drifted by half a cell towards the edge it sits on the edge."""
    b = Bin(10, 10, 10)
    b.place((4, 4, 2), 0, 0, 0)
    item = (3, 2, 1)
    assert get_rule("stacking_tree").feasible(b, item, 0, 2, 0)
    assert get_rule("stacking_tree:drift=0.25").mask(b, item)[0, 2, 0] == 1
    assert get_rule("stacking_tree:drift=0.5").mask(b, item)[0, 2, 0] == 0
    assert not get_rule("stacking_tree:drift=0.5").feasible(b, item, 0, 2, 0)
    # Bullet, on the real poses (10 cm cells): planned it stands, drifted 5 cm it tips
    from bpp3d.stability.physics import check_real_poses

    support = [0, 0, 0, 40, 40, 20]
    assert check_real_poses([support, [20, 0, 20, 30, 20, 10]]).stable
    assert check_real_poses([support, [25, 0, 20, 30, 20, 10]]).moved_item == 1


def test_the_floor_and_the_walls_do_not_count_as_drift():
    b = Bin(10, 10, 10)
    m = get_rule("stacking_tree:drift=0.5").mask(b, (3, 3, 3))
    assert m[:, :8, :8].all()  # on the floor every placement stands, against a wall too


def test_landing_judges_a_drift_onto_a_taller_neighbour_where_the_box_comes_down():
    """A 3-cell box on the floor beside a 4-cell-tall stack. Drifted half a cell towards the
    stack it comes down on the stack's edge: ``drift`` alone leaves that offset to the
    corrections, ``landing=1`` judges it there and rejects the placement."""
    b = Bin(10, 10, 10)
    b.place((4, 4, 4), 0, 0, 0)
    item = (3, 3, 1)
    assert get_rule("stacking_tree:drift=0.5").mask(b, item)[0, 4, 0] == 1
    assert get_rule("stacking_tree:drift=0.5,landing=1").mask(b, item)[0, 4, 0] == 0
    assert not get_rule("stacking_tree:drift=0.5,landing=1").feasible(b, item, 0, 4, 0)
    assert get_rule("stacking_tree:drift=0.5,landing=1").mask(b, item)[0, 5, 0] == 1
    assert get_rule("stacking_tree:landing=1").mask(b, item)[0, 4, 0] == 1  # no drift: no-op
    from bpp3d.stability.physics import check_real_poses

    stack = [0, 0, 0, 40, 40, 40]
    assert check_real_poses([stack, [40, 0, 0, 30, 30, 10]]).stable
    assert check_real_poses([stack, [35, 0, 40, 30, 30, 10]]).moved_item == 1


def _scene(seed: int, steps: int) -> tuple[Bin, tuple[int, int, int]]:
    rng = np.random.default_rng(seed)
    rule = get_rule("stacking_tree")
    b = Bin(10, 10, 10)
    for _ in range(steps):
        item = tuple(int(v) for v in rng.integers(1, 6, 3))
        m = rule.mask(b, item)
        idx = np.argwhere(m)
        if not len(idx):
            break
        o, x, y = idx[rng.integers(len(idx))]
        b.place(item, o, x, y)
    return b, tuple(int(v) for v in rng.integers(1, 6, 3))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 14), st.sampled_from([0.5, 1.0]))
def test_robust_mask_holds_at_every_offset_of_its_lattice(seed, steps, drift):
    """Every LP the drift rule accepts is feasible, under the plain rule, at each offset of
    the lattice (bin refined k×, box shifted j/k cell, |j| ≤ J) where it lands at the same
    height — checked one placement at a time with ``feasible``, not with the mask."""
    b, item = _scene(seed, steps)
    rule = get_rule(f"stacking_tree:drift={drift}")
    plain = get_rule("stacking_tree")
    m = rule.mask(b, item)
    assert (m <= plain.mask(b, item)).all()
    k, J = rule.drift_lattice()
    fine = b.refined(k)
    fine_rule = StackingTreeRule(margin=plain.margin * k)
    fitem = tuple(v * k for v in item)
    rng = np.random.default_rng(seed)
    acc = np.argwhere(m)
    for o, x, y in acc[rng.permutation(len(acc))[:6]]:
        a, bb = (item[0], item[1]) if o == 0 else (item[1], item[0])
        z0 = fine.z_at(k * x, k * y, a * k, bb * k)
        for jx in range(-J, J + 1):
            for jy in range(-J, J + 1):
                X, Y = k * x + jx, k * y + jy
                if not (0 <= X <= fine.L - a * k and 0 <= Y <= fine.W - bb * k):
                    continue
                if fine.z_at(X, Y, a * k, bb * k) != z0:
                    continue
                assert fine_rule.feasible(fine, fitem, int(o), X, Y), (o, x, y, jx, jy)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 14))
def test_landing_mask_holds_at_every_offset_whatever_the_height(seed, steps):
    """With ``landing=1`` every accepted LP is feasible, under the plain rule, at every
    offset of the lattice inside the bin, at the height where the box comes down there."""
    b, item = _scene(seed, steps)
    rule = get_rule("stacking_tree:drift=0.5,landing=1")
    m = rule.mask(b, item)
    assert (m <= get_rule("stacking_tree:drift=0.5").mask(b, item)).all()
    k, J = rule.drift_lattice()
    fine = b.refined(k)
    fine_rule = StackingTreeRule(margin=get_rule("stacking_tree").margin * k)
    fitem = tuple(v * k for v in item)
    rng = np.random.default_rng(seed)
    acc = np.argwhere(m)
    for o, x, y in acc[rng.permutation(len(acc))[:6]]:
        a, bb = (item[0], item[1]) if o == 0 else (item[1], item[0])
        for jx in range(-J, J + 1):
            for jy in range(-J, J + 1):
                X, Y = k * x + jx, k * y + jy
                if 0 <= X <= fine.L - a * k and 0 <= Y <= fine.W - bb * k:
                    assert fine_rule.feasible(fine, fitem, int(o), X, Y), (o, x, y, jx, jy)


def test_drift_rule_in_env_and_evaluate():
    from bpp3d.env.env import OnlineBPPEnv

    env = OnlineBPPEnv(bin_size=(10, 10, 10), sequences="rs", stability="stacking_tree:drift=0.5")
    obs, _ = env.reset(seed=0)
    plain = OnlineBPPEnv(bin_size=(10, 10, 10), sequences="rs")
    pobs, _ = plain.reset(seed=0)
    assert (obs["mask"] <= pobs["mask"]).all()
    with pytest.raises(ValueError, match="drift"):
        get_rule("stacking_tree:drift=-1")


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 14),
       st.sampled_from(["stacking_tree", "stacking_tree:drift=2", "stacking_tree:drift=0.5",
                        "stacking_tree:lp=0"]))
def test_mask_on_some_lps_is_the_full_mask_there(seed, steps, name):
    """``mask(..., only=S)`` — how the service asks the fine twin about the grid's LPs — is
    the full mask on S and 0 elsewhere."""
    b, item = _scene(seed, steps)
    rule = get_rule(name)
    only = np.random.default_rng(seed).random((2, 10, 10)) < 0.3
    full = rule.mask(b, item)
    part = rule.mask(b, item, only=only)
    np.testing.assert_array_equal(part, full & only)
