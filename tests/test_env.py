"""The Gymnasium environment: API contract, masks, termination, vectorization."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import bpp3d  # noqa: F401  (registers the bpp3d/ ids)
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
    assert obs["boxes"].shape == (2, 3) and obs["mask"].shape == (2, 100, 100)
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
    assert obs["boxes"].tolist() == [[1, 2, 3], [4, 5, 1], [0, 0, 0]]
    obs, r, term, _, _ = env.step((0, 0, 0))
    assert not term and obs["boxes"].tolist() == [[4, 5, 1], [0, 0, 0], [0, 0, 0]]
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
        assert obs["boxes"].min() >= 2  # 64-type set: sides 2..5


def test_fixed_set_source_and_seeding():
    ss = datasets.generate("cut2", 5, 10, 1)
    env = OnlineBPPEnv(sequences=ss)
    o1, _ = env.reset(seed=7)
    o2, _ = env.reset(seed=7)
    assert (o1["boxes"] == o2["boxes"]).all()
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


# -- the observation key ``boxes`` (was ``items``) -------------------------------------------
def test_observation_key_is_boxes_and_items_is_deprecated():
    env = OnlineBPPEnv(lookahead=2)
    obs, _ = env.reset(options={"sequence": [[1, 2, 3], [4, 5, 1]]})
    assert set(obs) == set(env.observation_space.spaces) == {"heightmap", "boxes", "mask"}
    assert "items" not in obs and env.observation_space.contains(obs)
    with pytest.warns(DeprecationWarning, match='"items" is now "boxes"'):
        old = obs["items"]
    assert old is obs["boxes"]
    with pytest.raises(KeyError):
        obs["nope"]


def test_visible_reads_either_key():
    import warnings

    from bpp3d.env.types import visible

    boxes = np.array([[2, 2, 2]], np.int32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new key: no warning
        assert visible({"boxes": boxes}) is boxes
    with pytest.warns(DeprecationWarning):
        assert visible({"items": boxes}) is boxes
    with pytest.raises(KeyError, match="boxes"):
        visible({"heightmap": boxes})


def test_policies_accept_the_old_key():
    from bpp3d.agents.registry import get_policy

    env = OnlineBPPEnv()
    obs, _ = env.reset(seed=2)
    for _ in range(3):
        obs, *_ = env.step(get_policy("dblf").act(obs))
    old = {"heightmap": obs["heightmap"], "items": obs["boxes"], "mask": obs["mask"]}
    for name in ("dblf", "br", "bph", "lsah"):
        with pytest.warns(DeprecationWarning):
            assert get_policy(name).act(old) == get_policy(name).act(obs)


# -- the flat, exactly masked action space ---------------------------------------------------
def _feasible_by_stepping(env, a) -> bool:
    import copy

    e = copy.deepcopy(env)
    *_, info = e.step(a)
    return not info.get("invalid", False)


@pytest.mark.parametrize("stability, lookahead", [("stacking_tree", 1), ("centroid", 2)])
def test_flat_mask_is_exact_on_random_states(stability, lookahead):
    env = OnlineBPPEnv(action_space="flat", stability=stability, lookahead=lookahead)
    assert env.action_space == gym.spaces.Discrete(200)
    rng = np.random.default_rng(1)
    states = 0
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(int(rng.integers(2, 12))):
            m = env.action_masks()
            assert m.dtype == bool and m.shape == (200,)
            assert (m == env.state.mask.reshape(-1).astype(bool)).all()
            allowed = np.flatnonzero(m)
            if len(allowed) == 0:
                break
            # every allowed action is feasible and every other one is refused
            assert all(_feasible_by_stepping(env, int(a)) for a in allowed)
            refused = np.setdiff1d(np.arange(200), allowed)
            assert not any(_feasible_by_stepping(env, int(a))
                           for a in rng.choice(refused, min(40, len(refused)), replace=False))
            states += 1
            _, _, term, _, info = env.step(int(rng.choice(allowed)))
            assert not info.get("invalid")
            if term:
                break
    assert states >= 6


def test_flat_index_is_ravel_multi_index():
    env = OnlineBPPEnv(action_space="flat")
    env.reset(options={"sequence": [[5, 3, 2], [1, 1, 1]]})
    a = np.ravel_multi_index((1, 2, 4), (2, 10, 10))
    _, r, term, _, info = env.step(np.int64(a))
    assert not term and not info.get("invalid") and r > 0
    x, y, z, l, w, h = (int(v) for v in env.state.bin.boxes[0])
    assert (x, y, z, l, w, h) == (2, 4, 0, 3, 5, 2)  # orientation 1 swaps l and w
    for bad in [(0, 0, 0), -1, 200, 1.0, "3", np.array([3])]:
        env.reset(options={"sequence": [[1, 1, 1]]})
        _, r, term, _, info = env.step(bad)
        assert term and r == 0.0 and info["invalid"], bad


def test_multidiscrete_marginals_allow_infeasible_triples_the_flat_mask_refuses():
    seq = {"sequence": [[5, 3, 2]]}
    md, flat = OnlineBPPEnv(), OnlineBPPEnv(action_space="flat")
    md.reset(options=seq)
    flat.reset(options=seq)
    m = md.action_masks()
    o, x, y = 0, 7, 0  # 5×3 at x = 7 leaves the bin; x = 7 is allowed for o = 1 (3×5)
    assert m[o] and m[2 + x] and m[12 + y]
    assert not flat.action_masks()[np.ravel_multi_index((o, x, y), (2, 10, 10))]
    *_, info = md.step((o, x, y))
    assert info["invalid"]


def test_check_env_flat():
    check_env(OnlineBPPEnv(action_space="flat"), skip_render_check=True)
    check_env(OnlineBPPEnv(action_space="flat", bin_size=(20, 30, 40), sequences="cut2",
                           lookahead=3, stability="heuristic"), skip_render_check=True)
    with pytest.raises(ValueError, match="action_space"):
        OnlineBPPEnv(action_space="unified")


def test_make_flat_id_and_async_vector_env():
    env = gym.make("bpp3d/OnlineBPP-flat-v0", resolution=20)
    assert env.action_space == gym.spaces.Discrete(2 * 20 * 20)
    env.reset(seed=0)
    assert env.unwrapped.action_masks().shape == (800,)
    env.close()
    envs = gym.make_vec("bpp3d/OnlineBPP-flat-v0", num_envs=2, vectorization_mode="async")
    try:
        envs.reset(seed=0)
        rng = np.random.default_rng(0)
        for _ in range(5):
            masks = envs.call("action_masks")
            acts = np.array([rng.choice(np.flatnonzero(m)) if m.any() else 0 for m in masks])
            obs, r, term, trunc, info = envs.step(acts)
            assert set(obs) == {"heightmap", "boxes", "mask"}
            assert not np.asarray(info.get("invalid", np.zeros(2, bool))).any()
            assert (r[~term] > 0).all()
    finally:
        envs.close()


# -- registration by ``import bpp3d`` -------------------------------------------------------
def _python(code: str):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return p.stdout


def test_import_bpp3d_registers_every_id_without_torch():
    out = _python(
        "import sys, bpp3d\n"
        "assert 'torch' not in sys.modules and 'bpp3d.env.env' not in sys.modules\n"
        "import gymnasium as gym\n"
        "from bpp3d.env.registration import ENV_IDS\n"
        "assert set(ENV_IDS) <= set(gym.registry), sorted(gym.registry)\n"
        "e = gym.make('bpp3d/OnlineBPP-v0'); e.reset(seed=0)\n"
        "f = gym.make('bpp3d/OnlineBPP-flat-v0'); f.reset(seed=0)\n"
        "print(e.action_space, f.action_space, 'torch' in sys.modules)\n")
    assert out.split() == ["MultiDiscrete([", "2", "10", "10])", "Discrete(200)", "False"]


def test_module_prefixed_make_from_a_fresh_process():
    out = _python(
        "import sys, gymnasium as gym\n"
        "assert 'bpp3d' not in sys.modules\n"
        "e = gym.make('bpp3d:bpp3d/OnlineBPP-v0')\n"
        "obs, _ = e.reset(seed=0)\n"
        "print(sorted(obs), 'bpp3d' in sys.modules)\n")
    assert out.strip() == "['boxes', 'heightmap', 'mask'] True"
