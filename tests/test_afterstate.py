"""After-state networks for the critic lookahead (bpp3d.agents.afterstate, +critic:after=)."""

import json

import numpy as np
import pytest
import torch

from bpp3d.agents.afterstate import (AfterConfig, AfterstateNet, agreement, collect, collect_td,
                                     concat, fit, td_targets)
from bpp3d.agents.critic import CriticConfig, CriticLookahead
from bpp3d.agents.networks import ActorCritic, NetConfig
from bpp3d.agents.policy import NetPolicy
from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.evaluate import evaluate


def _lookahead(net=None, **cfg):
    torch.manual_seed(0)
    return CriticLookahead(NetPolicy(ActorCritic(NetConfig())),
                           CriticConfig(**{"top": 3, "samples": 2, **cfg}), after=net)


@pytest.fixture(scope="module")
def data():
    return collect(_lookahead(), datasets.generate("rs", 2, 10, 3), samples=2, explore=0.5,
                   seed=1)


def test_collect_records_every_decisions_candidates_and_the_judges_values(data):
    hm, v, g = data["hm"], data["v"], data["g"]
    assert hm.shape[1:] == (10, 10) and hm.dtype == np.int8 and len(hm) == len(v) == len(g)
    assert (np.diff(g) >= 0).all() and (np.diff(np.unique(g)) == 1).all()
    assert np.isfinite(v).all()
    # the first decision's after-states are the empty bin with the first item placed
    first = hm[g == 0]
    seq = datasets.generate("rs", 2, 10, 3).sequences[0]
    assert all(int(m.sum()) == int(np.prod(seq[0])) for m in first)
    again = collect(_lookahead(), datasets.generate("rs", 2, 10, 3), samples=2, explore=0.5,
                    seed=1)
    assert all(np.array_equal(data[k], again[k]) for k in data)  # seeded


def test_fit_save_load_round_trip(tmp_path, data):
    net, hist = fit(data, epochs=2, seed=0)
    assert [r["epoch"] for r in hist] == [1, 2]
    assert all(np.isfinite(r["loss"]) for r in hist)
    f = tmp_path / "a.pt"
    net.save(f, {"note": "test"})
    back = AfterstateNet.load(f)
    assert np.allclose(back.values(data["hm"]), net.values(data["hm"]))
    assert 0.0 <= agreement(back, data) <= 1.0


def test_concat_renumbers_decisions(data):
    both = concat([data, data])
    n = int(data["g"].max()) + 1
    assert len(both["v"]) == 2 * len(data["v"])
    assert np.array_equal(both["g"][len(data["g"]):], data["g"] + n)


