"""Stable-Baselines3 interop: sb3-contrib's MaskablePPO on ``bpp3d/OnlineBPP-flat-v0``
(trains, never acts infeasibly), ``SB3Policy`` and ``bpp3d evaluate --policy sb3:F.zip``,
the example script, and the one-line error without the ``sb3`` extra."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import bpp3d  # noqa: F401 - registers the env ids

needs_sb3 = pytest.mark.skipif(importlib.util.find_spec("sb3_contrib") is None,
                               reason="the sb3 extra is not installed")
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "maskable_ppo.py"
STEPS = 20_000  # the budget: enough to beat random by a clear margin


class CountInfeasible(gym.Wrapper):
    """Counts the steps whose action the env found infeasible (``info["invalid"]``)."""

    def __init__(self, env):
        super().__init__(env)
        self.infeasible = self.steps = 0

    def step(self, action):
        out = self.env.step(action)
        self.steps += 1
        self.infeasible += bool(out[4].get("invalid"))
        return out

    def action_masks(self):
        return self.env.unwrapped.action_masks()


def _flat_env():
    return gym.make("bpp3d/OnlineBPP-flat-v0", resolution=10)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A MaskablePPO trained 20k steps on the flat env (the example's settings), its saved
    .zip, and the training env's count of infeasible actions sampled."""
    pytest.importorskip("sb3_contrib")
    import torch
    from sb3_contrib import MaskablePPO

    torch.set_num_threads(1)
    env = CountInfeasible(_flat_env())
    model = MaskablePPO("MultiInputPolicy", env, n_steps=256, batch_size=64, seed=0,
                        device="cpu")
    model.learn(total_timesteps=STEPS)
    path = tmp_path_factory.mktemp("sb3") / "model.zip"
    model.save(path)
    return model, path, env


@needs_sb3
def test_maskable_ppo_trains_on_the_flat_env_and_never_acts_infeasibly(trained):
    model, path, train_env = trained
    assert model.num_timesteps >= STEPS and path.is_file()
    assert train_env.steps >= STEPS and train_env.infeasible == 0
    env = _flat_env()
    steps = unmasked_infeasible = 0
    for ep in range(3):
        obs, info = env.reset(seed=100 + ep)
        done = False
        while not done:
            mask = env.unwrapped.action_masks()
            # the control: the same policy without the mask picks infeasible actions
            free, _ = model.predict(obs, deterministic=False)
            unmasked_infeasible += not mask[int(free)]
            action, _ = model.predict(obs, action_masks=mask, deterministic=False)
            obs, _, terminated, truncated, info = env.step(int(action))
            assert not info.get("invalid"), f"infeasible action {int(action)} at step {steps}"
            steps += 1
            done = terminated or truncated
        assert info["items"] > 0
    assert steps > 10 and unmasked_infeasible > 0


@needs_sb3
def test_sb3_policy_maps_the_flat_action_back_to_o_x_y(trained):
    from bpp3d.agents.registry import get_policy
    from bpp3d.agents.sb3 import SB3Policy

    model, path, _ = trained
    policy = get_policy(f"sb3:{path}")
    assert isinstance(policy, SB3Policy) and policy.grid == (10, 10, 10) and policy.k == 1
    env = _flat_env()
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        flat = env.unwrapped.action_masks()
        a, _ = model.predict(obs, action_masks=flat, deterministic=True)
        o, x, y = policy.act(obs)
        assert (o, x, y) == tuple(int(v) for v in np.unravel_index(int(a), (2, 10, 10)))
        assert obs["mask"][o, x, y]
        obs, _, terminated, _, info = env.step(int(np.ravel_multi_index((o, x, y), (2, 10, 10))))
        assert not info.get("invalid")
        if terminated:
            break

    class Stub:  # any object with SB3's predict: what it gets, and the index it returns
        def predict(self, obs, action_masks=None, deterministic=False):
            self.seen = (obs, action_masks, deterministic)
            return np.array(np.ravel_multi_index((1, 2, 3), (2, 4, 5))), None

    mask = np.zeros((2, 4, 5), dtype=np.uint8)
    mask[1, 2, 3] = 1
    stub = Stub()
    p = SB3Policy(stub)
    obs = {"heightmap": np.zeros((4, 5), np.int32), "boxes": np.array([[1, 1, 1]]),
           "mask": mask}
    assert p.act(obs) == (1, 2, 3)
    seen_obs, seen_mask, det = stub.seen
    assert det is True and seen_mask.dtype == bool and (seen_mask == mask.reshape(-1)).all()
    assert set(seen_obs) == {"heightmap", "boxes", "mask"}


