"""Decoupled actor-critic: masking, log-probs, checkpoints, policy wrapper."""

import math

import numpy as np
import pytest
import torch

from bpp3d.agents.networks import ActorCritic, NetConfig, state_tensor
from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.evaluate import evaluate

from helpers import random_bin


def batch(rng, B=32, R=10):
    from bpp3d.stability.rules import get_rule

    hm, it, mk = [], [], []
    for _ in range(B):
        b = random_bin(rng, n_items=int(rng.integers(0, 25)))
        item = rng.integers(1, 6, 3)
        m = get_rule("centroid").mask(b, item)
        if not m.any():
            item = np.array([1, 1, 1])
            m = get_rule("centroid").mask(b, item)
        hm.append(b.heightmap.copy())
        it.append(item[None])
        mk.append(m)
    return np.stack(hm), np.stack(it), np.stack(mk)


@pytest.mark.parametrize("heads", ["mlp", "spatial"])
def test_masked_sampling_never_infeasible(rng, heads):
    torch.manual_seed(0)
    net = ActorCritic(NetConfig(heads=heads))
    for _ in range(3):
        hm, it, mk = batch(rng)
        s = state_tensor(hm, it, mk, 10)
        m = torch.as_tensor(mk, dtype=torch.bool)
        for _ in range(20):
            a = net(s, m)["action"].numpy()
            assert mk[np.arange(len(a)), a[:, 0], a[:, 1], a[:, 2]].all()


@pytest.mark.parametrize("cond,heads", [(True, "mlp"), (False, "mlp"), (True, "spatial")])
def test_fast_greedy_is_the_mode(rng, cond, heads):
    torch.manual_seed(1)
    net = ActorCritic(NetConfig(conditional=cond, heads=heads))
    hm, it, mk = batch(rng)
    s, m = state_tensor(hm, it, mk, 10), torch.as_tensor(mk, dtype=torch.bool)
    with torch.no_grad():
        assert torch.equal(net.greedy(s, m), net(s, m, greedy=True)["action"])


@pytest.mark.parametrize("heads", ["mlp", "spatial"])
def test_logp_of_given_action_matches_sampling(rng, heads):
    torch.manual_seed(1)
    net = ActorCritic(NetConfig(heads=heads))
    hm, it, mk = batch(rng, B=8)
    s, m = state_tensor(hm, it, mk, 10), torch.as_tensor(mk, dtype=torch.bool)
    out = net(s, m)
    again = net(s, m, action=out["action"])
    assert torch.allclose(out["logp"], again["logp"])
    assert (out["e_inf"] >= 0).all() and (out["e_inf"] <= 3).all()
    assert (out["entropy"] >= 0).all()


def test_unconditional_and_unmasked_variants(rng):
    hm, it, mk = batch(rng, B=4)
    s, m = state_tensor(hm, it, mk, 10), torch.as_tensor(mk, dtype=torch.bool)
    net = ActorCritic(NetConfig(conditional=False))
    assert net(s, m)["action"].shape == (4, 3)
    out = ActorCritic(NetConfig())(s, m, use_mask=False)
    assert out["action"].shape == (4, 3)