def test_load_refuses_a_foreign_file(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_text("not a model")
    with pytest.raises(ValueError, match="cannot load after-state model"):
        AfterstateNet.load(bad)
    with pytest.raises(ValueError, match="no after-state model file"):
        AfterstateNet.load(tmp_path / "none.pt")


def test_the_after_state_network_decides_among_the_candidates(monkeypatch):
    """With an after-state network that values a low bin (−max height), the lookahead
    takes the candidate whose bin is lowest, and draws no next items (no masks)."""
    pol = _lookahead(top=200)
    pol.after = AfterstateNet()
    monkeypatch.setattr(pol.after, "values",
                        lambda hm: -np.asarray(hm).reshape(len(hm), -1).max(1).astype(float))
    monkeypatch.setattr(pol, "judge", lambda *a: pytest.fail("the critic judged"))
    env = OnlineBPPEnv(bin_size=(10, 10, 10))
    pol.bind(env)
    obs, _ = env.reset(options={"sequence": [[5, 5, 2], [2, 2, 5], [1, 1, 1]]})
    obs, *_ = env.step(pol.act(obs))
    a = pol.act(obs)  # the 2×2×5 column goes on the floor, never on the slab
    b = env.state.bin.copy()
    b.place(env.state.sequence[1], *a)
    assert b.heightmap.max() == 5


def test_keep_sends_the_after_state_networks_best_to_the_critic(monkeypatch):
    """``keep=2``: the critic judges exactly the two candidates the after-state network
    ranks best (floor places for the column, never the slab), and picks among them."""
    pol = _lookahead(AfterstateNet(), top=200, after="x.pt", keep=2)
    monkeypatch.setattr(pol.after, "values",
                        lambda hm: -np.asarray(hm).reshape(len(hm), -1).max(1).astype(float))
    seen = []

    def judge(bins, items, rule):
        seen.append([c.heightmap.copy() for c in bins])
        return np.array([0.0, 1.0])  # the second kept candidate
    monkeypatch.setattr(pol, "judge", judge)
    env = OnlineBPPEnv(bin_size=(10, 10, 10))
    pol.bind(env)
    obs, _ = env.reset(options={"sequence": [[5, 5, 2], [2, 2, 5], [1, 1, 1]]})
    obs, *_ = env.step(pol.act(obs))
    seen.clear()
    a = pol.act(obs)
    assert len(seen) == 1 and len(seen[0]) == 2
    assert all(hm.max() == 5 for hm in seen[0])  # both on the floor
    b = env.state.bin.copy()
    b.place(env.state.sequence[1], *a)
    assert np.array_equal(b.heightmap, seen[0][1])


def test_named_after_state_network_plays_valid_episodes(tmp_path, data):
    net, _ = fit(data, epochs=1)
    f = tmp_path / "a.pt"
    net.save(f)
    name = f"pretrained:rs-10+critic:top=2,brf=1,after={f}"
    r = evaluate(name, datasets.generate("rs", 2, 10, 4))
    assert r["summary"]["policy"] == name and 0 < r["summary"]["utilization_mean"] <= 1
    # cut1-10's default judge (rs-10's critic) gives way to the after-state network
    p = get_policy(f"pretrained:cut1-10+critic:after={f}")
    assert p.after is not None and p.critic is p.base
    # ... unless it judges the after-state network's best (keep=N)
    p = get_policy(f"pretrained:cut1-10+critic:after={f},keep=2")
    assert p.after is not None and p.critic is not p.base and p.cfg.value == "pretrained:rs-10"


def test_bad_after_options():
    with pytest.raises(ValueError, match="no after-state model file"):
        get_policy("pretrained:rs-10+critic:after=/nonexistent.pt")
    with pytest.raises(ValueError, match="no such after-state network ships"):
        get_policy("pretrained:rs-10+critic:after=pretrained:nothing")
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="two judges"):
        get_policy("pretrained:rs-10+critic:after=x.pt,value=pretrained:rs-10")
    for bad in ("keep=2", "after=x.pt,keep=-1"):
        with pytest.raises(ValueError, match="keep="):
            get_policy(f"pretrained:rs-10+critic:{bad}")
    with pytest.raises(ValueError, match="values 5×5×5 bins"):
        CriticLookahead(NetPolicy(ActorCritic(NetConfig())), CriticConfig(after="x.pt"),
                        after=AfterstateNet(AfterConfig(5, 5, 5)))