@needs_sb3
def test_sb3_policy_refuses_another_grid_in_one_line(trained):
    from bpp3d.evaluate import evaluate
    from bpp3d.core import datasets

    _, path, _ = trained
    with pytest.raises(ValueError, match=r"plays 10×10×10 bins, not 20×20×20"):
        evaluate(f"sb3:{path}", datasets.generate("rs", 2, 20, 0), episodes=1)


@needs_sb3
def test_the_saved_zip_evaluates_in_process_and_through_the_cli(trained, tmp_path):
    from bpp3d.core import datasets
    from bpp3d.evaluate import evaluate

    _, path, _ = trained
    res = evaluate(f"sb3:{path}", datasets.test_set("rs", 10), episodes=2)
    s = res["summary"]
    assert s["episodes"] == 2 and s["utilization_mean"] > 0 and s["items_mean"] >= 1
    out = tmp_path / "s.json"
    p = subprocess.run([sys.executable, "-m", "bpp3d.cli", "evaluate", "--policy", f"sb3:{path}",
                        "--episodes", "2", "--json", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    cli = json.loads(out.read_text())
    assert cli["episodes"] == 2
    # deterministic: the CLI packs what the adapter packed in this process
    assert cli["utilization_per_episode"] == s["utilization_per_episode"]


@needs_sb3
def test_the_trained_greedy_policy_beats_random_on_50_held_out_sequences(trained):
    from bpp3d.core import datasets
    from bpp3d.evaluate import evaluate

    _, path, _ = trained
    seqs = datasets.test_set("rs", 10)  # held out: the env trains on freshly drawn ones
    got = {p: np.array(evaluate(p, seqs, episodes=50)["summary"]["utilization_per_episode"])
           for p in (f"sb3:{path}", "random")}
    diff = got[f"sb3:{path}"] - got["random"]
    se = diff.std(ddof=1) / np.sqrt(len(diff))
    # measured: 49.5% vs 39.5%, a paired difference of about 5 standard errors
    assert diff.mean() > 0.05 and diff.mean() > 3 * se, (diff.mean(), se)


@needs_sb3
def test_the_example_script_trains_and_saves_a_model_bpp3d_evaluates(tmp_path):
    out = tmp_path / "ex.zip"
    p = subprocess.run([sys.executable, str(EXAMPLE), "--steps", "256", "--n-steps", "128",
                        "--out", str(out)], capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert out.is_file() and "greedy utilization" in p.stdout
    from bpp3d.agents.registry import get_policy

    assert get_policy(f"sb3:{out}").grid == (10, 10, 10)


_NO_SB3 = ("import sys; sys.modules['sb3_contrib'] = None\n"  # `import sb3_contrib` fails
           "from bpp3d.cli import main; sys.argv = ['bpp3d', *sys.argv[1:]]; main()\n")


def test_without_the_sb3_extra_the_error_is_one_line_naming_it(tmp_path):
    (tmp_path / "m.zip").write_bytes(b"PK")
    p = subprocess.run([sys.executable, "-c", _NO_SB3, "evaluate", "--policy", "sb3:m.zip",
                        "--episodes", "1"], capture_output=True, text=True, cwd=tmp_path,
                       timeout=120)
    assert p.returncode == 2, p.stderr
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in p.stderr, p.stderr
    assert "sb3:m.zip" in err[0] and "needs sb3_contrib" in err[0]
    assert "pip install 'bpp3d[sb3]'" in err[0]


@pytest.mark.parametrize("name, words", [("sb3:nope.zip", "no model file"),
                                         ("sb3:bad.zip", "cannot load model")])
def test_a_missing_or_broken_zip_is_one_line(tmp_path, name, words):
    if "bad" in name and importlib.util.find_spec("sb3_contrib") is None:
        pytest.skip("the sb3 extra is not installed")
    (tmp_path / "bad.zip").write_text("not a zip")
    p = subprocess.run([sys.executable, "-m", "bpp3d.cli", "evaluate", "--policy", name,
                        "--episodes", "1"], capture_output=True, text=True, cwd=tmp_path,
                       timeout=120)
    assert p.returncode == 2
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and words in err[0] and "Traceback" not in p.stderr, p.stderr