@pytest.mark.parametrize("pool", [1, 2])
@pytest.mark.parametrize("heads", ["mlp", "spatial"])
@pytest.mark.parametrize("R", [10, 30, 100])
def test_network_sizes(R, heads, pool):
    net = ActorCritic(NetConfig(R, R, R, channels=16, hidden=64, heads=heads, pool=pool))
    s = torch.zeros(2, 6, R, R)
    m = torch.ones(2, 2, R, R, dtype=torch.bool)
    out = net(s, m)
    assert out["action"][:, 1].max() < R and out["value"].shape == (2,)
    if heads == "spatial":  # full-resolution score maps behind the patchifying stem
        assert net._encode(s)[1].shape == (2, 2, R, R)
    side = {10: 10, 30: 15, 100: 25}[R]  # after the stem (kernel = stride = ⌈R/25⌉)
    side = -(-side // pool)              # pooling rounds up
    assert net.trunk[1].in_features == 16 * side * side
    assert ("pool" in net.cfg.to_dict()) == (pool > 1)  # older checkpoints: no key, pool 1
    again = ActorCritic(NetConfig(**net.cfg.to_dict()))
    again.load_state_dict(net.state_dict())


def test_spatial_heads_at_100_sample_feasible_fine_lps():
    """Behind the stem (100 → 25) the pixel-shuffled score maps still give every fine LP its
    own score: sampling respects a mask that allows single cells off the coarse lattice."""
    torch.manual_seed(0)
    net = ActorCritic(NetConfig(100, 100, 100, channels=8, hidden=16, heads="spatial"))
    rng = np.random.default_rng(0)
    mk = np.zeros((6, 2, 100, 100), dtype=bool)
    for b in range(6):
        for _ in range(3):
            mk[b, rng.integers(2), rng.integers(100), rng.integers(100)] = True
    s = state_tensor(np.zeros((6, 100, 100)), np.full((6, 1, 3), 20), mk, 100)
    m = torch.as_tensor(mk)
    for _ in range(10):
        a = net(s, m)["action"].numpy()
        assert mk[np.arange(6), a[:, 0], a[:, 1], a[:, 2]].all()
    g = net.greedy(s, m).numpy()
    assert mk[np.arange(6), g[:, 0], g[:, 1], g[:, 2]].all()
    assert torch.equal(net.greedy(s, m), net(s, m, greedy=True)["action"])


def test_model_plays_integer_multiples_of_its_grid_on_the_lattice():
    """A 10×10 model on the 100×100 test set (the 10×10 one scaled by 10) plays the same game:
    its placements are ten times the 10×10 ones."""
    pol = "pretrained:rs-10"
    r10 = evaluate(pol, datasets.test_set("rs", 10), rule="stacking_tree", episodes=3,
                   record=True)["episodes"]
    r100 = evaluate(pol, datasets.test_set("rs", 100), rule="stacking_tree", episodes=3,
                    record=True)["episodes"]
    for a, b in zip(r10, r100):
        pa = np.array([p["size"] + p["pos"] for p in a.placements])
        pb = np.array([p["size"] + p["pos"] for p in b.placements])
        assert pa.shape == pb.shape and np.array_equal(10 * pa, pb)
        assert a.utilization == pytest.approx(b.utilization)


def test_lattice_view_and_fallback():
    from bpp3d.agents.policy import _lift, coarse_view

    hm = np.zeros((1, 4, 4), dtype=np.int16)
    hm[0, 1, 0] = 3   # block (0, 0) max 3 → ⌈3/2⌉ = 2
    hm[0, 2, 3] = 4   # block (1, 1) max 4 → 2
    mk = np.zeros((1, 2, 4, 4), dtype=bool)
    mk[0, 1, 2, 0] = True
    hc, ic, mc = coarse_view(hm, np.array([[[3, 2, 1]]]), mk, 2)
    assert hc.tolist() == [[[2, 0], [0, 2]]] and ic.tolist() == [[[2, 1, 1]]]
    assert mc.shape == (1, 2, 2, 2) and mc[0, 1, 1, 0] and mc.sum() == 1
    assert _lift((1, 1, 0), mk[0], mc[0], 2) == (1, 2, 0)
    mk[0, 1, 2, 0], mk[0, 0, 3, 1] = False, True   # only an off-lattice LP is feasible
    assert _lift((1, 1, 0), mk[0], mk[0][:, ::2, ::2], 2) == (0, 3, 1)


@pytest.mark.parametrize("bin_size", [(15, 15, 15), (20, 20, 10), (5, 5, 5)])
def test_model_refuses_bins_off_its_lattice(bin_size):
    pol = get_policy("pretrained:rs-10")
    with pytest.raises(ValueError, match="integer multiples"):
        pol.factor(bin_size)
    assert pol.factor((30, 30, 30)) == 3


def test_checkpoint_roundtrip_and_policy(tmp_path):
    from bpp3d.agents.actor_critic.train import TrainConfig, save_checkpoint

    cfg = TrainConfig(algo="a2c", channels=16, hidden=32)
    net = ActorCritic(cfg.net())
    opt = torch.optim.RMSprop(net.parameters(), lr=1e-3)
    f = tmp_path / "m.pt"
    save_checkpoint(f, net, opt, cfg, {"step": 0})
    ck = torch.load(f, weights_only=True)
    assert ck["config"]["algo"] == "a2c" and ck["net"]["channels"] == 16
    pol = get_policy(str(f))
    env = OnlineBPPEnv()
    obs, _ = env.reset(seed=0)
    a = pol.act(obs)
    assert obs["mask"][a] == 1
    r = evaluate(pol, datasets.generate("rs", 3, 10, 0), episodes=3)["summary"]
    assert r["episodes"] == 3 and r["utilization_mean"] > 0


def test_bad_model_file(tmp_path):
    f = tmp_path / "x.pt"
    f.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="cannot load model"):
        get_policy(str(f))
    with pytest.raises(ValueError, match="no model file"):
        get_policy(str(tmp_path / "missing.pt"))
    with pytest.raises(ValueError, match="no trained model"):
        get_policy("pretrained:nope")


