"""One-step critic lookahead (bpp3d.search.critic) and the joint π(o, x, y) it ranks by."""

import numpy as np
import pytest
import torch

from bpp3d.agents.networks import ActorCritic, NetConfig, state_tensor
from bpp3d.agents.policy import NetPolicy
from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.evaluate import evaluate
from bpp3d.search.critic import CriticConfig, CriticLookahead, parse_critic

from test_agent import batch


@pytest.mark.parametrize("cfg", [dict(heads="spatial"), dict(heads="mlp"),
                                 dict(heads="mlp", conditional=False),
                                 dict(action_space="unified")])
def test_joint_logp_is_the_heads_distribution(rng, cfg):
    """Each feasible entry is forward()'s log-probability of that action, infeasible ones are
    -inf, and the feasible probabilities sum to 1."""
    torch.manual_seed(2)
    net = ActorCritic(NetConfig(**cfg))
    hm, it, mk = batch(rng, B=6)
    s, m = state_tensor(hm, it, mk, 10), torch.as_tensor(mk, dtype=torch.bool)
    lp = net.joint_logp(s, m)
    assert lp.shape == m.shape
    assert torch.isneginf(lp[~m]).all() and torch.isfinite(lp[m]).all()
    assert torch.allclose(lp.exp().flatten(1).sum(1), torch.ones(len(mk)), atol=1e-4)
    for b in range(len(mk)):
        feas = np.argwhere(mk[b])
        pick = feas[rng.choice(len(feas), size=min(5, len(feas)), replace=False)]
        act = torch.as_tensor(pick, dtype=torch.long)
        with torch.no_grad():
            ref = net(s[[b] * len(act)], m[[b] * len(act)], action=act)["logp"]
        assert torch.allclose(lp[b][act[:, 0], act[:, 1], act[:, 2]], ref, atol=1e-5)


def test_joint_logp_refuses_continuous(rng):
    net = ActorCritic(NetConfig(action_space="continuous"))
    hm, it, mk = batch(rng, B=2)
    with pytest.raises(ValueError, match="continuous"):
        net.joint_logp(state_tensor(hm, it, mk, 10), torch.as_tensor(mk, dtype=torch.bool))


def test_parse_and_bad_options():
    assert parse_critic("") == CriticConfig()
    assert parse_critic("top=8, samples=4,tau=0.5") == CriticConfig(8, 4, 0.5)
    assert parse_critic("top=2,brf=2") == CriticConfig(top=2, brf=2)
    for bad in ["top=0", "samples=-1", "tau=nan", "top=x", "depth=2", "top", "items=999",
                "brf=-1", "brf=x"]:
        with pytest.raises(ValueError):
            parse_critic(bad)
    for bad in ["pretrained:rs-10+criticx", "br+critic", "pretrained:rs-10+critic:top=0"]:
        with pytest.raises(ValueError):
            get_policy(bad)


def _net_policy(seed=0, **cfg):
    torch.manual_seed(seed)
    return NetPolicy(ActorCritic(NetConfig(**cfg)))


def test_top_one_is_the_network_itself():
    seqs = datasets.generate("rs", 4, 10, 5)
    a = evaluate("pretrained:rs-10", seqs, record=True)["episodes"]
    b = evaluate("pretrained:rs-10+critic:top=1", seqs, record=True)["episodes"]
    assert [e.placements for e in a] == [e.placements for e in b]


@pytest.mark.parametrize("cfg", [dict(heads="spatial"), dict(heads="mlp"),
                                 dict(action_space="unified")])
def test_only_feasible_placements_and_reproducible(cfg):
    """Untrained networks (any ranking): every chosen placement is in the env's mask (the
    episode would raise otherwise), and a seeded run repeats exactly."""
    seqs = datasets.generate("cut2", 3, 10, 3)
    runs = []
    for _ in range(2):
        pol = CriticLookahead(_net_policy(3, **cfg), CriticConfig(top=5, samples=3))
        env = OnlineBPPEnv(bin_size=(10, 10, 10))
        out = []
        for i in range(len(seqs)):
            pol.reset(i)
            pol.bind(env)
            obs, _ = env.reset(options={"seqset": seqs, "index": i})
            done = False
            while not done:
                a = pol.act(obs)
                assert obs["mask"][a]
                obs, _, done, _, info = env.step(a)
                assert not info.get("invalid")
            out.append([p.to_dict() for p in env.state.bin.placements()])
        runs.append(out)
    assert runs[0] == runs[1]


