"""Bin model invariants (section 3.1): no overlap, no floating box, height map = max tops."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bpp3d.core.bin import Bin, InfeasiblePlacement, check_bin_size

from helpers import random_bin, voxels


def heightmap_from_boxes(b):
    hm = np.zeros((b.L, b.W), dtype=np.int32)
    for x, y, z, a, bb, c in b.boxes[: b.n]:
        hm[x:x + a, y:y + bb] = np.maximum(hm[x:x + a, y:y + bb], z + c)
    return hm


def test_place_at_max_height_and_update():
    b = Bin(10, 10, 10)
    p = b.place((3, 2, 4), 0, 0, 0)
    assert p.pos == (0, 0, 0) and p.size == (3, 2, 4)
    p2 = b.place((2, 5, 1), 1, 2, 1)  # o=1: 5 along x, 2 along y, covers x 2..6, y 1..2
    assert p2.size == (5, 2, 1) and p2.pos == (2, 1, 4)
    assert b.heightmap[2:7, 1:3].tolist() == [[5, 5]] * 5
    assert b.heightmap[0, 0] == 4 and b.heightmap[0, 2] == 0
    assert b.utilization == pytest.approx((24 + 10) / 1000)


@pytest.mark.parametrize("args", [((3, 3, 3), 0, 8, 0), ((3, 3, 3), 0, -1, 0),
                                  ((2, 4, 3), 1, 0, 9), ((4, 2, 3), 1, 9, 0), ((3, 3, 11), 0, 0, 0),
                                  ((3, 3, 3), 2, 0, 0)])
def test_out_of_bin_is_infeasible(args):
    b = Bin()
    assert not b.fits(*args)
    with pytest.raises(InfeasiblePlacement):
        b.place(*args)


def test_over_the_top_is_infeasible():
    b = Bin(10, 10, 10)
    b.place((5, 5, 5), 0, 0, 0)
    b.place((5, 5, 5), 0, 0, 0)
    assert not b.fits((1, 1, 1), 0, 0, 0)
    with pytest.raises(InfeasiblePlacement, match="over"):
        b.place((1, 1, 1), 0, 4, 4)


@pytest.mark.parametrize("size", [(5, 5, 5), (200, 200, 200), (100, 100, 100), (7, 13, 50)])
def test_bin_sizes(size):
    b = Bin(*size)
    b.place((5, 5, 5), 0, 0, 0)
    assert b.heightmap.shape == size[:2]


@pytest.mark.parametrize("size", [(4, 10, 10), (10, 201, 10), (10, 10, 0), (10.5, 10, 10)])
def test_bad_bin_sizes(size):
    with pytest.raises(ValueError):
        Bin(*size)
    with pytest.raises(ValueError):
        check_bin_size(size)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["none", "heuristic", "centroid"]))
def test_invariants_random_packing(seed, rule):
    b = random_bin(np.random.default_rng(seed), n_items=30, rule=rule)
    g = voxels(b)
    assert g.max() <= 1, "boxes overlap"
    assert (heightmap_from_boxes(b) == b.heightmap).all()
    assert b.packed_volume == pytest.approx(g.sum())
    for x, y, z, a, bb, c in b.boxes[: b.n]:
        assert 0 <= x and x + a <= b.L and 0 <= y and y + bb <= b.W and z + c <= b.H
        if z > 0:  # not floating: something right beneath part of the bottom face
            assert g[x:x + a, y:y + bb, z - 1].any(), "floating box"


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 10))
def test_undo_restores_state(seed, k):
    rng = np.random.default_rng(seed)
    b = random_bin(rng, n_items=15)
    hm0, n0, v0 = b.heightmap.copy(), b.n, b.packed_volume
    c = b.copy()
    extra = random_bin(rng, n_items=0)  # keeps rng use identical across branches
    del extra
    placed = 0
    for _ in range(k):
        item = rng.integers(1, 6, 3)
        o, x, y = int(rng.integers(2)), int(rng.integers(10)), int(rng.integers(10))
        if b.fits(item, o, x, y):
            b.place(item, o, x, y)
            placed += 1
    for _ in range(placed):
        b.undo()
    assert b.n == n0 and (b.heightmap == hm0).all() and b.packed_volume == pytest.approx(v0)
    assert (c.heightmap == hm0).all() and c.n == n0


def test_copy_is_independent():
    b = Bin()
    b.place((2, 2, 2), 0, 0, 0)
    c = b.copy()
    c.place((2, 2, 2), 0, 0, 0)
    c.undo()
    c.undo()
    assert b.n == 1 and b.heightmap[0, 0] == 2 and c.n == 0 and c.heightmap.max() == 0
    with pytest.raises(IndexError):
        c.undo()


def test_growth_beyond_initial_capacity():
    b = Bin(200, 200, 10)
    for i in range(100):
        b.place((1, 1, 1), 0, i, 0)
    assert b.n == 100 and b.heightmap[:100, 0].sum() == 100