def test_short_training_beats_random(tmp_path):
    from bpp3d.agents.actor_critic.train import TrainConfig, train

    cfg = TrainConfig(algo="a2c", lr=7e-4, steps=16_000, eval_every=16_000,
                      checkpoint_every=16_000, eval_episodes=30, stability="centroid",
                      channels=32, hidden=128, seed=0)
    r = train(cfg, tmp_path / "run", log=lambda m: None)
    ss = datasets.generate("rs", 30, 10, 10_000)  # the run's held-out sequences
    rand = evaluate("random", ss, rule="centroid", episodes=30)["summary"]["utilization_mean"]
    assert r["best_eval_utilization"] > rand + 0.08, (r["best_eval_utilization"], rand)
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ck["state"]["step"] == 16_000 and ck["config"]["algo"] == "a2c"


@pytest.mark.parametrize("algo", ["a2c", "acktr", "ppo"])
def test_resume_continues_identically(tmp_path, algo):
    from bpp3d.agents.actor_critic.train import TrainConfig, train

    def cfg(steps):
        return TrainConfig(algo=algo, lr={"a2c": 7e-4, "acktr": 0.25, "ppo": 2.5e-4}[algo],
                           steps=steps, envs=4,
                           eval_every=400, checkpoint_every=400, eval_episodes=2,
                           channels=8, hidden=16, stability="centroid")
    train(cfg(1200), tmp_path / "full", log=lambda m: None)
    train(cfg(400), tmp_path / "part", log=lambda m: None)
    train(cfg(1200), tmp_path / "part", resume=True, log=lambda m: None)
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("space", ["unified", "continuous"])
def test_other_action_spaces_sample_feasible(rng, space):
    torch.manual_seed(2)
    net = ActorCritic(NetConfig(action_space=space))
    hm, it, mk = batch(rng, B=16)
    s, m = state_tensor(hm, it, mk, 10), torch.as_tensor(mk, dtype=torch.bool)
    for _ in range(10):
        out = net(s, m)
        a = out["action"].numpy()
        assert mk[np.arange(len(a)), a[:, 0], a[:, 1], a[:, 2]].all()
    again = net(s, m, action=out["raw_action"])
    assert torch.allclose(out["logp"], again["logp"])
    assert (again["action"] == out["action"]).all()
    assert ((out["e_inf"] >= 0) & (out["e_inf"] <= 1 + 1e-6)).all()


def test_unknown_action_space():
    with pytest.raises(ValueError, match="action space"):
        ActorCritic(NetConfig(action_space="polar"))
    with pytest.raises(ValueError, match="heads"):
        ActorCritic(NetConfig(heads="deep"))
    with pytest.raises(ValueError, match="spatial heads"):
        ActorCritic(NetConfig(heads="spatial", action_space="unified"))


