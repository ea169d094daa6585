"""``NAME+fits``: a heuristic's top placements judged by the next items that still fit
(bpp3d.agents.fits), and the exact existence test it asks the rule (``any_feasible``)."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bpp3d.agents.fits import FitsConfig, FitsLookahead, parse_fits
from bpp3d.agents.heuristics import FlatBoundaryRule
from bpp3d.agents.registry import get_policy
from bpp3d.core import datasets
from bpp3d.core.bin import Bin
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.env.generator import sequence_with_volumes
from bpp3d.evaluate import evaluate
from bpp3d.stability.rules import any_feasible, feasible_lp, get_rule

from helpers import random_bin

RULES = {r: get_rule(r) for r in ("stacking_tree", "stacking_tree:lp=0", "centroid",
                                   "stacking_tree:drift=0.5")}


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(sorted(RULES)), st.integers(0, 40))
def test_feasible_lp_is_a_placement_of_the_mask(seed, name, tries):
    """None exactly when the mask is empty, else an LP of the mask, on crowded bins and
    large items too, whatever ``tries`` and whatever the hint (feasible or not)."""
    rng = np.random.default_rng(seed)
    b = random_bin(rng, n_items=int(rng.integers(0, 40)), rule="centroid")
    rule = RULES[name]
    for item in rng.integers(1, 8, (4, 3)):
        mass = float(np.prod(item)) * rng.uniform(0.5, 2.0)
        m = rule.mask(b, item, mass=mass)
        hint = (int(rng.integers(2)), int(rng.integers(10)), int(rng.integers(10)))
        lp = feasible_lp(rule, b, item, mass, tries, hint if rng.random() < 0.5 else None)
        assert any_feasible(rule, b, item, mass=mass, tries=tries) == (lp is not None)
        assert (lp is None) == (not m.any())
        if lp is not None:
            assert m[lp]


def _judge_all(pol, env, draws, second=0.0):
    """Each of the heuristic's top candidates' value on ``draws``, in its order."""
    s = env.state
    obs = {"heightmap": s.bin.heightmap, "boxes": s.sequence[s.index][None],
           "mask": s.mask}
    out = []
    for a in pol.base.ranked(obs, pol.cfg.top):
        c = s.bin.copy()
        c.place(s.sequence[s.index], *a)
        out.append((a, pol.judge(c, draws, env.rule, second=second)))
    return out


@pytest.mark.parametrize("second", [0.0, 1.0])
def test_picks_the_first_candidate_keeping_the_most_volume(second):
    """On every decision of a few episodes: the pick is the first of brf's candidates with
    the largest judged value on the same draws (so brf's own pick when it keeps every draw),
    and it is feasible."""
    seqs = datasets.generate("rs", 3, 10, 5)
    pol = get_policy(f"brf+fits:top=6,samples=6,second={second}")
    env = OnlineBPPEnv(stability="stacking_tree")
    pol.bind(env)
    differs = 0
    for i in range(len(seqs)):
        seq, vol = sequence_with_volumes(seqs, i)
        obs, _ = env.reset(options={"sequence": seq, "volumes": vol})
        pol.reset(i)
        done = not obs["mask"].any()
        while not done:
            state = pol.rng.bit_generator.state  # the draws this decision will make
            a = pol.act(obs)
            pol.rng.bit_generator.state = state
            draws = pol.draw((10, 10, 10), pol.cfg.samples)
            vals = _judge_all(pol, env, draws, second)
            best = max(v for _, v in vals)
            assert a == next(c for c, v in vals if v == best)
            differs += a != vals[0][0]
            assert obs["mask"][a]
            obs, _, done, _, _ = env.step(a)
    assert differs > 0  # the lookahead did overrule brf somewhere


def test_second_counts_room_for_two_boxes_of_a_size():
    """Known answer: a 7×7 patch of floor takes one 5×5×6 box but not two (side by side or
    stacked), a 10×10 floor takes both; ``second=w`` adds w × its volume only there."""
    rule = get_rule("stacking_tree")
    narrow = Bin()
    narrow.place((3, 10, 10), 0, 7, 0)   # walls to the top along x = 7..9 and y = 7..9
    narrow.place((7, 3, 10), 0, 0, 7)
    wide = Bin()
    draws = np.array([[5, 5, 6]])
    for b, two in ((narrow, False), (wide, True)):
        assert FitsLookahead.judge(b, draws, rule) == 150.0
        assert FitsLookahead.judge(b, draws, rule, second=0.5) == 150.0 * (1.5 if two else 1)


def test_top_one_and_unbound_are_the_heuristic():
    seqs = datasets.generate("rs", 4, 10, 3)
    one = evaluate("brf+fits:top=1", seqs, episodes=4)["summary"]["utilization_per_episode"]
    brf = evaluate("brf", seqs, episodes=4)["summary"]["utilization_per_episode"]
    assert one == brf
    env = OnlineBPPEnv()
    obs, _ = env.reset(seed=1)
    assert get_policy("brf+fits").act(obs) == FlatBoundaryRule().act(obs)  # never bound


def test_seeded_and_reproducible():
    seqs = datasets.generate("rs", 3, 10, 11)
    a = evaluate("brf+fits:samples=4", seqs, episodes=3)["summary"]
    b = evaluate("brf+fits:samples=4", seqs, episodes=3, workers=2)["summary"]
    assert a["utilization_per_episode"] == b["utilization_per_episode"]


def test_nonunit_items_on_a_fine_grid():
    """The non-unit set's draws at 100×100 are its real sizes (5 cm lattice, whole cells)."""
    pol = FitsLookahead(FlatBoundaryRule(), FitsConfig(items="nonunit"))
    d = pol.draw((100, 100, 100), 200)
    assert d.min() >= 10 and d.max() <= 50 and (d % 5 == 0).all()
    assert len(np.unique(d[:, 0])) == 9


def test_options_and_bad_names():
    assert parse_fits("") == FitsConfig()
    assert parse_fits("top=3,items=nonunit") == FitsConfig(top=3, items="nonunit")
    assert parse_fits("second=0.5").second == 0.5
    for bad in ("top=0", "samples=0", "depth=2", "top=x", "items=nope", "second=-1",
                "second=inf", "second=x"):
        with pytest.raises(ValueError):
            parse_fits(bad)
    for bad in ("br+fits", "brf+fitsy", "pretrained:rs-10+fits"):
        with pytest.raises(ValueError, match="fits"):
            get_policy(bad)


@pytest.mark.parametrize("name", ["brf+fits:top=4,samples=4",
                                  "pretrained:rs-10+critic:top=2,brf=2"])
def test_a_candidate_the_bin_cannot_hold_is_not_played(name):
    """The planning service's mask can come from a finer twin than the bin it plans on
    (non-unit cartons on 10 cm cells): a placement the bin cannot hold is skipped, never placed."""
    b = Bin()
    b.place((2, 2, 9), 0, 0, 0)       # a tower: a 3-high box on it rises over the top
    item = np.array([2, 2, 3])
    mask = np.zeros((2, 10, 10), np.uint8)
    mask[:, 0, 0] = 1                 # the finer twin's word: (0, 0) takes it
    pol = get_policy(name)
    rule = get_rule("stacking_tree")
    assert pol.plan(b, item, 12.0, b.heightmap.copy(), mask, rule)[1:] == (0, 0)  # no raise
    mask[:, 6, 6] = 1                 # and a placement the bin holds too
    a = pol.plan(b, item, 12.0, b.heightmap.copy(), mask, rule)
    assert b.fits(item, *a) and mask[a]