def test_the_critic_decides_among_the_candidates(monkeypatch):
    """With a stand-in critic that values a low, flat bin (−max height), the policy takes
    the candidate whose resulting bin is lowest — whatever the actor's order."""
    pol = CriticLookahead(_net_policy(4), CriticConfig(top=200, samples=2))
    model = pol.base.model
    monkeypatch.setattr(model, "value", lambda s: -s[:, 0].flatten(1).max(1).values)
    env = OnlineBPPEnv(bin_size=(10, 10, 10))
    pol.bind(env)
    obs, _ = env.reset(options={"sequence": [[5, 5, 2], [2, 2, 5], [1, 1, 1]]})
    obs, *_ = env.step(pol.act(obs))  # a 5×5×2 slab on the floor
    a = pol.act(obs)  # the 2×2×5 column: on the floor next to the slab, never on top of it
    b = env.state.bin.copy()
    b.place(env.state.sequence[1], *a)
    assert b.heightmap.max() == 5
    cands = pol.candidates(obs["heightmap"], env.state.sequence[1], obs["mask"])
    assert len(cands) == int(obs["mask"].sum())  # top=200 covers every feasible LP
    assert all(obs["mask"][c] for c, _ in cands)
    lps = [lp for _, lp in cands]
    assert lps == sorted(lps, reverse=True)


def test_a_next_item_that_fits_nowhere_scores_zero(monkeypatch):
    """A drawn next item with no feasible LP counts 0 (the episode would end there), whatever
    the critic would say. Seven 5×5×4 blocks in two layers leave one 5×5 slot; a 1×1×1 item
    goes on the blocks (the slot stays open, the critic says -1) or into the slot (a 5×5×4
    block then fits nowhere: 0). The lookahead must take the slot."""
    pol = CriticLookahead(_net_policy(5), CriticConfig(top=500, samples=1))
    monkeypatch.setattr(pol, "_item_types", lambda size: np.array([[5, 5, 4]], np.int32))
    monkeypatch.setattr(pol.base.model, "value", lambda s: torch.full((len(s),), -1.0))
    env = OnlineBPPEnv(bin_size=(10, 10, 10))
    pol.bind(env)
    obs, _ = env.reset(options={"sequence": [[5, 5, 4]] * 7 + [[1, 1, 1]]})
    for x, y in [(0, 0), (5, 0), (0, 5), (5, 5), (0, 0), (5, 0), (0, 5)]:
        obs, *_ = env.step((0, x, y))
    assert obs["mask"][0, 0, 0] and obs["mask"][0, 5, 5]  # on the blocks, or in the slot
    o, x, y = pol.act(obs)
    assert x >= 5 and y >= 5  # in the slot
    b = env.state.bin.copy()
    b.place(env.state.sequence[7], o, x, y)
    from bpp3d.stability.rules import get_rule

    assert not get_rule("stacking_tree").mask(b, np.array([5, 5, 4])).any()


def test_cli_and_evaluate_name(tmp_path):
    seqs = datasets.generate("rs", 2, 10, 1)
    r = evaluate("pretrained:rs-10+critic:top=3,samples=2", seqs)
    assert r["summary"]["policy"] == "pretrained:rs-10+critic:top=3,samples=2"
    assert 0 < r["summary"]["utilization_mean"] <= 1


@pytest.mark.parametrize("policy", ["pretrained:rs-10+critic:top=0", "br+critic",
                                    "pretrained:rs-10+critic:depth=2"])
def test_cli_bad_critic_options_one_line(tmp_path, policy):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "bpp3d.cli", "evaluate", "--policy", policy,
                        "--episodes", "1", "--resolution", "10"], capture_output=True,
                       text=True, cwd=tmp_path)
    assert p.returncode != 0
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and "critic" in err[0], p.stderr


def test_cli_evaluate_with_critic(tmp_path):
    from typer.testing import CliRunner

    from bpp3d.cli import app

    js = tmp_path / "r.json"
    r = CliRunner().invoke(app, ["evaluate", "--policy", "pretrained:rs-10+critic:samples=2",
                                 "--dataset", "cut1", "--episodes", "2", "--json", str(js)])
    assert r.exit_code == 0, r.output
    import json

    assert json.loads(js.read_text())["policy"] == "pretrained:rs-10+critic:samples=2"