def test_spatial_heads_factorise_a_joint_softmax_over_feasible_lps(rng):
    """x | o by logsumexp over feasible y, y | (o, x) the row of scores: the product is the
    softmax of orientation o's score map over its feasible LPs."""
    torch.manual_seed(3)
    net = ActorCritic(NetConfig(heads="spatial"))
    hm, it, mk = batch(rng, B=4)
    s, m = state_tensor(hm, it, mk, 10), torch.as_tensor(mk, dtype=torch.bool)
    with torch.no_grad():
        h, S = net._encode(s)
        for b in range(4):
            o = int(m[b].any(2).any(1).float().argmax())
            lps = torch.nonzero(m[b, o])
            acts = torch.cat([torch.full((len(lps), 1), o), lps], 1)
            lp = net(s[b:b + 1].expand(len(lps), -1, -1, -1),
                     m[b:b + 1].expand(len(lps), -1, -1, -1), action=acts)["logp"]
            lp_o = torch.log_softmax(net.head_o(h[b]), 0)
            feasible_o = m[b].flatten(1).any(1)
            lp_o = torch.where(feasible_o, lp_o, torch.tensor(math.log(1e-20)))
            lp_o = lp_o - torch.logsumexp(lp_o, 0)
            joint = torch.log_softmax(S[b, o][m[b, o]], 0)
            assert torch.allclose(lp - lp_o[o], joint, atol=1e-5)


def test_training_runs_with_spatial_heads(tmp_path):
    from bpp3d.agents.actor_critic.train import TrainConfig, train

    cfg = TrainConfig(steps=400, envs=4, eval_every=400, checkpoint_every=400, eval_episodes=2,
                      channels=8, hidden=16, heads="spatial")
    r = train(cfg, tmp_path / "sp", log=lambda m: None)
    assert r["step"] == 400 and 0 < r["best_eval_utilization"] <= 1
    from bpp3d.agents.policy import NetPolicy

    assert NetPolicy.load(tmp_path / "sp" / "checkpoint.pt").model.cfg.heads == "spatial"


def test_training_on_nonunit_items(tmp_path, monkeypatch):
    """``nonunit`` reaches the training envs and the held-out set, and the checkpoint keeps it."""
    from bpp3d.agents.actor_critic import train as T
    from bpp3d.core import datasets

    seen, gen = [], datasets.generate

    def spy_generate(*a, **kw):
        seen.append((a[1], kw.get("nonunit")))  # (count, nonunit)
        return gen(*a, **kw)

    monkeypatch.setattr(datasets, "generate", spy_generate)
    cfg = T.TrainConfig(algo="a2c", lr=7e-4, resolution=20, nonunit=True, steps=200, envs=4,
                        eval_every=200, checkpoint_every=200, eval_episodes=2, channels=8,
                        hidden=16)
    T.train(cfg, tmp_path / "nu", log=lambda m: None)
    assert (2, True) in seen and (2, False) not in seen  # the held-out set (2 sequences)
    ck = T.load_checkpoint(tmp_path / "nu" / "checkpoint.pt")
    assert ck["config"]["nonunit"] is True
    envs = T._load_envs(tmp_path / "nu" / "envs.pkl", 200)  # the rollout envs, as saved
    assert all(e.generator.nonunit for e in envs.envs)
    for nonunit in (True, False):  # non-unit sides (0.15 of the bin: 3 cells) vs unit ones
        env = T.BatchEnv(1, seed=0, bin_size=(20, 20, 20), sequences="rs", nonunit=nonunit)
        seq = env.envs[0].generator(np.random.default_rng(0))[0]
        assert bool((seq % 2).any()) is nonunit


@pytest.mark.parametrize("space", ["unified", "continuous"])
def test_training_runs_with_other_action_spaces(tmp_path, space):
    from bpp3d.agents.actor_critic.train import TrainConfig, train

    cfg = TrainConfig(algo="a2c", lr=7e-4, steps=400, envs=4, eval_every=400,
                      checkpoint_every=400, eval_episodes=2, channels=8, hidden=16,
                      action_space=space)
    r = train(cfg, tmp_path / space, log=lambda m: None)
    assert r["step"] == 400 and 0 < r["best_eval_utilization"] <= 1


