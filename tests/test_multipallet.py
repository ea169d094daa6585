"""Several pallets at once (bpp3d.search.pallets): every box on exactly one pallet, each
pallet feasible under the rule, N = 1 is the single-bin episode with pallet turnover."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from bpp3d.agents.registry import get_policy
from bpp3d.cli import app
from bpp3d.core import datasets
from bpp3d.core.bin import Bin
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.env.generator import draw_stream, sequence_with_volumes
from bpp3d.evaluate import run_episode
from bpp3d.search.pallets import (PALLET_CHOICES, MultiPalletPlanner, evaluate_pallets,
                                  pack_stream)
from bpp3d.stability.rules import get_rule

runner = CliRunner()


def _overlap(p, q) -> bool:
    return all(p[i] < q[i] + q[i + 3] and q[i] < p[i] + p[i + 3] for i in range(3))


def check_invariants(res, items, vols, n_open):
    """Each box on one pallet exactly (or reported not placed), no overlaps, every pallet
    rebuilt box by box in a fresh bin under the rule, at least the volume lower bound."""
    rule = get_rule("stacking_tree")
    seen = [b for p in res.pallets for b in p.boxes]
    assert sorted(seen + res.unplaced) == list(range(len(items)))
    assert [a.box for a in res.assignments] == list(range(len(items)))
    by_id = {p.id: p for p in res.pallets}
    for a in res.assignments:
        if a.pallet >= 0:
            assert a.box in by_id[a.pallet].boxes
    for p in res.pallets:
        assert p.bin.n == len(p.boxes) > 0
        boxes = p.bin.boxes[:p.bin.n]
        for i in range(len(boxes)):
            for j in range(i):
                assert not _overlap(boxes[i], boxes[j]), (p.id, i, j)
        fresh = Bin(*p.bin.size)
        for k, (b, pl) in enumerate(zip(p.boxes, p.bin.placements())):
            assert tuple(items[b]) == pl.item
            o, (x, y, z) = pl.orientation, pl.pos
            assert rule.feasible(fresh, items[b], o, x, y, mass=float(vols[b])), (p.id, k)
            assert fresh.place(items[b], o, x, y, volume=float(vols[b])).pos == (x, y, z)
    assert len(res.pallets) >= res.lower_bound
    assert res.lower_bound * res.pallet_volume >= res.placed_volume - 1e-6
    closes = sum(a.closed is not None for a in res.assignments)
    assert len(res.pallets) <= closes + n_open


@pytest.fixture(scope="module")
def stream():
    return draw_stream("rs", 160, (10, 10, 10), seed=3)


@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("choice", PALLET_CHOICES)
def test_invariants_br(stream, n, choice):
    items, vols = stream
    pl = MultiPalletPlanner(get_policy("br"), n, choice)
    res = pack_stream(pl, items, vols)
    check_invariants(res, items, vols, n)
    assert not res.unplaced and len(res.decision_ms) == len(items)
    assert len(pl.open) == 0 and len(res.pallets) >= 4  # 160 RS boxes fill several pallets


def test_n1_is_single_bin_episodes_with_turnover(stream):
    """N = 1: pallet j gets the placements of a plain env episode on the stream from the
    box that opened it (the env ends at the first box that does not fit)."""
    items, vols = stream
    for choice in ("first_fit", "best_fit"):
        res = pack_stream(MultiPalletPlanner(get_policy("br"), 1, choice), items, vols)
        env, start = OnlineBPPEnv(), 0
        for p in res.pallets:
            assert p.boxes == list(range(start, start + len(p.boxes)))
            ep = run_episode(env, get_policy("br"), items[start:], vols[start:], record=True)
            assert ep.items == p.bin.n
            assert env.state.bin.placements() == p.bin.placements()
            start += p.bin.n
        assert start == len(items)


def test_more_pallets_fill_no_worse_on_average(stream):
    items, vols = stream
    used = {n: len(pack_stream(MultiPalletPlanner(get_policy("br"), n), items, vols).pallets)
            for n in (1, 3)}
    assert used[3] <= used[1]


def test_unplaceable_box_is_reported_and_closes_nothing():
    items = np.array([[3, 3, 3], [5, 5, 11], [2, 2, 2]], np.int32)  # taller than the pallet
    pl = MultiPalletPlanner(get_policy("br"), 2, "first_fit")
    res = pack_stream(pl, items, np.prod(items, axis=1).astype(float))
    assert res.unplaced == [1] and res.assignments[1].pallet == -1
    assert all(a.closed is None for a in res.assignments)
    assert len(res.pallets) == 1 and res.pallets[0].boxes == [0, 2]


def test_first_fit_takes_the_first_pallet_that_fits():
    pl = MultiPalletPlanner(get_policy("br"), 3, "first_fit")
    for _ in range(4):  # 4 half-height slabs: the first pallet takes 2, then none fits
        pl.place((10, 10, 5))
    assert [p.bin.n for p in sorted(pl.open, key=lambda p: p.id)] == [2, 2, 0]
    a = pl.place((10, 10, 5))
    assert a.pallet == 2 and a.closed is None
    a = pl.place((10, 10, 5))
    assert a.pallet == 2 and a.closed is None
    a = pl.place((10, 10, 5))  # none fits: 0 and 1 have no room left, the first opened closes
    assert a.closed == 0 and a.pallet == 3 and len(pl.open) == 3


@pytest.mark.parametrize("close,closed", [("space", 1), ("fullest", 0)])
def test_closing_rule_picks_the_pallet_with_least_room_or_the_fullest(close, closed):
    """Pallet 0 holds a 10×10×6 slab (600 packed, 400 of room above it); pallet 1 a plank on
    two posts (260 packed, but its top at 9 everywhere: 100 of room). A 10×10×5 box fits
    neither: ``space`` closes pallet 1, ``fullest`` pallet 0."""
    pl = MultiPalletPlanner(get_policy("br"), 2, "first_fit", close=close)
    a, b = sorted(pl.open, key=lambda p: p.id)
    a.bin.place((10, 10, 6), 0, 0, 0)
    b.bin.place((1, 10, 8), 0, 0, 0)
    b.bin.place((1, 10, 8), 0, 9, 0)
    b.bin.place((10, 10, 1), 0, 0, 0)
    assert (a.bin.packed_volume, b.bin.packed_volume) == (600, 260)
    got = pl.place((10, 10, 5))
    assert got.closed == closed and got.pallet == 2
    assert [p.id for p in pl.closed] == [closed]
    with pytest.raises(ValueError, match="closing rule"):
        MultiPalletPlanner(get_policy("br"), 2, "first_fit", close="oldest")


def test_best_fit_height_and_best_fit_choose_differently():
    """best_fit_height spreads (the lowest top), best_fit concentrates (the fullest)."""
    for choice, want in (("best_fit_height", [1, 1]), ("best_fit", [2, 0])):
        pl = MultiPalletPlanner(get_policy("br"), 2, choice)
        pl.place((10, 10, 3))
        pl.place((10, 10, 3))
        assert [p.bin.n for p in sorted(pl.open, key=lambda p: p.id)] == want, choice


def test_network_best_fit_uses_the_critic(stream):
    pytest.importorskip("torch")
    items, vols = stream[0][:40], stream[1][:40]
    pol = get_policy("pretrained:rs-10")
    pl = MultiPalletPlanner(pol, 2, "best_fit")
    assert pl._judge is not None
    res = pack_stream(pl, items, vols)
    check_invariants(res, items, vols, 2)


def test_lookahead_policy_plans_on_each_pallet(stream, monkeypatch):
    """``brf+fits`` as the per-pallet policy: every decision is its ``plan`` on that pallet's
    own bin (not the bare heuristic's ``act``), and the pallets stay feasible."""
    items, vols = stream
    pol = get_policy("brf+fits")
    seen = []
    plan = pol.plan

    def spy(b, item, mass, heightmap, mask, rule, max_load=None):
        seen.append((b, mass))
        assert np.array_equal(heightmap, b.heightmap) and mask.any()
        return plan(b, item, mass, heightmap, mask, rule, max_load)

    monkeypatch.setattr(pol, "plan", spy)
    pl = MultiPalletPlanner(pol, 2, "first_fit")
    res = pack_stream(pl, items[:80], vols[:80])
    check_invariants(res, items[:80], vols[:80], 2)
    bins = {id(p.bin) for p in res.pallets}
    assert len(seen) >= 80 and {id(b) for b, _ in seen} <= bins
    assert [m for _, m in seen[:3]] == [float(v) for v in vols[:3]]


def test_bad_input():
    br = get_policy("br")
    with pytest.raises(ValueError, match="pallets must be an integer"):
        MultiPalletPlanner(br, 0)
    with pytest.raises(ValueError, match="pallets must be an integer"):
        MultiPalletPlanner(br, 1.5)
    with pytest.raises(ValueError, match="unknown pallet choice"):
        MultiPalletPlanner(br, 2, "worst_fit")
    with pytest.raises(ValueError, match="needs the env bound"):
        MultiPalletPlanner(_Bound(), 2)


class _Bound:
    name = "bound"

    def bind(self, env):
        pass


def test_draw_stream_is_the_sequences_in_a_row():
    items, vols = draw_stream("rs", 100, (10, 10, 10), seed=5)
    assert items.shape == (100, 3) and vols.shape == (100,)
    ss = datasets.generate("rs", 20, (10, 10, 10), 5)
    cat = np.concatenate([sequence_with_volumes(ss, i)[0] for i in range(len(ss))])
    assert np.array_equal(items, cat[:100])
    longer, _ = draw_stream("rs", 300, (10, 10, 10), seed=5)
    assert np.array_equal(longer[:100], items)
    with pytest.raises(ValueError):
        draw_stream("rs", 0, (10, 10, 10), seed=5)


def test_evaluate_pallets_summary():
    s = evaluate_pallets("br", 2, "best_fit", streams=2, length=80, warm=False)["summary"]
    assert len(s["pallets_used"]) == 2 and s["unplaced"] == 0
    assert all(u >= b for u, b in zip(s["pallets_used"], s["lower_bound"]))
    assert s["ratio_mean"] >= 1 and 0 < s["utilization_mean"] <= 1
    assert s["decision_ms_median"] > 0


def test_cli_smoke(tmp_path):
    js = tmp_path / "p.json"
    r = runner.invoke(app, ["pallets", "--pallets", "1,2", "--pallet-choice",
                            "first_fit,best_fit", "--stream", "60", "--streams", "1",
                            "--json", str(js)])
    assert r.exit_code == 0, r.output
    runs = json.loads(js.read_text())["runs"]
    assert [(x["pallets"], x["pallet_choice"]) for x in runs] == [
        (1, "first_fit"), (1, "best_fit"), (2, "first_fit"), (2, "best_fit")]
    for x in runs:
        for k in ("pallets_used", "lower_bound", "ratio_mean", "utilization_mean",
                  "utilization_se", "decision_ms_median", "decision_ms_p99"):
            assert k in x
    r = runner.invoke(app, ["pallets", "--stream", "30", "--streams", "1", "--json", str(js)])
    assert r.exit_code == 0 and json.loads(js.read_text())["pallets"] == 2
    s = json.loads(js.read_text())
    assert s["close"] == "space"
    # not a terminal: the table keeps every cell whole, none cut to an ellipsis
    assert "…" not in r.stdout and "first_fit" in r.stdout
    assert f"{s['ratio_mean']:.3f}±{s['ratio_se']:.3f}" in r.stdout
    r = runner.invoke(app, ["pallets", "--close", "space,fullest", "--stream", "60",
                            "--streams", "1", "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert [x["close"] for x in json.loads(js.read_text())["runs"]] == ["space", "fullest"]
    r = runner.invoke(app, ["pallets", "--policy", "brf+fits", "--stream", "30", "--streams",
                            "1", "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert json.loads(js.read_text())["policy"] == "brf+fits"


@pytest.mark.parametrize("args, msg", [
    (["--pallets", "0"], "pallets must be an integer"),
    (["--pallets", "two"], "pallets must be an integer"),
    (["--pallet-choice", "worst_fit"], "unknown pallet choice"),
    (["--close", "oldest"], "unknown closing rule"),
    (["--dataset", "zz"], "unknown dataset"),
    (["--policy", "genius"], "unknown policy"),
    (["--stream", "0"], "--stream"),
])
def test_cli_bad_input_exit_2(args, msg):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "bpp3d.cli", "pallets", *args],
                       capture_output=True, text=True)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], p.stderr
