"""Fragile cartons (issue 26): the item model, the env's load limits, the recorded
``max_load`` and the physics replay's load check (Bullet's top loads against the limits)."""

import json

import numpy as np
import pytest

from bpp3d.core.bin import Bin
from bpp3d.core.items import Fragile
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.stability.rules import get_rule


def test_fragile_draw_is_seeded_and_within_its_range():
    m = np.linspace(1.0, 50.0, 400)
    f = Fragile(0.3, 0.5, 3.0)
    a = f.max_loads(m, np.random.default_rng(7))
    b = f.max_loads(m, np.random.default_rng(7))
    assert np.array_equal(a, b)
    fin = np.isfinite(a)
    assert 0.2 < fin.mean() < 0.4
    assert ((a[fin] >= 0.5 * m[fin]) & (a[fin] <= 3.0 * m[fin])).all()
    assert not np.array_equal(a, f.max_loads(m, np.random.default_rng(8)))
    assert Fragile.of(None) is None and Fragile.of((0, 1, 2)) is None
    assert Fragile.of((1, 2, 2)).max_loads([3.0], np.random.default_rng(0)).tolist() == [6.0]
    for bad in [(2, 1, 0), (0.5, 2, 1), (-0.1, 1, 2), (0.5, -1, 1)]:
        with pytest.raises(ValueError):
            Fragile(*bad)


def test_default_episodes_unchanged_and_fragile_draws_after_the_masses():
    plain, off = OnlineBPPEnv(), OnlineBPPEnv(fragile=(0.0, 1.0, 2.0))
    plain.reset(seed=5)
    off.reset(seed=5)
    assert plain.state.max_loads is None and off.state.max_loads is None
    assert (plain.state.sequence == off.state.sequence).all()
    assert plain.np_random.bit_generator.state == off.np_random.bit_generator.state
    dense = OnlineBPPEnv(density=(0.5, 2.0))
    frag = OnlineBPPEnv(density=(0.5, 2.0), fragile=(0.3, 0.5, 3.0))
    dense.reset(seed=9)
    frag.reset(seed=9)
    assert (dense.state.sequence == frag.state.sequence).all()
    assert np.array_equal(dense.state.masses, frag.state.masses)
    again = OnlineBPPEnv(density=(0.5, 2.0), fragile=(0.3, 0.5, 3.0))
    again.reset(seed=9)
    assert np.array_equal(again.state.max_loads, frag.state.max_loads)


def test_env_places_each_box_with_its_max_load_and_the_mask_enforces_it():
    seq = [[5, 5, 2], [5, 5, 2]]
    opts = {"sequence": seq, "masses": [10.0, 100.0], "max_loads": [20.0, np.inf]}
    env = OnlineBPPEnv()
    obs, _ = env.reset(options=opts)
    obs, *_ = env.step((0, 0, 0))
    assert env.state.bin.max_load[0] == 20.0 and env.state.bin.limited()
    assert not obs["mask"][0, 0, 0] and obs["mask"][0, 5, 0]   # 100 on a 20-limit: no
    nolim = OnlineBPPEnv(stability="stacking_tree:load_limits=0")
    nolim.reset(options=opts)
    obs, *_ = nolim.step((0, 0, 0))
    assert obs["mask"][0, 0, 0]
    with pytest.raises(ValueError):
        env.reset(options=dict(opts, max_loads=[1.0]))


def test_recorded_placements_carry_finite_max_loads():
    from bpp3d.agents.registry import get_policy
    from bpp3d.evaluate import run_episode

    seq = np.array([[2, 2, 2], [3, 2, 1], [1, 1, 4], [2, 3, 2]], dtype=np.int32)
    vol = np.prod(seq.astype(float), axis=1)
    env = OnlineBPPEnv(fragile=(0.5, 0.5, 3.0))
    r = run_episode(env, get_policy("dblf"), seq, vol, record=True, seed=3)
    lim = env.state.max_loads[:len(r.placements)]
    assert [p.get("max_load", np.inf) for p in r.placements] == pytest.approx(lim.tolist())
    assert all("mass" not in p for p in r.placements)  # uniform density: by volume