def test_model_policy_with_worker_processes(tmp_path):
    """A torch policy in worker processes (a forked child of a torch parent can deadlock)."""
    import json
    import subprocess
    import sys

    from bpp3d.agents.actor_critic.train import TrainConfig, save_checkpoint

    cfg = TrainConfig(algo="a2c", channels=8, hidden=16)
    net = ActorCritic(cfg.net())
    f = tmp_path / "m.pt"
    save_checkpoint(f, net, torch.optim.RMSprop(net.parameters()), cfg, {"step": 0})
    out = {}
    for w in (1, 2):
        js = tmp_path / f"w{w}.json"
        subprocess.run([sys.executable, "-m", "bpp3d.cli", "evaluate", "--policy", str(f),
                        "--episodes", "6", "--workers", str(w), "--json", str(js)],
                       check=True, timeout=180, capture_output=True)
        out[w] = json.loads(js.read_text())["utilization_mean"]
    assert out[1] == out[2] > 0


def test_imitation_demos_are_the_teachers_feasible_choices():
    from bpp3d.agents.actor_critic import imitation
    from bpp3d.agents.vec import BatchEnv

    envs = BatchEnv(3, seed=5, sequences="rs", stability="centroid")
    d = imitation.collect(envs, get_policy("br"), 6)
    assert len(d) > 6 * 5
    a = d.action
    assert d.mask[np.arange(len(a)), a[:, 0], a[:, 1], a[:, 2]].all()   # feasible labels
    # returns are rewards-to-go (γ = 1): positive, falling within an episode, so each of
    # the 6 episodes starts where the return jumps up
    assert (d.ret > 0).all()
    assert len(np.flatnonzero(np.r_[True, d.ret[1:] > d.ret[:-1]])) == 6


def test_imitation_fit_learns_the_teacher(tmp_path):
    from bpp3d.agents.actor_critic import imitation
    from bpp3d.agents.vec import BatchEnv

    torch.manual_seed(0)
    envs = BatchEnv(4, seed=1, sequences="rs", stability="centroid")
    d = imitation.collect(envs, get_policy("dblf"), 4)
    net = ActorCritic(NetConfig(channels=16, hidden=64))
    first = imitation.fit(net, d, 10, epochs=1, batch=32, log=lambda s: None)
    last = imitation.fit(net, d, 10, epochs=25, batch=32, log=lambda s: None)
    assert last["actor_nll"] < 0.6 * first["actor_nll"]
    assert last["teacher_agreement"] > max(0.4, first["teacher_agreement"] + 0.2)


def test_train_with_imitation_warm_start(tmp_path):
    from bpp3d.agents.actor_critic.train import TrainConfig, train

    cfg = TrainConfig(steps=200, envs=4, eval_every=200, checkpoint_every=200, eval_episodes=2,
                      channels=8, hidden=16, stability="centroid", bc="dblf", bc_episodes=4,
                      bc_epochs=1)
    train(cfg, tmp_path / "run", log=lambda m: None)
    bc = torch.load(tmp_path / "run" / "bc.pt", weights_only=True)
    assert bc["state"]["history"][0]["bc"] == "dblf"
    assert (tmp_path / "run" / "checkpoint.pt").is_file()


def test_model_policy_reads_boxes_and_still_the_old_items_key():
    pol = get_policy("pretrained:rs-10")
    env = OnlineBPPEnv()
    obs, _ = env.reset(seed=4)
    for _ in range(4):
        obs, *_ = env.step(pol.act(obs))
    old = {"heightmap": obs["heightmap"], "items": obs["boxes"], "mask": obs["mask"]}
    with pytest.warns(DeprecationWarning, match='"boxes"'):
        a_old = pol.act(old)
    assert a_old == pol.act(obs) and obs["mask"][a_old]
    with pytest.raises(KeyError, match="boxes"):
        pol.act({"heightmap": obs["heightmap"], "mask": obs["mask"]})
