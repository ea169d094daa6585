"""The 2000-sequence test sets are regenerated bit-identically everywhere (pinned digests)."""

import hashlib

import numpy as np
import pytest

from bpp3d.core import datasets

DIGESTS = {
    ("rs", 10): "59b5457e0d6d7129", ("rs", 100): "cab2322d5220972a",
    ("cut1", 10): "d890a144a2f8a5fa", ("cut1", 100): "85ee2c5f5e93ebc8",
    ("cut2", 10): "6d1593100f180f05", ("cut2", 100): "5c2b902501ceae7e",
}


def digest(ss) -> str:
    h = hashlib.sha256()
    for s in ss.sequences:
        h.update(np.ascontiguousarray(s, dtype="<i4").tobytes())
        h.update(b"|")
    return h.hexdigest()[:16]


@pytest.mark.parametrize("kind, res", sorted(DIGESTS))
def test_test_set_digest(kind, res, tmp_path, monkeypatch):
    monkeypatch.setenv("BPP3D_CACHE", str(tmp_path))
    ss = datasets.test_set(kind, res)
    assert len(ss) == 2000 and tuple(ss.bin_size) == (res,) * 3
    assert digest(ss) == DIGESTS[(kind, res)]
    assert digest(datasets.test_set(kind, res)) == DIGESTS[(kind, res)]  # from the cache


def test_the_cli_test_set_at_the_5cm_grid_is_the_100_nonunit_one_box_for_box():
    """``--dataset rs --resolution 20 --nonunit`` plays the 100×100 non-unit test sequences
    on the 5 cm lattice (the test seed at every grid)."""
    from bpp3d.cli import _dataset

    fine, coarse = datasets.test_set("rs", 100, nonunit=True), _dataset("rs", 20, nonunit=True)
    assert coarse.bin_size == (20, 20, 20) and len(coarse) == len(fine)
    assert all(np.array_equal(5 * c, f) for c, f in zip(coarse.sequences[:50], fine.sequences))