def test_cli_fit_after_and_bad_data(tmp_path):
    from typer.testing import CliRunner

    from bpp3d.cli import app

    d, out = tmp_path / "d.npz", tmp_path / "a.pt"
    r = CliRunner().invoke(app, ["fit-after", "--policy", "pretrained:rs-10+critic:top=2",
                                 "--episodes", "1", "--samples", "2", "--epochs", "1",
                                 "--data", str(d), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert d.is_file() and AfterstateNet.load(out).cfg.L == 10
    r = CliRunner().invoke(app, ["fit-after", "--data", str(d), "--data", str(d), "--epochs",
                                 "1", "--out", str(out)])  # refit on the file, twice over
    assert r.exit_code == 0, r.output
    bad = tmp_path / "bad.npz"
    bad.write_text("junk")
    for args in (["--data", str(bad)], ["--policy", "br"]):
        r = CliRunner().invoke(app, ["fit-after", *args, "--out", str(tmp_path / "b.pt")])
        assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
        assert not (tmp_path / "b.pt").exists()


class _Const(AfterstateNet):
    """Values every bin at ``c`` (for known-answer λ-returns)."""

    def __init__(self, c):
        super().__init__()
        self.c = c

    def values(self, heightmaps):
        return np.full(len(heightmaps), self.c, float)


def _hm(v):
    return np.full((1, 10, 10), v, np.int8)


def test_td_targets_are_the_lambda_returns():
    # one episode of three decisions, rewards 1, 2, 4 (the reward of decision t's placement)
    ep = [(_hm(0), 0, 1.0), (np.concatenate([_hm(1), _hm(2)]), 1, 2.0), (_hm(3), 0, 4.0)]
    X, G = td_targets(_Const(10.0), [ep, []], lam=0.0)  # an empty episode adds nothing
    assert [int(x[0, 0]) for x in X] == [0, 2, 3]     # the chosen after-states
    assert np.allclose(G, [2 + 10, 4 + 10, 0])        # one step, then the value; 0 at the end
    _, G1 = td_targets(_Const(10.0), [ep], lam=1.0)
    assert np.allclose(G1, [2 + 4, 4, 0])             # Monte Carlo: the rewards still to come
    _, Gh = td_targets(_Const(10.0), [ep], lam=0.5)
    assert np.allclose(Gh, [2 + 0.5 * 10 + 0.5 * 9, 4 + 0.5 * 10, 0])


def test_collect_td_records_the_networks_choices_and_rewards():
    ss = datasets.generate("rs", 2, 10, 3)
    net = AfterstateNet()
    eps = collect_td(_lookahead(net), net, ss, explore=0.0, seed=1)
    assert len(eps) == 2 and all(len(e) > 0 for e in eps)
    for i, ep in enumerate(eps):
        seq = ss.sequences[i]
        for t, (hms, j, r) in enumerate(ep):
            assert hms.dtype == np.int8 and hms.shape[1:] == (10, 10) and 0 <= j < len(hms)
            assert j == int(np.argmax(net.values(hms)))         # greedy: the net's best
            assert r == pytest.approx(10 * np.prod(seq[t]) / 1000)  # α · vol / bin volume
            assert int(hms[j].sum()) >= int(np.prod(seq[:t + 1], axis=1).sum())  # all in
        again = collect_td(_lookahead(net), net, ss, explore=0.0, seed=1)[i]
        assert all(np.array_equal(a[0], b[0]) and a[1:] == b[1:] for a, b in zip(ep, again))


def test_cli_train_after_writes_its_checkpoints_and_refuses_bad_options(tmp_path):
    from typer.testing import CliRunner

    from bpp3d.cli import app

    out = tmp_path / "td"
    args = ["train-after", "--iterations", "2", "--episodes", "2", "--eval-episodes", "2",
            "--buffer", "1", "--out", str(out)]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["iter"] for x in rows] == [0, 1, 2]
    assert rows[1]["n"] > 0 and np.isfinite(rows[1]["loss"])
    best, last = AfterstateNet.load(out / "best.pt"), AfterstateNet.load(out / "last.pt")
    assert best.cfg.L == last.cfg.L == 10
    hm = np.zeros((1, 10, 10), np.int8)
    shipped = get_policy("pretrained:rs-10+critic:top=2,brf=2,after=pretrained:rs-10").after
    assert not np.allclose(last.values(hm), shipped.values(hm))  # it trained
    top = max(rows, key=lambda x: x["heldout"])
    want = shipped if top["iter"] == 0 else last if top["iter"] == 2 else None
    if want is not None:  # best.pt is the best held-out iteration's network
        assert np.allclose(best.values(hm), want.values(hm))
    for bad in (["--policy", "pretrained:rs-10+critic"], ["--policy", "br"],
                ["--dataset", "x.npz"]):
        r = CliRunner().invoke(app, ["train-after", *bad, "--out", str(tmp_path / "b")])
        assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
        assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("name", ["rs-10", "rs-10-td", "cut1-10-td"])
def test_the_shipped_after_state_networks_load_by_name(name):
    p = get_policy(f"pretrained:rs-10+critic:top=2,brf=2,after=pretrained:{name}")
    assert (p.after.cfg.L, p.after.cfg.W, p.after.cfg.H) == (10, 10, 10)
    hm = np.zeros((2, 10, 10), np.int8)
    hm[1, :5] = 5  # half the bin filled to half its height: less room, less value to come
    v = p.after.values(hm)
    assert np.isfinite(v).all() and v[0] > v[1]


def _low(hm):  # an after-state value that prefers a low bin
    return -np.asarray(hm).reshape(len(hm), -1).max(1).astype(float)


def test_fits_after_picks_the_heuristics_candidate_the_network_values_most(monkeypatch):
    """``brf+fits:after=``: among brf's ``top`` placements the network's best is played and
    the next-item judge is not consulted; with ``keep=2`` the judge sees exactly the
    network's two best, in its order."""
    from bpp3d.agents.fits import FitsConfig, FitsLookahead
    from bpp3d.agents.heuristics import FlatBoundaryRule

    env = OnlineBPPEnv(bin_size=(10, 10, 10))
    seq = [[5, 5, 2], [2, 2, 5], [1, 1, 1]]

    def second_item(pol):
        pol.bind(env)
        obs, _ = env.reset(options={"sequence": seq})
        obs, *_ = env.step(pol.act(obs))
        a = pol.act(obs)
        b = env.state.bin.copy()
        b.place(env.state.sequence[1], *a)
        return b

    net = AfterstateNet()
    monkeypatch.setattr(net, "values", _low)
    pol = FitsLookahead(FlatBoundaryRule(), FitsConfig(top=200, after="x.pt"), after=net)
    monkeypatch.setattr(pol, "judge", lambda *a, **k: pytest.fail("the judge judged"))
    assert second_item(pol).heightmap.max() == 5  # the column on the floor, not the slab

    pol = FitsLookahead(FlatBoundaryRule(), FitsConfig(top=200, after="x.pt", keep=2),
                        after=net)
    seen = []

    def judge(c, draws, rule, hints, w, beat=None):
        seen.append(c.heightmap.copy())
        return [0.0, 1.0][len(seen) - 1]  # the second kept candidate keeps more
    monkeypatch.setattr(pol, "judge", judge)
    pol.bind(env)
    obs, _ = env.reset(options={"sequence": seq})
    obs, *_ = env.step(pol.act(obs))
    seen.clear()
    a = pol.act(obs)
    assert len(seen) == 2 and all(hm.max() == 5 for hm in seen)
    b = env.state.bin.copy()
    b.place(env.state.sequence[1], *a)
    assert np.array_equal(b.heightmap, seen[1])


def test_after_state_heightmaps_of_a_finer_bin_are_its_block_maxima():
    from bpp3d.core.bin import Bin

    net = AfterstateNet(AfterConfig(5, 5, 5))
    b = Bin(10, 10, 10)
    b.place((1, 1, 3), 0, 0, 0)  # 3 of 10 high in one fine cell: 2 of 5 on the coarse grid
    want = np.zeros((1, 5, 5), int)
    want[0, 0, 0] = 2
    assert np.array_equal(net.heightmaps([b]), want)
    assert np.array_equal(AfterstateNet(AfterConfig()).heightmaps([b])[0], b.heightmap)
    with pytest.raises(ValueError, match="values 5×5×5 bins"):
        net.heightmaps([Bin(10, 10, 12)])
    with pytest.raises(ValueError, match="fits keep="):
        get_policy("brf+fits:keep=2")
    with pytest.raises(ValueError, match="fits after='pretrained:nothing'"):
        get_policy("brf+fits:after=pretrained:nothing")


def test_cli_train_after_fresh_trains_a_network_for_a_heuristics_lookahead(tmp_path):
    """``--fresh`` with ``brf+fits`` at 20×20, non-unit cartons: a new 20×20 network, saved
    and loadable by ``+fits:after=FILE``; an after= with --fresh, or keep=, is refused."""
    from typer.testing import CliRunner

    from bpp3d.cli import app

    out = tmp_path / "td"
    args = ["train-after", "--fresh", "--policy", "brf+fits:items=nonunit,top=3",
            "--resolution", "20", "--nonunit", "--iterations", "1", "--episodes", "2",
            "--eval-episodes", "2", "--out", str(out)]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["iter"] for x in rows] == [0, 1] and rows[1]["n"] > 0
    net = AfterstateNet.load(out / "last.pt")
    assert (net.cfg.L, net.cfg.W, net.cfg.H) == (20, 20, 20)
    s = evaluate(f"brf+fits:items=nonunit,top=3,after={out / 'last.pt'}",
                 datasets.generate("rs", 2, 20, 5, nonunit=True))["summary"]
    assert 0 < s["utilization_mean"] <= 1
    for bad in (["--policy", f"brf+fits:after={out / 'last.pt'}", "--fresh"],
                ["--policy", f"brf+fits:after={out / 'last.pt'},keep=2"],
                ["--policy", "brf+fits"]):
        r = CliRunner().invoke(app, ["train-after", *bad, "--out", str(tmp_path / "b")])
        assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
        assert not (tmp_path / "b").exists()


def test_the_shipped_non_unit_after_state_network_judges_brfs_candidates():
    """``after=pretrained:nu-20-td`` (20×20×20, trained for ``brf+fits`` on non-unit cartons)
    loads by name, values an empty bin above a half-full one, and values a 100×100 bin on
    its 5 cm lattice."""
    from bpp3d.core.bin import Bin

    p = get_policy("brf+fits:items=nonunit,top=8,after=pretrained:nu-20-td,keep=2")
    assert (p.after.cfg.L, p.after.cfg.W, p.after.cfg.H) == (20, 20, 20)
    hm = np.zeros((2, 20, 20), np.int8)
    hm[1, :10] = 10
    v = p.after.values(hm)
    assert np.isfinite(v).all() and v[0] > v[1]
    b = Bin(100, 100, 100)
    b.place((50, 100, 50), 0, 0, 0)
    assert np.allclose(p.after.score([b]), p.after.values(hm[1:]))
