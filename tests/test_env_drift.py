"""Placement drift in the environment (``OnlineBPPEnv(drift_cm=..., drift_prob=...)``):
reproducibility, the plain env when off, landings against the bin's state, corrections on a
hand-built scene, and its pass-through to ``bpp3d evaluate`` and ``bpp3d train``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from bpp3d.cli import app
from bpp3d.core.bin import oriented
from bpp3d.env.drift import DriftModel
from bpp3d.env.env import OnlineBPPEnv

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def rollout(env, seed, episodes=2, options=None):
    """Random feasible actions (their own RNG): per step the action, the observation, the
    reward and the info; the first reset is seeded, the later ones continue the stream."""
    rng = np.random.default_rng(1000 + seed)
    out = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed if ep == 0 else None, options=options)
        term = False
        while not term:
            prev = obs
            idx = np.flatnonzero(obs["mask"])
            a = tuple(int(v) for v in np.unravel_index(idx[rng.integers(len(idx))],
                                                          obs["mask"].shape))
            act = np.ravel_multi_index(a, obs["mask"].shape) if env.flat else a
            obs, r, term, trunc, info = env.step(act)
            assert not info.get("invalid")
            out.append({"action": a, "prev": prev, "obs": obs, "reward": r, "info": info,
                        "boxes": env.state.bin.boxes[:env.state.bin.n].copy()})
    return out


def same(t1, t2) -> bool:
    if len(t1) != len(t2):
        return False
    for s1, s2 in zip(t1, t2):
        if s1["action"] != s2["action"] or s1["reward"] != s2["reward"] \
                or s1["info"] != s2["info"] or not np.array_equal(s1["boxes"], s2["boxes"]):
            return False
        if any(not np.array_equal(s1["obs"][k], s2["obs"][k])
               for k in ("heightmap", "boxes", "mask")):
            return False
    return True


# -- options ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, msg", [
    ({"drift_cm": -1.0}, "drift_cm must be a finite number ≥ 0"),
    ({"drift_cm": float("nan")}, "drift_cm must be a finite number ≥ 0"),
    ({"drift_prob": 1.5}, r"drift_prob must be in \[0, 1\]"),
    ({"drift_prob": -0.1}, r"drift_prob must be in \[0, 1\]"),
    ({"corrections": -1}, "corrections must be an integer ≥ 0"),
    ({"corrections": 1.5}, "corrections must be an integer ≥ 0"),
])
def test_bad_drift_options_are_one_line_value_errors(kw, msg):
    with pytest.raises(ValueError, match=msg) as e:
        OnlineBPPEnv(**kw)
    assert "\n" not in str(e.value)


def test_offsets_are_whole_cells_with_the_continuous_drifts_mean():
    """Stochastic rounding: E|dx| = E|u| = D/2, also below one cell (D = 0.5: a box is one
    cell off in x with probability E|u| = 0.25); mean 0; nothing drawn beyond ±⌈D⌉."""
    rng = np.random.default_rng(0)
    for D in (0.5, 2.3):
        m = DriftModel(D * 10, 1.0)  # on a 10-cell side, D cells are 10·D cm
        assert m.cells(10) == pytest.approx(D)
        d = np.array([m.offset(rng, m.cells(10)) for _ in range(20_000)])
        assert d.dtype.kind == "i" and np.abs(d).max() <= np.ceil(D)
        assert np.abs(d).mean() == pytest.approx(D / 2, abs=0.02)
        assert abs(d.mean()) < 0.03
    d = np.array([DriftModel(5.0, 1.0).offset(rng, 0.5)[0] for _ in range(20_000)])
    assert np.mean(d != 0) == pytest.approx(0.25, abs=0.015)
    d = np.array([DriftModel(50.0, 0.3).offset(rng, 5.0) for _ in range(20_000)])
    assert np.mean(d.any(axis=1)) == pytest.approx(0.3 * (1 - 0.1 ** 2), abs=0.015)


# -- reproducibility and the plain env --------------------------------------------------------
def test_check_env_with_drift():
    from gymnasium.utils.env_checker import check_env

    for space in ("multidiscrete", "flat"):  # includes its reset(seed=...) determinism checks
        check_env(OnlineBPPEnv(drift_cm=20.0, drift_prob=0.5, action_space=space),
                  skip_render_check=True)


def test_same_seed_same_trajectory_and_drifts():
    kw = dict(drift_cm=20.0, drift_prob=0.5)
    t1, t2 = rollout(OnlineBPPEnv(**kw), 3), rollout(OnlineBPPEnv(**kw), 3)
    assert same(t1, t2)
    assert any(s["info"]["drift"] != [0, 0] for s in t1)
    # the same sequence and actions' RNG, another seed: other drifts
    seq = {"sequence": [[2, 2, 2], [3, 2, 1], [1, 4, 2], [2, 3, 3]] * 6}
    a = rollout(OnlineBPPEnv(**kw), 3, 1, seq)
    b = rollout(OnlineBPPEnv(**kw), 4, 1, seq)
    assert same(a, rollout(OnlineBPPEnv(**kw), 3, 1, seq)) and not same(a, b)


@pytest.mark.parametrize("kw", [dict(drift_cm=5.0, drift_prob=0.0),
                                dict(drift_cm=0.0, drift_prob=0.7),
                                dict(drift_cm=5.0, drift_prob=0.0, corrections=0)])
def test_no_drift_is_the_plain_env(kw):
    """Nothing drawn: the same sequences (the generator shares np_random), the same steps."""
    for seed in (0, 1):
        for flat in (False, True):
            space = "flat" if flat else "multidiscrete"
            plain = OnlineBPPEnv(action_space=space, lookahead=2)
            off = OnlineBPPEnv(action_space=space, lookahead=2, **kw)
            t1, t2 = rollout(plain, seed, 3), rollout(off, seed, 3)
            assert same(t1, t2)
            assert all(s["info"]["drift"] == [0, 0] and s["info"]["corrections"] == 0
                       for s in t2)


@pytest.mark.parametrize("kw", [{}, dict(drift_cm=5.0, drift_prob=0.0),
                                dict(drift_cm=0.0, drift_prob=1.0)])
def test_without_drift_a_step_draws_nothing(kw):
    """As before drift existed: a step leaves np_random alone (the plain env's sequences)."""
    env = OnlineBPPEnv(**kw)
    obs, _ = env.reset(seed=5)
    term = False
    while not term:
        state = env.np_random.bit_generator.state
        a = np.unravel_index(np.flatnonzero(obs["mask"])[0], obs["mask"].shape)
        obs, _, term, _, _ = env.step(a)
        assert env.np_random.bit_generator.state == state
    on = OnlineBPPEnv(drift_cm=5.0, drift_prob=0.1)
    obs, _ = on.reset(seed=5)
    state = on.np_random.bit_generator.state
    on.step(np.unravel_index(np.flatnonzero(obs["mask"])[0], obs["mask"].shape))
    assert on.np_random.bit_generator.state != state  # (the check can fail)


# -- landings ---------------------------------------------------------------------------------
def heightmap_of(bin_):
    hm = np.zeros((bin_.L, bin_.W), dtype=np.int32)
    for x, y, z, a, b, c in bin_.boxes[:bin_.n]:
        assert z == hm[x:x + a, y:y + b].max()  # it came down on what is under it
        hm[x:x + a, y:y + b] = z + c
    return hm


def test_drifted_boxes_land_off_target_on_feasible_lps_and_the_state_follows():
    env = OnlineBPPEnv(drift_cm=20.0, drift_prob=1.0, lookahead=2)  # D = 2 cells
    traj = rollout(env, 0, 3)
    offs = [s["info"]["drift"] for s in traj]
    assert np.mean([d != [0, 0] for d in offs]) > 0.4
    assert max(max(abs(v) for v in d) for d in offs) == 2
    corrected = 0
    for s in traj:
        o, x, y = s["action"]
        dx, dy = s["info"]["drift"]
        bx = s["boxes"][-1]
        assert (bx[0], bx[1]) == (x + dx, y + dy)  # the bin holds the box where it landed
        assert tuple(bx[3:5]) == oriented(s["prev"]["boxes"][0], o)[:2]
        assert s["prev"]["mask"][o, x + dx, y + dy]  # and the landing was feasible
        assert 0 <= s["info"]["corrections"] <= env.drift.corrections + 1
        corrected += s["info"]["corrections"] > 0
        # the observation is the real state: heightmap from the boxes, mask for it
        hm = s["obs"]["heightmap"]
        assert np.array_equal(hm, heightmap_of(_bin_from(s["boxes"])))
    assert corrected > 0
    # the last step's observation against the env's own bin and rule
    b = env.state.bin
    assert np.array_equal(traj[-1]["obs"]["heightmap"], b.heightmap)
    assert np.array_equal(traj[-1]["obs"]["heightmap"], heightmap_of(b))


def _bin_from(boxes):
    from bpp3d.core.bin import Bin

    b = Bin(10, 10, 10)
    b.boxes[:len(boxes)] = boxes
    b.n = len(boxes)
    return b


class Scripted:
    """The robot's offsets, in order (replaces DriftModel.offset)."""

    def __init__(self, offsets):
        self.offsets, self.calls = list(offsets), 0

    def __call__(self, rng, D):  # (set on the class, an object is not bound: no self)
        self.calls += 1
        return self.offsets.pop(0)


def scene(monkeypatch, offsets, first, corrections=3):
    """A 10×10×10 bin holding ``first`` (item, x) on the floor, then a 2×10×1 box planned at
    LP (0, 0): its landings come from ``offsets`` (the first is the first box's)."""
    script = Scripted([(0, 0)] + list(offsets))
    monkeypatch.setattr(DriftModel, "offset", script)
    env = OnlineBPPEnv(drift_cm=50.0, drift_prob=1.0, corrections=corrections)
    item, x = first
    obs, _ = env.reset(seed=0, options={"sequence": [item, [2, 10, 1], [1, 1, 1]]})
    obs, _, _, _, info = env.step((0, x, 0))
    assert info["drift"] == [0, 0] and env.state.bin.boxes[0][0] == x
    return env, obs, script


def test_a_landing_half_on_a_taller_neighbour_is_corrected(monkeypatch):
    """A 1-cell column at x = 2: the box planned at x = 0 and drifted by +1 rests on it by
    half its bottom (its centroid over the column's edge): unstable, taken back, placed again."""
    env, obs, script = scene(monkeypatch, [(1, 0), (0, 0)], ([1, 10, 1], 2))
    assert obs["mask"][0, 0, 0] and not obs["mask"][0, 1, 0]  # planned stands, landing not
    obs, r, term, _, info = env.step((0, 0, 0))
    assert info["corrections"] == 1 and info["drift"] == [0, 0] and script.calls == 3
    assert tuple(env.state.bin.boxes[1][:3]) == (0, 0, 0)
    assert r == pytest.approx(10 * 20 / 1000)


def test_after_the_last_correction_the_box_goes_exactly_to_its_plan(monkeypatch):
    env, obs, script = scene(monkeypatch, [(1, 0)] * 3, ([1, 10, 1], 2), corrections=2)
    obs, _, _, _, info = env.step((0, 0, 0))
    assert info["corrections"] == 3 and info["drift"] == [0, 0] and script.calls == 1 + 3
    assert tuple(env.state.bin.boxes[1][:3]) == (0, 0, 0)
    env, obs, script = scene(monkeypatch, [(1, 0)], ([1, 10, 1], 2), corrections=0)
    obs, _, _, _, info = env.step((0, 0, 0))
    assert info["corrections"] == 1 and tuple(env.state.bin.boxes[1][:3]) == (0, 0, 0)


def test_a_landing_over_the_bins_top_is_corrected(monkeypatch):
    env, obs, _ = scene(monkeypatch, [(1, 0), (1, 0), (-3, 0)], ([8, 10, 10], 2))
    assert not obs["mask"][0, 1, 0]  # on the full-height block: over the top
    obs, _, _, _, info = env.step((0, 0, 0))
    assert info["corrections"] == 2 and info["drift"] == [0, 0]  # -3: the pallet's edge


def test_a_box_may_land_on_a_taller_neighbour_where_it_stands(monkeypatch):
    env, obs, _ = scene(monkeypatch, [(2, 0)], ([2, 10, 1], 2))
    obs, _, _, _, info = env.step((0, 0, 0))
    assert info["drift"] == [2, 0] and info["corrections"] == 0
    assert tuple(env.state.bin.boxes[1][:3]) == (2, 0, 1)  # on top of the first box
    assert obs["heightmap"][2:4].tolist() == [[2] * 10] * 2
    assert obs["heightmap"][:2].sum() == 0
    assert np.array_equal(obs["mask"], env.rule.mask(env.state.bin, (1, 1, 1)))


def test_the_pallets_edge_stops_a_box(monkeypatch):
    env, obs, _ = scene(monkeypatch, [(-2, 5)], ([1, 10, 1], 2))
    obs, _, _, _, info = env.step((0, 0, 0))  # the 2×10 box cannot move in y either
    assert info["drift"] == [0, 0] and info["corrections"] == 0


# -- evaluate and train -----------------------------------------------------------------------
def test_evaluate_with_drift_is_reproducible_and_drifts():
    from bpp3d.core import datasets
    from bpp3d.evaluate import evaluate

    ss = datasets.generate("rs", 3, 10, 7)
    r1 = evaluate("br", ss, drift_cm=20.0, drift_prob=1.0, warm=False)["summary"]
    r2 = evaluate("br", ss, drift_cm=20.0, drift_prob=1.0, warm=False)["summary"]
    r0 = evaluate("br", ss, warm=False)["summary"]
    keys = ("utilization_per_episode", "items_per_episode", "drifted_share",
            "corrections_per_episode")
    assert [r1[k] for k in keys] == [r2[k] for k in keys]
    r3 = evaluate("br", ss, drift_cm=20.0, drift_prob=1.0, warm=False, workers=2)["summary"]
    assert [r1[k] for k in keys] == [r3[k] for k in keys]  # seeded per episode, not process
    assert r1["drift_cm"] == 20.0 and r1["drifted_share"] > 0.4
    assert r0["drift_prob"] == 0.0 and "drifted_share" not in r0
    assert r1["utilization_per_episode"] != r0["utilization_per_episode"]
    with pytest.raises(ValueError, match="drift_prob"):
        evaluate("br", ss, drift_cm=5.0, drift_prob=2.0)


def test_cli_evaluate_with_drift(tmp_path):
    js = tmp_path / "r.json"
    r = run("evaluate", "--policy", "br", "--episodes", "2", "--drift-cm", "5",
            "--drift-prob", "0.2", "--json", js)
    assert r.exit_code == 0, r.output
    s = json.loads(js.read_text())
    assert s["drift_cm"] == 5.0 and s["drift_prob"] == 0.2 and s["episodes"] == 2
    assert 0 <= s["drifted_share"] <= 1 and "corrections_per_episode" in s
    assert "drift ±5 cm p=0.2" in r.output


@pytest.mark.parametrize("cmd", [["evaluate", "--policy", "br", "--episodes", "1"],
                                 ["train", "--steps", "8", "--out", "run"]])
@pytest.mark.parametrize("flags, msg", [(["--drift-cm", "-5"], "drift_cm must be"),
                                        (["--drift-prob", "1.5"], "drift_prob must be")])
def test_cli_bad_drift_is_one_line(tmp_path, monkeypatch, cmd, flags, msg):
    monkeypatch.chdir(tmp_path)
    r = run(*cmd, *flags)
    assert r.exit_code == 2 and "Traceback" not in r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and msg in lines[0]
    assert not (tmp_path / "run").exists()


def test_train_with_drift_records_it_and_resume_keeps_it(tmp_path, monkeypatch):
    """test_cli's train smoke test (a2c, 4 envs, a few hundred steps), smaller nets: the
    rollout envs and the held-out evaluations drift, the checkpoint records it."""
    from bpp3d import evaluate as E
    from bpp3d.agents.actor_critic import train as T

    seen, real = [], E.evaluate

    def spy(*a, **kw):
        seen.append((kw.get("drift_cm"), kw.get("drift_prob")))
        return real(*a, **kw)

    monkeypatch.setattr(E, "evaluate", spy)
    out = tmp_path / "run"
    args = ["train", "--algo", "a2c", "--steps", "400", "--envs", "4", "--eval-every", "400",
            "--eval-episodes", "2", "--channels", "8", "--hidden", "16", "--reward-beta", "0",
            "--out", out]
    r = run(*args, "--drift-cm", "10", "--drift-prob", "0.5")
    assert r.exit_code == 0, r.output
    ck = T.load_checkpoint(out / "checkpoint.pt")
    assert ck["config"]["drift_cm"] == 10.0 and ck["config"]["drift_prob"] == 0.5
    assert seen and set(seen) == {(10.0, 0.5)}
    envs = T._load_envs(out / "envs.pkl", 400)
    assert all(e.drift == DriftModel(10.0, 0.5) for e in envs.envs)
    r = run(*args[:4], "800", *args[5:], "--resume")  # without the drift flags
    assert r.exit_code == 0 and "800 steps" in r.output, r.output
    ck = T.load_checkpoint(out / "checkpoint.pt")
    assert ck["state"]["step"] == 800
    assert ck["config"]["drift_cm"] == 10.0 and ck["config"]["drift_prob"] == 0.5
    assert all(e.drift.active for e in T._load_envs(out / "envs.pkl", 800).envs)