def _heavy_on_fragile(rule) -> Bin:
    """A fragile 5×5×2 box (mass 10, max_load 20) and a heavy 5×5×2 (mass 100) at the first
    LP ``rule`` allows, from the corner above the fragile one."""
    b = Bin()
    b.place((5, 5, 2), 0, 0, 0, mass=10.0, max_load=20.0)
    m = rule.mask(b, (5, 5, 2), mass=100.0)
    o, x, y = np.argwhere(m)[0]
    b.place((5, 5, 2), o, x, y, mass=100.0)
    return b


def _jsonl(tmp_path, b: Bin):
    p = tmp_path / "p.jsonl"
    p.write_text(json.dumps({"bin": list(b.size), "placements": [q.to_dict() for q in
                                                                b.placements()],
                             "utilization": b.utilization}) + "\n")
    return p


def test_physics_check_reports_a_violation_without_limits_and_none_with(tmp_path):
    pytest.importorskip("pybullet")
    from typer.testing import CliRunner

    from bpp3d.cli import app
    from bpp3d.stability.physics import check_record_loads, load_placements_jsonl

    off = _heavy_on_fragile(get_rule("stacking_tree:load_limits=0"))
    on = _heavy_on_fragile(get_rule("stacking_tree"))
    assert tuple(off.boxes[1, :3]) == (0, 0, 2) and off.boxes[1, 2] == 2
    assert on.boxes[1, 2] == 0                                   # beside it, on the floor
    recs = load_placements_jsonl(_jsonl(tmp_path, off))
    assert recs[0]["placements"][0]["max_load"] == 20.0          # the file round-trips
    lc = check_record_loads(recs[0])
    assert lc.limited == 1 and lc.over_boxes == (0,) and lc.over_tol_boxes == (0,)
    assert lc.loads[0] == pytest.approx(100.0, rel=0.05) and lc.stands
    runner = CliRunner()
    res = runner.invoke(app, ["physics-check", str(_jsonl(tmp_path, off)), "--json",
                              str(tmp_path / "off.json")])
    assert res.exit_code == 0, res.output
    assert "1 of 1 boxes with a load limit over it in Bullet, 1 by more than 5%" in res.output
    assert json.loads((tmp_path / "off.json").read_text())["bins"][0]["over_limit"] == [0]
    res = runner.invoke(app, ["physics-check", str(_jsonl(tmp_path, on))])
    assert res.exit_code == 0, res.output
    assert "0 of 1 boxes with a load limit over it in Bullet, 0 by more than 5%" in res.output


def test_cli_rejects_bad_density_and_fragile():
    from typer.testing import CliRunner

    from bpp3d.cli import app

    runner = CliRunner()
    for args in (["--fragile", "2,1,0"], ["--fragile", "0.3,1"], ["--density", "2,1"],
                 ["--density", "a,b"]):
        res = runner.invoke(app, ["evaluate", "--episodes", "1", *args])
        assert res.exit_code == 2, (args, res.output)
        assert res.output.strip().startswith("error:") and len(res.output.strip().split(
            "\n")) == 1


def test_load_factor_is_a_safety_factor_on_the_limits():
    b = Bin()
    b.place((5, 5, 2), 0, 0, 0, mass=10.0, max_load=20.0)
    for factor, m, ok in [(1.0, 20.0, True), (1.0, 21.0, False), (0.8, 16.0, True),
                          (0.8, 17.0, False)]:
        r = get_rule(f"stacking_tree:load_factor={factor}")
        assert bool(r.mask(b, (5, 5, 2), mass=m)[0, 0, 0]) == ok, (factor, m)
        assert r.feasible(b, (5, 5, 2), 0, 0, 0, mass=m) == ok
    with pytest.raises(ValueError):
        get_rule("stacking_tree:load_factor=0")
