"""Collision-free reward (section 3.3): safe cells and V_safe."""

import numpy as np
import pytest

from bpp3d.env.env import OnlineBPPEnv
from bpp3d.env.reward import safe_cells, safe_volume


def test_safe_cells_known_answer():
    hm = np.zeros((4, 3), dtype=np.int32)
    hm[2, 1] = 5  # a stack in the middle of column y = 1
    ok = safe_cells(hm, "+x")  # the arm comes from x = L
    assert ok[:, 0].all() and ok[:, 2].all()
    assert ok[3, 1] and ok[2, 1] and not ok[1, 1] and not ok[0, 1]
    ok = safe_cells(hm, "-x")
    assert ok[0, 1] and ok[1, 1] and ok[2, 1] and not ok[3, 1]
    assert safe_volume(hm, 10, "+x") == 10 * 12 - 5 - 2 * 10


def test_far_to_near_scores_higher():
    near = np.zeros((10, 10), dtype=np.int32)
    far = near.copy()
    near[8:10, :] = 5  # a wall next to the entrance blocks everything behind it
    far[0:2, :] = 5
    assert safe_volume(far, 10) > safe_volume(near, 10)


def test_entrance_y_is_transpose():
    rng = np.random.default_rng(0)
    hm = rng.integers(0, 10, (6, 8))
    assert (safe_cells(hm, "+y") == safe_cells(hm.T, "+x").T).all()
    with pytest.raises(ValueError, match="entrance"):
        safe_cells(hm, "up")


def test_env_reward_with_beta():
    env = OnlineBPPEnv(reward_beta=0.1, safe_lps="cells")
    env.reset(options={"sequence": [[2, 2, 2]]})
    _, r, *_ = env.step((0, 0, 0))
    hm = env.state.bin.heightmap
    assert r == pytest.approx(10 * 8 / 1000 + 0.1 * safe_volume(hm, 10) / 1000)
    # default: only the next item's feasible LPs count; none after the last item
    env = OnlineBPPEnv(reward_beta=0.1)
    env.reset(options={"sequence": [[2, 2, 2], [5, 5, 5]]})
    obs, r, *_ = env.step((0, 0, 0))
    feas = obs["mask"].any(axis=0).astype(bool)
    assert r == pytest.approx(10 * 8 / 1000 + 0.1 * safe_volume(obs["heightmap"], 10, "+x", feas)
                              / 1000)
    assert safe_volume(obs["heightmap"], 10, "+x", feas) < safe_volume(obs["heightmap"], 10)
    _, r, *_ = env.step((0, 5, 5))
    assert r == pytest.approx(10 * 125 / 1000)
    with pytest.raises(ValueError, match="entrance"):
        OnlineBPPEnv(entrance="top")
