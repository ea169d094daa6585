"""``bpp3d/MultiPallet-v0`` (issue 26, several pallets): the env's pallets, closing and reward
against the offline planner (``bpp3d.search.pallets``) on the same streams, and its contract."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import bpp3d  # noqa: F401 - registers the env ids
from bpp3d.agents.registry import get_policy
from bpp3d.env.generator import draw_stream
from bpp3d.env.pallets import MultiPalletEnv, close_key, room
from bpp3d.search.pallets import MultiPalletPlanner, pack_stream


def _first_fit(env, obs, pol):
    """The planner's first_fit through the env: the first open pallet (by opening order)
    with a feasible placement, the policy's pick there."""
    u = env.unwrapped
    for s in sorted(range(u.n), key=lambda j: u.ids[j]):
        m = obs["mask"][s]
        if m.any():
            o, x, y = (int(v) for v in pol.act({"heightmap": obs["heightmaps"][s],
                                                "boxes": obs["boxes"][:1], "mask": m}))
            return np.array([s, o, x, y])
    raise AssertionError("no pallet takes the box, yet the env showed it")


@pytest.mark.parametrize("close", ["space", "fullest"])
@pytest.mark.parametrize("n", [1, 3])
def test_first_fit_through_the_env_is_the_planners(n, close):
    items, vols = draw_stream("rs", 150, (10, 10, 10), 4)
    env = gym.make("bpp3d/MultiPallet-v0", pallets=n, close=close)
    pol = get_policy("br")
    obs, info = env.reset(options={"items": items, "volumes": vols})
    ret, done = 0.0, False
    while not done:
        obs, r, done, trunc, info = env.step(_first_fit(env, obs, pol))
        assert not info.get("invalid") and not trunc
        ret += r
    res = pack_stream(MultiPalletPlanner(get_policy("br"), n, "first_fit", close=close),
                      items, vols)
    assert info["pallets_used"] == len(res.pallets)
    assert info["closed"] == pytest.approx([p.utilization for p in res.pallets])
    # the return: the volume in pallets less the pallets used
    assert ret == pytest.approx(vols.sum() / 1000 - len(res.pallets))
    assert info["unplaced"] == 0 and info["box"] == 150


def test_masks_are_the_env_rule_per_pallet_and_an_infeasible_action_ends_it():
    env = MultiPalletEnv(pallets=2, stream=50, action_space="flat")
    obs, _ = env.reset(seed=1)
    assert obs["mask"].shape == (2, 2, 10, 10) and obs["heightmaps"].shape == (2, 10, 10)
    assert (env.action_masks() == obs["mask"].reshape(-1).astype(bool)).all()
    a = int(np.flatnonzero(env.action_masks())[0])
    obs, r, done, _, info = env.step(a)
    assert info["pallet"] == 0 and r == pytest.approx(env.volumes[0] / 1000 - 1)
    bad = int(np.flatnonzero(~env.action_masks())[0])
    _, r, done, _, info = env.step(bad)
    assert done and r == 0.0 and info["invalid"]
    md = MultiPalletEnv(pallets=2, stream=50)
    obs, _ = md.reset(seed=1)
    m = md.action_masks()
    assert m.shape == (2 + 2 + 10 + 10,) and m[:2].all()


def test_a_box_no_empty_pallet_takes_is_skipped():
    items = np.array([[3, 3, 3], [5, 5, 11], [2, 2, 2]], np.int32)
    env = MultiPalletEnv(pallets=2)
    obs, info = env.reset(options={"items": items})
    obs, _, done, _, info = env.step(_first_fit(env, obs, get_policy("br")))
    assert info["unplaced"] == 1 and info["box"] == 2 and not done
    obs, _, done, _, info = env.step(_first_fit(env, obs, get_policy("br")))
    assert done and info["pallets_used"] == 1


def test_close_key_prefers_least_room_then_fullest():
    from bpp3d.core.bin import Bin

    slab, bridge = Bin(), Bin()
    slab.place((10, 10, 6), 0, 0, 0)
    bridge.place((1, 10, 8), 0, 0, 0)
    bridge.place((1, 10, 8), 0, 9, 0)
    bridge.place((10, 10, 1), 0, 0, 0)
    assert room(slab) == pytest.approx(0.4) and room(bridge) == pytest.approx(0.1)
    assert close_key(bridge) > close_key(slab)
    assert close_key(slab, "fullest") > close_key(bridge, "fullest")


@pytest.mark.parametrize("kw, msg", [({"pallets": 0}, "pallets"), ({"close": "oldest"},
                                                                    "closing rule"),
                                     ({"stream": 0}, "stream"), ({"lookahead": 0},
                                                                 "lookahead"),
                                     ({"action_space": "box"}, "action_space")])
def test_bad_options_raise_one_line_errors(kw, msg):
    with pytest.raises(ValueError, match=msg):
        MultiPalletEnv(**kw)


def test_lookahead_shows_the_next_boxes_zero_padded_at_the_end():
    items = np.array([[1, 2, 3], [2, 2, 2], [3, 1, 1]], np.int32)
    env = MultiPalletEnv(pallets=2, lookahead=4)
    obs, _ = env.reset(options={"items": items})
    assert obs["boxes"].tolist() == [[1, 2, 3], [2, 2, 2], [3, 1, 1], [0, 0, 0]]
    obs, *_ = env.step(_first_fit(env, obs, get_policy("br")))
    assert obs["boxes"].tolist() == [[2, 2, 2], [3, 1, 1], [0, 0, 0], [0, 0, 0]]
