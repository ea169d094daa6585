"""Physics-backed commands: physics-check on placement files, audit-stability, the rules
against PyBullet on random small scenes."""

import json

import numpy as np
import pytest

pytest.importorskip("pybullet")

from typer.testing import CliRunner  # noqa: E402

from bpp3d.cli import app  # noqa: E402
from bpp3d.stability.physics import PhysicsChecker  # noqa: E402
from bpp3d.stability.rules import get_rule  # noqa: E402

from helpers import random_bin  # noqa: E402

runner = CliRunner()


def line(placements, bin_=(10, 10, 10)):
    return json.dumps({"bin": list(bin_), "placements": placements, "utilization": 0.0})


def box(pos, size):
    return {"item": list(size), "size": list(size), "pos": list(pos), "orientation": 0}


def test_physics_check_stable_and_tipping(tmp_path):
    f = tmp_path / "p.jsonl"
    ok = [box((0, 0, 0), (3, 2, 2)), box((0, 0, 2), (4, 2, 1))]       # centroid 2 inside [0, 3]
    tip = [box((0, 0, 0), (3, 2, 2)), box((0, 0, 2), (7, 2, 1))]      # centroid 3.5 outside
    f.write_text(line(ok) + "\n" + line(tip) + "\n")
    js = tmp_path / "r.json"
    r = runner.invoke(app, ["physics-check", str(f), "--json", str(js)])
    assert r.exit_code == 0, r.output
    bins = json.loads(js.read_text())["bins"]
    assert bins[0]["first_unstable"] is None
    assert bins[1]["first_unstable"] == 1 and bins[1]["moved_item"] == 1
    assert "1 of 2 bins stable" in r.output


@pytest.mark.parametrize("placements, msg", [
    ([box((0, 0, 0), (3, 3, 3)), box((1, 1, 0), (3, 3, 3))], "placement 1"),   # overlap
    ([box((0, 0, 2), (3, 3, 3))], "placement 0"),                             # floating
    ([box((8, 0, 0), (3, 3, 3))], "placement 0"),                             # outside
])
def test_physics_check_bad_files(tmp_path, placements, msg):
    f = tmp_path / "bad.jsonl"
    f.write_text(line(placements) + "\n")
    r = runner.invoke(app, ["physics-check", str(f)])
    assert r.exit_code == 2 and msg in r.output and "Traceback" not in r.output


def test_physics_check_malformed(tmp_path):
    f = tmp_path / "bad.jsonl"
    f.write_text("{not json\n")
    r = runner.invoke(app, ["physics-check", str(f)])
    assert r.exit_code == 2 and "invalid JSON" in r.output
    r = runner.invoke(app, ["physics-check", str(tmp_path / "missing.jsonl")])
    assert r.exit_code == 2


def test_rules_against_physics_on_random_small_scenes():
    """Most non-floor candidates on random stable scenes get the physics verdict."""
    rng = np.random.default_rng(7)
    tree, agree, n = get_rule("stacking_tree"), 0, 0
    with PhysicsChecker() as ck:
        while n < 60:
            b = random_bin(rng, n_items=int(rng.integers(3, 12)), rule="stacking_tree")
            sc = ck.scene(b)
            if not sc.base_label.stable:
                continue
            item = rng.integers(1, 6, 3)
            free = np.argwhere(get_rule("none").mask(b, item))
            m = tree.mask(b.copy(), item)
            for o, x, y in free[rng.permutation(len(free))[:4]]:
                a, bb = (item[0], item[1]) if o == 0 else (item[1], item[0])
                if b.z_at(int(x), int(y), int(a), int(bb)) == 0:
                    continue
                lab = sc.label((item, int(o), int(x), int(y)))
                agree += bool(m[o, x, y]) == lab.stable
                n += 1
    assert agree / n >= 0.9, (agree, n)


def test_audit_stability_json(tmp_path):
    js = tmp_path / "a.json"
    r = runner.invoke(app, ["audit-stability", "--rules", "heuristic,stacking_tree:tilt_deg=3",
                            "--episodes", "2", "--samples", "20", "--json", str(js)])
    assert r.exit_code == 0, r.output
    a = json.loads(js.read_text())
    for rule in ("heuristic", "stacking_tree:tilt_deg=3"):
        for k in ("utilization_mean", "items_mean", "physics_stable_placements",
                  "estimator_us_per_eval"):
            assert k in a["rules"][rule]
        for k in ("agreement", "false_stable_rate", "false_unstable_rate", "samples"):
            assert k in a["accuracy"][rule]
        assert a["accuracy"][rule]["samples"] == 20
    assert a["physics_ms_per_check"] > 0
    assert a["rules"]["heuristic"]["physics_stable_placements"] == 1.0


def test_physics_rule_by_name():
    from bpp3d.core.bin import Bin

    b = Bin()
    b.place((3, 2, 2), 0, 0, 0)
    r = get_rule("physics")
    assert r.feasible(b, (4, 2, 1), 0, 0, 0) and not r.feasible(b, (7, 2, 1), 0, 0, 0)
    r.close()


def test_env_with_physics_rule():
    from bpp3d.env.env import OnlineBPPEnv

    env = OnlineBPPEnv(stability="physics")
    obs, _ = env.reset(options={"sequence": [[3, 2, 2], [7, 2, 1], [4, 2, 1]]})
    obs, *_ = env.step((0, 0, 0))
    assert obs["mask"][0, 0, 0] == 0  # the 7-long plank would tip over the 3-long post
    env.rule.close()
