"""The Gymnasium environment: API contract, masks, termination, vectorization."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import bpp3d.env  # noqa: F401  (registers bpp3d/OnlineBPP-v0)
from bpp3d.core import datasets
from bpp3d.env.env import OnlineBPPEnv


def test_check_env():
    check_env(OnlineBPPEnv(), skip_render_check=True)
    check_env(OnlineBPPEnv(bin_size=(20, 30, 40), sequences="cut2", lookahead=3,
                           stability="heuristic"), skip_render_check=True)
    with pytest.raises(ValueError, match="divisible by 10"):
        OnlineBPPEnv(bin_size=(20, 15, 12), sequences="rs")


def test_make_and_spaces():
    env = gym.make("bpp3d/OnlineBPP-v0", resolution=100, sequences="cut1", lookahead=2)
    obs, info = env.reset(seed=0)
    assert obs["heightmap"].shape == (100, 100)
    assert obs["items"].shape == (2, 3) and obs["mask"].shape == (2, 100, 100)
    assert env.action_space.nvec.tolist() == [2, 100, 100]
    assert info["items"] == 0 and info["utilization"] == 0.0
    env.close()


def test_episode_rewards_sum_to_10x_utilization():
    env = OnlineBPPEnv()
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    total, steps, terminated = 0.0, 0, False
    while not terminated:
        idx = np.flatnonzero(obs["mask"])
        a = np.unravel_index(idx[rng.integers(len(idx))], obs["mask"].shape)
        obs, r, terminated, truncated, info = env.step(a)
        assert not info.get("invalid")
        total += r
        steps += 1
    assert info["items"] == steps
    assert total == pytest.approx(10 * info["utilization"])
    # terminated because the current item has no feasible placement (or the sequence ended)
    assert not obs["mask"].any()


def test_invalid_action_terminates_with_zero_reward():
    env = OnlineBPPEnv()
    obs, _ = env.reset(options={"sequence": [[5, 5, 5], [2, 2, 2]]})
    obs, r, term, trunc, info = env.step((0, 9, 9))  # 5x5 item at (9, 9) leaves the bin
    assert term and r == 0.0 and info["invalid"] and info["items"] == 0
    obs, _ = env.reset(options={"sequence": [[5, 5, 5], [2, 2, 2]]})
    for bad in [(3, 0, 0), (0, -1, 0), "nonsense", (0, 0)]:
        env.reset(options={"sequence": [[5, 5, 5]]})
        _, r, term, _, info = env.step(bad)
        assert term and r == 0.0 and info["invalid"]


def test_sequence_end_and_lookahead_padding():
    env = OnlineBPPEnv(lookahead=3)
    obs, _ = env.reset(options={"sequence": [[1, 2, 3], [4, 5, 1]]})
    assert obs["items"].tolist() == [[1, 2, 3], [4, 5, 1], [0, 0, 0]]
    obs, r, term, _, _ = env.step((0, 0, 0))
    assert not term and obs["items"].tolist() == [[4, 5, 1], [0, 0, 0], [0, 0, 0]]
    obs, r, term, _, info = env.step((0, 2, 0))
    assert term and info["items"] == 2 and not obs["mask"].any()


def test_action_masks_sb3_convention():
    env = OnlineBPPEnv()
    env.reset(options={"sequence": [[5, 3, 2]]})
    m = env.action_masks()
    assert m.shape == (2 + 10 + 10,)
    assert m[:2].all() and m[2:2 + 8].all() and not m[2 + 8:2 + 10].any()  # x ≤ 7 for o=1 (w=3)
    assert m[12:12 + 8].all() and not m[12 + 8:].any()


def test_stacking_respects_rule():
    env = OnlineBPPEnv(stability="centroid")
    obs, _ = env.reset(options={"sequence": [[1, 1, 2], [4, 4, 1]]})
    obs, *_ = env.step((0, 0, 0))
    # 4x4 item on a 1x1 post at the corner: centroid (2, 2) far outside the post -> infeasible
    assert obs["mask"][0, 0, 0] == 0
    assert obs["mask"][0, 1, 0] == 1  # beside the post on the floor


def test_item_set_option():
    env = OnlineBPPEnv(item_set="64")
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        assert obs["items"].min() >= 2  # 64-type set: sides 2..5


def test_fixed_set_source_and_seeding():
    ss = datasets.generate("cut2", 5, 10, 1)
    env = OnlineBPPEnv(sequences=ss)
    o1, _ = env.reset(seed=7)
    o2, _ = env.reset(seed=7)
    assert (o1["items"] == o2["items"]).all()
    with pytest.raises(ValueError, match="bin"):
        OnlineBPPEnv(bin_size=(20, 20, 20), sequences=ss)
    with pytest.raises(ValueError, match="lookahead"):
        OnlineBPPEnv(lookahead=0)


def test_async_vector_env():
    envs = gym.make_vec("bpp3d/OnlineBPP-v0", num_envs=2, vectorization_mode="async")
    obs, _ = envs.reset(seed=0)
    assert obs["mask"].shape == (2, 2, 10, 10)
    actions = []
    for i in range(2):
        idx = np.flatnonzero(obs["mask"][i])
        actions.append(np.unravel_index(idx[0], (2, 10, 10)))
    obs, r, term, trunc, info = envs.step(np.array(actions))
    assert (r > 0).all()
    envs.close()


def test_render_ansi():
    env = OnlineBPPEnv(render_mode="ansi")
    env.reset(options={"sequence": [[2, 2, 2]]})
    env.step((0, 0, 0))
    assert "Bin(10x10x10, 1 boxes" in env.render()
