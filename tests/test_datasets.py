"""Tests for item sets and RS / CUT-1 / CUT-2 data sets (paper sections 4.2, 5.4)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bpp3d.core import datasets as D
from bpp3d.core.datasets import DatasetError, SequenceSet
from bpp3d.core.items import (
    NONUNIT_SIDES_FRAC,
    item_set,
    item_set_true,
    to_grid,
)

# ----------------------------------------------------------------------------- item sets


@pytest.mark.parametrize("res", [10, 100])
def test_item_set_125(res):
    s = item_set("125", (res, res, res))
    assert s.shape == (125, 3) and s.dtype == np.int32
    u = res // 10
    assert set(np.unique(s).tolist()) == {k * u for k in range(1, 6)}
    assert len({tuple(r) for r in s.tolist()}) == 125


@pytest.mark.parametrize("res", [10, 100])
def test_item_set_64(res):
    s = item_set("64", (res, res, res))
    assert s.shape == (64, 3) and s.dtype == np.int32
    assert set(np.unique(s).tolist()) == {k * res // 10 for k in range(2, 6)}


def test_item_set_non_cubic_bin():
    s = item_set("125", (20, 10, 30))
    assert set(s[:, 0].tolist()) == {2, 4, 6, 8, 10}
    assert set(s[:, 1].tolist()) == {1, 2, 3, 4, 5}
    assert set(s[:, 2].tolist()) == {3, 6, 9, 12, 15}


def test_item_set_needs_divisible_bin():
    with pytest.raises(ValueError, match=r"'125' needs bin sides divisible by 10, got \(7, 10, 10\)"):
        item_set("125", (7, 10, 10))
    with pytest.raises(ValueError, match="unknown item set"):
        item_set("999", (10, 10, 10))


def test_nonunit_set():
    assert np.allclose(NONUNIT_SIDES_FRAC, np.arange(10, 55, 5) / 100)
    t = item_set_true("nonunit", (100, 100, 100))
    g = item_set("125n", (100, 100, 100))
    assert t.shape == g.shape == (729, 3)
    assert np.array_equal(g, t)  # all exact on a 1 cm grid
    g10 = item_set("nonunit", (10, 10, 10))
    assert set(np.unique(g10).tolist()) == {1, 2, 3, 4, 5}
    assert np.all(g10 >= item_set_true("nonunit", (10, 10, 10)))


# ----------------------------------------------------------------------------- rounding


def test_to_grid_examples():
    assert to_grid(15.0, 10.0) == 2  # 15 cm on a 10 cm grid
    assert to_grid(15.0, 1.0) == 15  # 15 cm on a 1 cm grid
    assert to_grid(np.array([10.0, 20.0, 30.0]), 10.0).tolist() == [1, 2, 3]
    # float error must not round exact multiples up
    assert to_grid(0.1 * 3, 0.1) == 3
    assert to_grid(0.7, 0.1) == 7
    assert to_grid(np.array([0.15 * 100]), 1.0).tolist() == [15]
    assert to_grid(np.float64(30.000001), 10.0) == 4
    assert to_grid(np.array([1.0]), 1.0).dtype == np.int32


def test_nonunit_rounding_in_sequences():
    ss10 = D.generate("rs", 20, 10, seed=5, nonunit=True)
    ss100 = D.generate("rs", 20, 100, seed=5, nonunit=True)
    assert ss10.true_sizes is not None and ss100.true_sizes is not None
    for g10, t10, g100, t100 in zip(ss10.sequences, ss10.true_sizes, ss100.sequences, ss100.true_sizes):
        # same physical items at both resolutions
        assert np.allclose(t10 * 10, t100)
        assert np.array_equal(g100, t100)
        assert np.array_equal(g10, np.ceil(t100 / 10 - 1e-9).astype(int))
        # 15 cm -> 2 cells at res 10, 15 cells at res 100
        m = t100 == 15
        assert np.all(g10[m] == 2) and np.all(g100[m] == 15)
    assert any((t == 1.5).any() for t in ss10.true_sizes)
    for i in range(len(ss10)):
        assert ss10.true_volumes(i).sum() >= ss10.bin_volume


@given(st.integers(1, 10_000), st.sampled_from([0.1, 0.2, 0.25, 1.0, 2.5, 10.0, 0.01]))
@settings(max_examples=60, deadline=None)
def test_to_grid_exact_multiples_property(k, cell):
    assert to_grid(k * cell, cell) == k
    assert to_grid(k * cell + cell * 1e-3, cell) == k + 1


# ----------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("kind", D.KINDS)
def test_determinism(kind):
    a = D.generate(kind, 30, 10, seed=11)
    b = D.generate(kind, 30, 10, seed=11)
    c = D.generate(kind, 30, 10, seed=12)
    assert len(a) == 30 and a.kind == kind and a.seed == 11
    assert all(np.array_equal(x, y) for x, y in zip(a.sequences, b.sequences))
    assert not all(x.shape == y.shape and np.array_equal(x, y) for x, y in zip(a.sequences, c.sequences))


@pytest.mark.parametrize("kind", D.KINDS)
def test_sequence_independent_of_count(kind):
    small = D.generate(kind, 5, 10, seed=3)
    big = D.generate(kind, 40, 10, seed=3)
    for x, y in zip(small.sequences, big.sequences):
        assert np.array_equal(x, y)


@pytest.mark.parametrize("kind", D.KINDS)
def test_resolution_scaling(kind):
    a = D.generate(kind, 10, 10, seed=9)
    b = D.generate(kind, 10, 100, seed=9)
    for x, y in zip(a.sequences, b.sequences):
        assert np.array_equal(x * 10, y)


def test_generate_unknown_kind():
    with pytest.raises(ValueError, match="unknown data kind 'xx'"):
        D.generate("xx", 1, 10, seed=0)
    with pytest.raises(ValueError, match="bin size"):
        D.generate("rs", 1, 300, seed=0)


# ----------------------------------------------------------------------------- RS


@pytest.mark.parametrize("name,res", [("125", 10), ("64", 10), ("125", 100), ("64", 50)])
def test_rs_volume_and_membership(name, res):
    ss = D.generate_rs(50, (res, res, res), seed=1, item_set=name)
    types = {tuple(r) for r in item_set(name, (res,) * 3).tolist()}
    vb = res**3
    for s in ss.sequences:
        assert s.dtype == np.int32 and s.shape[1] == 3
        vol = np.prod(s.astype(np.int64), axis=1)
        assert vol.sum() >= vb
        assert vol[:-1].sum() < vb  # stops at the first item reaching the volume
        assert all(tuple(r) in types for r in s.tolist())
    D.validate_items(ss)


# ----------------------------------------------------------------------------- CUT


def _paint(bin_size, sizes, pos):
    grid = np.zeros(bin_size, dtype=np.int32)
    for (l, w, h), (x, y, z) in zip(sizes.tolist(), pos.tolist()):
        grid[x : x + l, y : y + w, z : z + h] += 1
    return grid


def _below(sizes, pos):
    x, y, z = pos.T
    l, w, h = sizes.T
    n = len(sizes)
    dep = np.zeros((n, n), bool)
    for i in range(n):
        for j in range(n):
            ox = min(x[i] + l[i], x[j] + l[j]) - max(x[i], x[j])
            oy = min(y[i] + w[i], y[j] + w[j]) - max(y[i], y[j])
            dep[i, j] = z[j] + h[j] == z[i] and ox > 0 and oy > 0
    return dep


@pytest.mark.parametrize("order", ["cut1", "cut2"])
@pytest.mark.parametrize("name,bin_size", [("125", (10, 10, 10)), ("64", (10, 10, 10)), ("125", (20, 30, 10))])
def test_cut_tiles_bin(order, name, bin_size):
    ss, pos = D.generate_cut(40, bin_size, seed=4, order=order, item_set=name, return_positions=True)
    types = {tuple(r) for r in item_set(name, bin_size).tolist()}
    for s, p in zip(ss.sequences, pos):
        assert p.shape == s.shape
        assert np.prod(s.astype(np.int64), axis=1).sum() == np.prod(bin_size)
        assert np.all(_paint(bin_size, s, p) == 1)  # every voxel exactly once
        assert all(tuple(r) in types for r in s.tolist())


@given(st.integers(0, 2**32 - 1), st.sampled_from(["cut1", "cut2"]), st.sampled_from(["125", "64"]))
@settings(max_examples=25, deadline=None)
def test_cut_tiling_property(seed, order, name):
    ss, pos = D.generate_cut(2, (10, 10, 10), seed=seed, order=order, item_set=name, return_positions=True)
    for s, p in zip(ss.sequences, pos):
        assert np.all(_paint((10, 10, 10), s, p) == 1)
        dep = _below(s, p)
        # every supporter of item i precedes it (holds for both orders)
        assert not np.triu(dep).any()


def test_cut1_sorted_by_z():
    ss, pos = D.generate_cut(50, (10, 10, 10), seed=7, order="cut1", return_positions=True)
    for p in pos:
        assert np.all(np.diff(p[:, 2]) >= 0)


def test_cut2_respects_dependency_and_is_random():
    ss, pos = D.generate_cut(50, (10, 10, 10), seed=7, order="cut2", return_positions=True)
    not_sorted = 0
    for s, p in zip(ss.sequences, pos):
        dep = _below(s, p)
        assert not np.triu(dep).any()  # supporter j of i must have j < i
        not_sorted += bool(np.any(np.diff(p[:, 2]) < 0))
    assert not_sorted > 0  # CUT-2 is not merely a z sort


def test_cut_same_seed_same_pieces():
    _, p1 = D.generate_cut(5, (10, 10, 10), seed=2, order="cut1", return_positions=True)
    s1 = D.generate_cut(5, (10, 10, 10), seed=2, order="cut1")
    s2, p2 = D.generate_cut(5, (10, 10, 10), seed=2, order="cut2", return_positions=True)
    for a, pa, b, pb in zip(s1.sequences, p1, s2.sequences, p2):
        ka = sorted(map(tuple, np.hstack([pa, a]).tolist()))
        kb = sorted(map(tuple, np.hstack([pb, b]).tolist()))
        assert ka == kb


def test_cut_nonunit():
    ss, pos = D.generate_cut(10, (10, 10, 10), seed=1, order="cut2", nonunit=True, return_positions=True)
    assert ss.true_sizes is not None
    for t, p in zip(ss.true_sizes, pos):
        assert np.isclose(np.prod(t, axis=1).sum(), 1000)
        assert np.all(p >= 0) and np.all(p + t <= 10 + 1e-9)
    D.validate_items(ss)


# ----------------------------------------------------------------------------- IO


def _same(a: SequenceSet, b: SequenceSet):
    assert a.bin_size == b.bin_size and len(a) == len(b)
    for x, y in zip(a.sequences, b.sequences):
        assert np.array_equal(x, y) and y.dtype == np.int32


@pytest.mark.parametrize("ext", [".npz", ".json"])
@pytest.mark.parametrize("nonunit", [False, True])
def test_roundtrip_full(tmp_path, ext, nonunit):
    ss = D.generate("cut2", 12, (20, 10, 30) if not nonunit else 10, seed=8, nonunit=nonunit)
    path = tmp_path / f"d{ext}"
    D.save(ss, path)
    back = D.load(path)
    _same(ss, back)
    assert back.kind == "cut2" and back.seed == 8
    if nonunit:
        assert all(np.allclose(x, y) for x, y in zip(ss.true_sizes, back.true_sizes))
    else:
        assert back.true_sizes is None


def test_roundtrip_seed_none(tmp_path):
    ss = SequenceSet((10, 10, 10), [np.array([[1, 2, 3]], np.int32)], None, "x", None)
    for ext in (".npz", ".json"):
        D.save(ss, tmp_path / f"a{ext}")
        assert D.load(tmp_path / f"a{ext}").seed is None


def test_roundtrip_csv(tmp_path):
    ss = D.generate("rs", 7, 100, seed=2)
    D.save(ss, tmp_path / "a.csv")
    _same(ss, D.load(tmp_path / "a.csv", bin_size=(100, 100, 100)))


def test_csv_formats(tmp_path):
    p = tmp_path / "b.csv"
    p.write_text("1,2,3\n4,5,5\n")
    ss = D.load(p)
    assert ss.bin_size == (10, 10, 10) and len(ss) == 1 and ss[0].tolist() == [[1, 2, 3], [4, 5, 5]]
    p.write_text("l,w,h\n1,2,3\n\n\n2,2,2\n#\n3,3,3\n")
    ss = D.load(p)
    assert [s.tolist() for s in ss.sequences] == [[[1, 2, 3]], [[2, 2, 2]], [[3, 3, 3]]]


@given(
    st.lists(
        st.lists(st.tuples(*[st.integers(1, 10)] * 3), min_size=1, max_size=6),
        min_size=1,
        max_size=4,
    )
)
@settings(max_examples=30, deadline=None)
def test_csv_json_roundtrip_property(tmp_path_factory, seqs):
    d = tmp_path_factory.mktemp("rt")
    ss = SequenceSet((10, 10, 10), [np.array(s, np.int32) for s in seqs])
    for ext in (".csv", ".json", ".npz"):
        D.save(ss, d / f"p{ext}")
        _same(ss, D.load(d / f"p{ext}", bin_size=(10, 10, 10)))


def test_roundtrip_pt(tmp_path):
    pytest.importorskip("torch")
    ss = D.generate_cut(6, (10, 10, 10), 3, item_set="64")
    D.save_pt(ss, tmp_path / "a.pt")
    _same(ss, D.load(tmp_path / "a.pt"))
    D.save_pt(ss, tmp_path / "b.pt", sentinel=True)
    import torch

    raw = torch.load(tmp_path / "b.pt", weights_only=True)
    assert raw[0][-1] == [10, 10, 10] and len(raw[0]) == len(ss[0]) + 1
    _same(ss, D.load(tmp_path / "b.pt"))
    D.save(ss, tmp_path / "c.pt")
    _same(ss, D.load(tmp_path / "c.pt"))


def test_pt_plain_list_and_tensor(tmp_path):
    torch = pytest.importorskip("torch")
    torch.save([[[2, 3, 4], [5, 5, 5], [10, 10, 10]], [[2, 2, 2]]], tmp_path / "l.pt")
    ss = D.load(tmp_path / "l.pt")
    assert [s.tolist() for s in ss.sequences] == [[[2, 3, 4], [5, 5, 5]], [[2, 2, 2]]]
    torch.save(torch.tensor([[[2, 3, 4], [20, 20, 20]]]), tmp_path / "t.pt")
    ss = D.load(tmp_path / "t.pt", bin_size=(20, 20, 20))
    assert ss[0].tolist() == [[2, 3, 4]]


# ----------------------------------------------------------------------------- bad files


@pytest.mark.parametrize("ext", [".npz", ".json", ".csv", ".pt"])
def test_empty_file(tmp_path, ext):
    p = tmp_path / f"e{ext}"
    p.write_bytes(b"")
    with pytest.raises(DatasetError, match="empty dataset file"):
        D.load(p)


@pytest.mark.parametrize("ext", [".npz", ".json", ".csv", ".pt"])
def test_garbage_file(tmp_path, ext):
    p = tmp_path / f"g{ext}"
    p.write_bytes(b"\x00\x01garbage,here\nnot a dataset {{{")
    with pytest.raises(DatasetError, match="cannot parse") as ei:
        D.load(p)
    assert "\n" not in str(ei.value)


def test_empty_contents(tmp_path):
    (tmp_path / "a.json").write_text('{"bin": [10,10,10], "sequences": []}')
    (tmp_path / "a.csv").write_text("l,w,h\n#\n\n")
    for name in ("a.json", "a.csv"):
        with pytest.raises(DatasetError, match="empty dataset file"):
            D.load(tmp_path / name)


def test_bad_sizes(tmp_path):
    p = tmp_path / "n.csv"
    p.write_text("1,2,3\n#\n1,1,1\n2,-1,3\n")
    with pytest.raises(DatasetError, match=r"sequence 1 item 1: size \(2, -1, 3\) is not positive"):
        D.load(p)
    p.write_text("1,2,3\n1,2,3\n#\n1,1,1\n1,1,1\n1,1,1\n1,1,1\n1,1,1\n11,2,3\n")
    with pytest.raises(
        DatasetError, match=r"n\.csv: sequence 1 item 5: size \(11, 2, 3\) does not fit the bin \(10, 10, 10\)$"
    ):
        D.load(p)
    p.write_text("1,2.5,3\n")
    with pytest.raises(DatasetError, match="integers"):
        D.load(p)
    j = tmp_path / "b.json"
    j.write_text(json.dumps({"bin": [10, 10, 10], "sequences": [[[1, 2, 3]], [[0, 1, 1]]]}))
    with pytest.raises(DatasetError, match="sequence 1 item 0"):
        D.load(j)
    j.write_text(json.dumps({"bin": [10, 10, 10], "sequences": [[[1, 2]]]}))
    with pytest.raises(DatasetError, match="cannot parse"):
        D.load(j)


def test_validate_rotation_allowed():
    ok = SequenceSet((10, 5, 10), [np.array([[4, 10, 3]], np.int32)])  # fits rotated
    D.validate_items(ok)
    bad = SequenceSet((10, 5, 10), [np.array([[6, 6, 3]], np.int32)])
    with pytest.raises(DatasetError, match="does not fit"):
        D.validate_items(bad)
    tall = SequenceSet((10, 10, 5), [np.array([[1, 1, 6]], np.int32)])
    with pytest.raises(DatasetError, match="does not fit"):
        D.validate_items(tall)


def test_unsupported_and_missing(tmp_path):
    with pytest.raises(DatasetError, match="unsupported"):
        D.load(tmp_path / "x.txt")
    with pytest.raises(DatasetError, match="does not exist"):
        D.load(tmp_path / "x.npz")


def test_atomic_save_no_partial_file(tmp_path, monkeypatch):
    ss = D.generate("rs", 3, 10, seed=0)
    path = tmp_path / "a.npz"
    D.save(ss, path)
    before = path.read_bytes()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        D.save(D.generate("rs", 5, 10, seed=1), path)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["a.npz"]
    with pytest.raises(RuntimeError):
        D.save(ss, tmp_path / "new.npz")
    assert os.listdir(tmp_path) == ["a.npz"]
    # invalid data is rejected before anything is written
    bad = SequenceSet((10, 10, 10), [np.array([[11, 1, 1]], np.int32)])
    with pytest.raises(DatasetError):
        D.save(bad, tmp_path / "bad.json")
    assert os.listdir(tmp_path) == ["a.npz"]


# ----------------------------------------------------------------------------- test sets


def test_test_set_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("BPP3D_CACHE", str(tmp_path / "c"))
    ss = D.test_set("cut1", 10)
    assert len(ss) == D.TEST_SET_COUNT and ss.seed == D.TEST_SET_SEEDS["cut1"] and ss.bin_size == (10, 10, 10)
    files = os.listdir(tmp_path / "c")
    assert len(files) == 1 and files[0].endswith(".npz")
    f = tmp_path / "c" / files[0]
    again = D.test_set("cut1", 10)
    _same(ss, again)
    f.unlink()
    D.test_set("cut1", 10)  # regenerated bit-identically (zip timestamps may differ)
    _same(ss, D.load(f))
    f.write_bytes(b"corrupt")
    _same(ss, D.test_set("cut1", 10))


def test_cache_dir_env(monkeypatch, tmp_path):
    monkeypatch.delenv("BPP3D_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert D.cache_dir() == tmp_path / "bpp3d"
    monkeypatch.setenv("BPP3D_CACHE", str(tmp_path / "x"))
    assert D.cache_dir() == tmp_path / "x"


def test_build_shipped(tmp_path):
    paths = D.build_shipped_test_sets(tmp_path, resolutions=(10,))
    assert len(paths) == 3
    for p in paths:
        ss = D.load(p)
        assert len(ss) == D.TEST_SET_COUNT and ss.kind in D.KINDS


def test_validate_message_exact():
    seqs = [np.array([[1, 1, 1]], np.int32)] * 3 + [np.array([[1, 1, 1]] * 5 + [[11, 2, 3]], np.int32)]
    with pytest.raises(DatasetError) as ei:
        D.validate_items(SequenceSet((10, 10, 10), seqs))
    assert str(ei.value) == "sequence 3 item 5: size (11, 2, 3) does not fit the bin (10, 10, 10)"
    with pytest.raises(DatasetError, match="sequence 0: empty sequence"):
        D.validate_items(SequenceSet((10, 10, 10), [np.zeros((0, 3), np.int32)]))


def test_atomic_write_gives_the_mode_open_would(tmp_path):
    from bpp3d.io import write_text_atomic

    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    write_text_atomic(tmp_path / "atomic.txt", "x")
    assert (os.stat(tmp_path / "atomic.txt").st_mode & 0o777) == (plain.stat().st_mode & 0o777)