def test_another_networks_critic_scores(monkeypatch, tmp_path):
    """``value=MODEL``: the base network proposes, MODEL's critic scores (and only it)."""
    pol = get_policy("pretrained:rs-10+critic:top=3,samples=2,value=pretrained:rs-10-acktr")
    assert pol.critic is not pol.base and pol.critic.name == "pretrained:rs-10-acktr"
    called = []
    orig = pol.critic.model.value
    monkeypatch.setattr(pol.critic.model, "value", lambda s: called.append(len(s)) or orig(s))
    monkeypatch.setattr(pol.base.model, "value", lambda s: pytest.fail("base critic used"))
    r = evaluate(pol, datasets.generate("rs", 1, 10, 2))
    assert r["summary"]["utilization_mean"] > 0 and 6 in called
    assert all(c <= 6 and c % 2 == 0 for c in called)  # candidates × samples
    with pytest.raises(ValueError, match="grid"):
        get_policy("pretrained:rs-10+critic:value=pretrained:rs-100")
    with pytest.raises(ValueError):
        get_policy("pretrained:rs-10+critic:value=br")


def test_does_not_combine_with_order_search():
    """In ``evaluate`` the order search would call the critic policy on virtual bins it cannot
    see, so the combination is refused instead of silently running the plain network."""
    with pytest.raises(ValueError, match="one-item search"):
        evaluate("pretrained:rs-10+critic", datasets.generate("rs", 1, 10, 0), lookahead=3,
                 search={"method": "mcts", "simulations": 4})


def test_distilled_models_are_judged_by_their_teachers_critic():
    """models/critics.json: cut1-10 (and its alias) score with rs-10's critic unless value=
    says otherwise; rs-10 scores with its own."""
    for name in ("pretrained:cut1-10", "pretrained:cut2-10"):
        p = get_policy(f"{name}+critic")
        assert p.base.name == name and p.critic.name == "pretrained:rs-10"
        assert get_policy(f"{name}+critic:value={name}").critic.name == name
    p = get_policy("pretrained:rs-10+critic")
    assert p.critic is p.base


def test_brf_adds_the_heuristics_best_placements():
    """``brf=N``: the candidates are the network's top ones, then brf's N best that the
    network did not propose, each with its log π; all feasible; brf's own pick among them."""
    from bpp3d.agents.heuristics import FlatBoundaryRule

    pol = CriticLookahead(_net_policy(5), CriticConfig(top=2, samples=2, brf=3))
    env = OnlineBPPEnv(bin_size=(10, 10, 10))
    obs, _ = env.reset(options={"sequence": [[5, 4, 2], [3, 2, 3], [2, 2, 2]]})
    obs, *_ = env.step(FlatBoundaryRule().act(obs))
    item = env.state.sequence[1]
    net = CriticLookahead(pol.base, CriticConfig(top=2)).candidates(obs["heightmap"], item,
                                                                    obs["mask"])
    cands = pol.candidates(obs["heightmap"], item, obs["mask"])
    best3 = FlatBoundaryRule().ranked(obs, 3)
    assert cands[:2] == net
    assert [a for a, _ in cands[2:]] == [a for a in best3 if a not in {a for a, _ in net}]
    assert FlatBoundaryRule().act(obs) in [a for a, _ in cands] and best3[0] == \
        FlatBoundaryRule().act(obs)
    assert all(obs["mask"][a] for a, _ in cands) and len(set(a for a, _ in cands)) == len(cands)
    full = pol.base.model.joint_logp(*_state(pol.base, obs))[0]
    for a, lp in cands:
        assert lp == pytest.approx(float(full[a]), abs=1e-5)
    assert get_policy("pretrained:rs-10+critic:top=2,brf=2").name.endswith("brf=2")


def _state(policy, obs):
    hm, it, mk = obs["heightmap"][None], obs["boxes"][:1][None], obs["mask"][None]
    _, hm_c, it_c, mk_c = policy._view(hm, it, mk)
    return state_tensor(hm_c, it_c, mk_c, policy.H), torch.as_tensor(mk_c, dtype=torch.bool)
