"""Transfer sets (rs64, rs-skew, guillotine) and ``bpp3d evaluate --suite transfer``."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from bpp3d.cli import app
from bpp3d.core import datasets as D
from bpp3d.core.bin import Bin
from bpp3d.core.items import item_set
from bpp3d.stability.rules import get_rule

runner = CliRunner()


def same(a, b) -> bool:
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("kind", D.TRANSFER_KINDS)
def test_deterministic_by_seed(kind):
    a, b, c = (D.generate(kind, 30, 10, s) for s in (5, 5, 6))
    assert a.kind == kind and same(a.sequences, b.sequences)
    assert not same(a.sequences, c.sequences)
    assert same(D.generate(kind, 10, 10, 5).sequences, a.sequences[:10])  # stream i per sequence


@pytest.mark.parametrize("kind", D.TRANSFER_KINDS)
@pytest.mark.parametrize("res", [10, 100])
def test_items_fit_the_bin(kind, res):
    ss = D.generate(kind, 40, res, 1)
    D.validate_items(ss)
    assert ss.bin_size == (res,) * 3 and ss.true_sizes is None


def test_rs64_draws_the_64_set():
    ss = D.generate("rs64", 50, 10, 2)
    types = {tuple(t) for t in item_set("64", (10, 10, 10))}
    assert all(tuple(r) in types for s in ss for r in s.tolist())
    assert all(s[:, :].min() >= 2 for s in ss)
    vol = [int(np.prod(s, axis=1).sum()) for s in ss]
    assert all(v >= 1000 and v - int(np.prod(s[-1])) < 1000 for v, s in zip(vol, ss))


def test_rs_skew_favours_small_items():
    w = D.rs_skew_weights("125")
    v = np.prod(item_set("125", (10, 10, 10)).astype(float), axis=1)
    assert np.isclose(w.sum(), 1) and w[np.argmin(v)] == w.max() and w[np.argmax(v)] == w.min()
    assert np.allclose(w * v, (w * v)[0])  # P proportional to 1 / volume
    skew = np.concatenate(D.generate("rs-skew", 200, 10, 3).sequences)
    flat = np.concatenate(D.generate("rs", 200, 10, 3).sequences)
    assert np.prod(skew, axis=1).mean() < 0.6 * np.prod(flat, axis=1).mean()
    with pytest.raises(ValueError, match="weights"):
        D.generate_rs(2, (10, 10, 10), 0, weights=np.ones(3))


def test_existing_kinds_unchanged_by_the_weights_option():
    a = D.generate_rs(20, (10, 10, 10), 7)
    b = D.generate_rs(20, (10, 10, 10), 7, weights=None)
    assert same(a.sequences, b.sequences) and D.KINDS == ("rs", "cut1", "cut2")


@pytest.mark.parametrize("seed", range(6))
def test_guillotine_tiles_the_bin(seed):
    ss, pos = D.generate_cut(20, (10, 10, 10), seed, order="cut2", pieces=(10, 40),
                             return_positions=True)
    for s, p in zip(ss, pos):
        assert 10 <= len(s) <= 40
        assert int(np.prod(s.astype(np.int64), axis=1).sum()) == 1000  # no piece dropped
        g = np.zeros((10, 10, 10), np.int32)
        for (x, y, z), (l, w, h) in zip(p.tolist(), s.tolist()):
            g[x:x + l, y:y + w, z:z + h] += 1
        assert (g == 1).all()  # exact tiling: no gap, no overlap
    sides = np.concatenate(ss.sequences)
    assert sides.max() > 5  # sizes the 125-type set does not have


def test_guillotine_kind_is_cut2_order_of_the_pieces():
    a = D.generate("guillotine", 15, 10, 4)
    b = D.generate_cut(15, (10, 10, 10), 4, order="cut2", pieces=D.GUILLOTINE_PIECES)
    assert same(a.sequences, b.sequences)
    with pytest.raises(ValueError, match="fixes its item set"):
        D.generate("guillotine", 2, 10, 0, nonunit=True)


@pytest.mark.parametrize("order", ["cut1", "cut2"])
def test_guillotine_order_is_packable_by_construction(order):
    """Each piece, at its cut position in sequence order, is fully supported and feasible under
    the stacking-tree rule, and lands where it was cut: the sequence packs to 100%."""
    rule = get_rule("stacking_tree")
    ss, pos = D.generate_cut(8, (10, 10, 10), 11, order=order, pieces=(10, 40),
                             return_positions=True)
    for s, p in zip(ss, pos):
        b = Bin(10, 10, 10)
        for (x, y, z), item in zip(p.tolist(), s):
            assert rule.feasible(b, item, 0, x, y)
            pl = b.place(item, 0, x, y)
            assert tuple(pl.pos) == (x, y, z)
        assert b.n == len(s)


def test_suite_cli_smoke(tmp_path, monkeypatch):
    monkeypatch.setenv("BPP3D_CACHE", str(tmp_path))
    out = tmp_path / "t.json"
    r = runner.invoke(app, ["evaluate", "--suite", "transfer", "--episodes", "2",
                            "--policies", "br,bph", "--json", str(out)])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert doc["sets"] == list(D.TRANSFER_KINDS) and doc["policies"] == ["br", "bph"]
    assert len(doc["rows"]) == 6 and all(r["episodes"] == 2 for r in doc["rows"])
    base = [r for r in doc["rows"] if r["policy"] == "br"]
    assert all(r["diff_vs_baseline"] == 0 and not r["below"] for r in base)
    assert "guillotine" in r.output and "Δ vs br" in r.output
    for row in doc["rows"]:
        assert row["below"] == (row["policy"] != "br"
                                and row["diff_vs_baseline"] < -row["diff_se"])


def test_paired_difference():
    from bpp3d.evaluate import _paired

    d, se = _paired([0.5, 0.7, 0.6], [0.4, 0.7, 0.7])
    assert np.isclose(d, 0.0) and np.isclose(se, np.std([0.1, 0, -0.1], ddof=1) / np.sqrt(3))
    assert _paired([0.5], [0.7]) == pytest.approx((-0.2, 0.0))


@pytest.mark.parametrize("args, msg", [
    (["--suite", "nope"], "unknown suite 'nope'"),
    (["--suite", "transfer", "--policies", "br,zzz"], "unknown policy 'zzz'"),
    (["--suite", "transfer", "--dataset", "rs"], "leave out --dataset"),
    (["--policies", "br,bph"], "--policies needs --suite"),
    (["--suite", "transfer", "--lookahead", "3"], "--suite takes only"),
    (["--dataset", "nope-kind", "--episodes", "1"], "unknown dataset 'nope-kind'"),
])
def test_suite_bad_input(args, msg):
    r = runner.invoke(app, ["evaluate", *args])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and msg in lines[0] and "Traceback" not in r.output


def test_transfer_kind_as_dataset(tmp_path, monkeypatch):
    monkeypatch.setenv("BPP3D_CACHE", str(tmp_path))
    out = tmp_path / "e.json"
    r = runner.invoke(app, ["evaluate", "--policy", "br", "--dataset", "rs-skew",
                            "--episodes", "1", "--json", str(out)])
    assert r.exit_code == 0, r.output
    assert json.loads(out.read_text())["dataset"] == "rs-skew"
    r = runner.invoke(app, ["generate", "--kind", "guillotine", "--count", "3",
                            "-o", str(tmp_path / "g.npz")])
    assert r.exit_code == 0 and D.load(tmp_path / "g.npz").kind == "guillotine"


def test_default_suite_policies_are_br_and_the_shipped_grid_models():
    from bpp3d.agents.registry import pretrained_for
    from bpp3d.evaluate import suite_policies

    ten = pretrained_for((10, 10, 10))
    assert ten == ["pretrained:cut1-10", "pretrained:rs-10", "pretrained:rs-10-acktr"]
    assert suite_policies(10) == ["br", *ten]
    assert pretrained_for((100, 100, 100)) == ["pretrained:rs-100"]


def test_mix_draws_each_sequence_from_one_kind():
    """Known answer: sequence i is generate(kind, 1, b, seed) for the kind and seed drawn from
    its own stream; every kind of MIX_KINDS turns up; independent of count; seeded."""
    ss = D.generate("mix", 60, 10, 11)
    assert ss.kind == "mix" and len(ss) == 60 and ss.true_sizes is None
    D.validate_items(ss)
    kinds = []
    for seq, s in zip(ss.sequences, np.random.SeedSequence(11).spawn(60)):
        rng = np.random.default_rng(s)
        kind = D.MIX_KINDS[int(rng.integers(len(D.MIX_KINDS)))]
        want = D.generate(kind, 1, 10, int(rng.integers(2**63 - 1))).sequences[0]
        assert np.array_equal(seq, want)
        kinds.append(kind)
    assert set(kinds) == set(D.MIX_KINDS)
    assert same(D.generate("mix", 7, 10, 11).sequences, ss.sequences[:7])
    assert not same(D.generate("mix", 7, 10, 12).sequences, ss.sequences[:7])
    big = D.generate("mix", 7, 100, 11)  # the same physical sequences at 100×100
    assert same([s // 10 for s in big.sequences], ss.sequences[:7])
    with pytest.raises(ValueError, match="fixes its item set"):
        D.generate("mix", 2, 10, 0, nonunit=True)


def test_env_and_train_take_mix(tmp_path):
    from bpp3d.env.env import OnlineBPPEnv

    env = OnlineBPPEnv(sequences="mix")
    obs, _ = env.reset(seed=3)
    assert obs["mask"].any()
    r = runner.invoke(app, ["train", "--dataset", "mix", "--algo", "a2c", "--steps", "160",
                            "--envs", "2", "--eval-every", "160", "--eval-episodes", "2",
                            "--out", str(tmp_path / "r")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "r" / "best.pt").exists() and "mix-10" in r.output
    r = runner.invoke(app, ["train", "--dataset", "rs64", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "rs, cut1, cut2, mix" in r.output
