"""Heuristic baselines: feasible actions only, known choices, evaluation determinism."""

import numpy as np
import pytest
import torch

from bpp3d.agents.heuristics import HEURISTICS
from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.evaluate import evaluate


@pytest.mark.parametrize("name", sorted(HEURISTICS))
def test_policies_only_pick_feasible(name):
    env = OnlineBPPEnv(stability="heuristic")
    pol = get_policy(name)
    for ep in range(3):
        obs, _ = env.reset(seed=ep)
        term = False
        while not term:
            a = pol.act(obs)
            assert obs["mask"][a] == 1
            obs, _, term, _, info = env.step(a)
            assert not info.get("invalid")


def test_dblf_known_choice():
    env = OnlineBPPEnv()
    obs, _ = env.reset(options={"sequence": [[3, 2, 2], [3, 2, 2]]})
    assert get_policy("dblf").act(obs) == (0, 0, 0)
    obs, *_ = env.step((0, 0, 0))
    # deepest first: x = 0 next to the first box (y = 2) rather than on top of it
    assert get_policy("dblf").act(obs) == (0, 0, 2)


def test_hm_prefers_filling_a_hole():
    env = OnlineBPPEnv(stability="none")
    seq = [[2, 10, 3], [2, 10, 3], [2, 10, 2]]
    obs, _ = env.reset(options={"sequence": seq})
    obs, *_ = env.step((0, 0, 0))
    obs, *_ = env.step((0, 4, 0))
    # the 2x10 slot between the two walls at x = 2 costs no wasted volume
    assert get_policy("hm").act(obs) in [(0, 2, 0), (0, 6, 0), (0, 8, 0)]
    o, x, y = get_policy("br").act(obs)
    assert (o, x, y) == (0, 2, 0)  # br: contact on both sides


def test_unknown_policy():
    with pytest.raises(ValueError, match="unknown policy"):
        get_policy("genius")
    with pytest.raises(ValueError, match="not available"):
        get_policy("pretrained:rs-200")  # no 200×200 model ships


@pytest.mark.parametrize("name, data, R", [("rs-10", "rs", 10), ("rs-10-acktr", "rs", 10),
                                           ("cut1-10", "cut1", 10), ("cut2-10", "cut2", 10),
                                           ("rs-100", "rs", 100)])
def test_shipped_model_loads_and_plays(name, data, R):
    p = get_policy(f"pretrained:{name}")
    assert p.model.cfg.L == R
    r = evaluate(p, datasets.test_set(data, R), rule="stacking_tree", episodes=3)
    # run_episode raises on an infeasible action; a trained model packs well past random
    assert r["summary"]["utilization_mean"] > 0.5


def test_aliased_models_are_one_network():
    from bpp3d.agents.registry import pretrained_names

    names = pretrained_names()
    assert {"pretrained:rs-10", "pretrained:cut1-10", "pretrained:cut2-10"} <= set(names)
    a, b = get_policy("pretrained:cut2-10"), get_policy("pretrained:cut1-10")
    assert a.name == "pretrained:cut2-10"
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_evaluate_workers_identical_to_serial():
    ss = datasets.generate("rs", 12, 10, 5)
    a = evaluate("random", ss, rule="centroid", seed=3, workers=1, record=True)
    b = evaluate("random", ss, rule="centroid", seed=3, workers=2, record=True)
    assert [e.placements for e in a["episodes"]] == [e.placements for e in b["episodes"]]
    assert a["summary"]["utilization_mean"] == b["summary"]["utilization_mean"]


def test_heuristics_beat_random_on_rs():
    ss = datasets.test_set("rs", 10)
    r = evaluate("random", ss, episodes=40)["summary"]["utilization_mean"]
    for name in ("dblf", "br"):
        assert evaluate(name, ss, episodes=40)["summary"]["utilization_mean"] > r + 0.1


@pytest.mark.parametrize("name", ["br", "brf", "dblf", "bph", "lsah", "hm"])
def test_a_square_item_whose_mask_differs_by_orientation_gets_a_feasible_pick(name):
    """The service's fine twin masks a 15×20 cm box (2×2 cells) at its real sizes: it may fit
    turned and not straight. The heuristics pick from the turned orientation then, instead
    of returning a placement the mask forbids."""
    from bpp3d.agents.registry import get_policy

    mask = np.zeros((2, 4, 4), dtype=np.uint8)
    mask[1, 1, 2] = 1
    obs = {"heightmap": np.zeros((4, 4), np.int32), "boxes": np.array([[2, 2, 1]]),
           "mask": mask}
    o, x, y = get_policy(name).act(obs)
    assert mask[o, x, y], (o, x, y)


def _two_slots():
    """A 6×6 height map with two 2×2 floor slots of equal lateral contact for a 2×2×2 box:
    (0, 0) between the walls and stacks 5 high, (3, 3) ringed by stacks 2 high (level with
    the box's top)."""
    hm = np.zeros((6, 6), np.int32)
    hm[2, 0:2] = hm[0:2, 2] = 5
    hm[2, 3:5] = hm[5, 3:5] = hm[3:5, 2] = hm[3:5, 5] = 2
    mask = np.zeros((2, 6, 6), np.uint8)
    mask[0, 0, 0] = mask[0, 3, 3] = 1
    return {"heightmap": hm, "boxes": np.array([[2, 2, 2]]), "mask": mask}


def test_flush_top_counts_the_perimeter_level_with_the_top():
    from bpp3d.agents.heuristics import flush_top, side_contact

    hm = _two_slots()["heightmap"]
    xs, ys, z = np.array([0, 3]), np.array([0, 3]), np.array([0, 0])
    assert side_contact(hm, xs, ys, z, 2, 2, 2).tolist() == [16, 16]
    assert flush_top(hm, xs, ys, z, 2, 2, 2).tolist() == [0, 8]
    assert flush_top(hm, xs, ys, z, 2, 2, 5).tolist() == [4, 0]  # a 5-high box: level at (0, 0)


def test_brf_takes_the_level_slot_where_br_ties_on_contact():
    obs = _two_slots()
    assert get_policy("br").act(obs) == (0, 0, 0)  # contact ties; then DBL
    assert get_policy("brf").act(obs) == (0, 3, 3)  # its top is level with its neighbours


def test_brf_avoids_trapping_volume_under_the_box():
    """In the corner, on a 1-cell stub 3 high (walls on two sides, 9 cells of volume trapped
    under the box), or alone on the floor: br takes the contact, brf the floor."""
    hm = np.zeros((6, 6), np.int32)
    hm[0, 0] = 3
    mask = np.zeros((2, 6, 6), np.uint8)
    mask[0, 0, 0] = mask[0, 3, 3] = 1
    obs = {"heightmap": hm, "boxes": np.array([[2, 2, 2]]), "mask": mask}
    assert get_policy("br").act(obs) == (0, 0, 0)
    assert get_policy("brf").act(obs) == (0, 3, 3)
