"""The env and the planner as the Python ecosystem meets them: Gymnasium's and SB3's env
checkers on every registered id, and one planner behind three doors — the same seed and
sequence give the same placements through ``gym.make``, ``bpp3d.Packer`` and ``bpp3d serve``."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import bpp3d  # noqa: F401 - registers the env ids
from bpp3d import Packer, PackerError
from bpp3d.agents.registry import get_policy
from bpp3d.service.client import ServiceClient

IDS = sorted(k for k in gym.registry if k.startswith("bpp3d/"))
CELL_CM = 10


def test_every_id_is_registered_by_import_bpp3d():
    assert {"bpp3d/OnlineBPP-v0", "bpp3d/OnlineBPP-flat-v0"} <= set(IDS)


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env_passes_for_every_id(env_id):
    env = gym.make(env_id)
    gym_check_env(env.unwrapped, skip_render_check=True)
    gym_check_env(gym.make(env_id, resolution=20, sequences="cut2", lookahead=3).unwrapped,
                  skip_render_check=True)


# SB3's checker also gives advice as UserWarnings. These are about shapes its default
# extractors do not special-case: MultiInputPolicy flattens the 2-D `heightmap` and `boxes`,
# the {0, 1} `mask` (not an image: its bounds are not [0, 255]) and the multi-pallet env's
# N×L×W int32 `heightmaps` (not an image: not uint8), which is what we want.
SB3_ADVICE = ("has an unconventional shape", "is an image but the upper and lower bounds",
              "minimal resolution for an image", "is an image but its `dtype` is (int32)")


@pytest.mark.skipif(importlib.util.find_spec("stable_baselines3") is None,
                    reason="the sb3 extra is not installed")
@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env_passes_for_every_id(env_id):
    import warnings

    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        sb3_check_env(gym.make(env_id).unwrapped, warn=True)
    other = [str(w.message) for w in seen
             if not any(a in str(w.message) for a in SB3_ADVICE)]
    assert not other, other


# --------------------------------------------------- one planner behind three doors
def _through_the_env(policy: str, seed: int):
    """Play one episode of ``bpp3d/OnlineBPP-v0`` (10×10×10) with ``policy``: the boxes it
    saw (cells) and the (o, x, y) it chose for each."""
    env = gym.make("bpp3d/OnlineBPP-v0", resolution=10, sequences="rs")
    pol = get_policy(policy)
    obs, _ = env.reset(seed=seed)
    boxes, actions = [], []
    while True:
        a = tuple(int(v) for v in pol.act(obs))
        box = [int(v) for v in obs["boxes"][0]]
        obs, _, terminated, truncated, info = env.step(np.array(a))
        if info.get("invalid"):
            break
        boxes.append(box)
        actions.append(a)
        if terminated or truncated:
            break
    return boxes, actions


def _through_the_packer(policy: str, boxes):
    packer = Packer(policy=policy, plan_on="grid", warm_up=False)
    out = []
    for b in boxes:
        cm = [CELL_CM * v for v in b]
        try:
            pl = packer.plan([cm])
        except PackerError as e:
            assert e.code == "no_fit"
            break
        out.append((pl.orientation, *pl.cell))
        packer.place(cm, pl)
    return out


def _through_serve(policy: str, boxes):
    proc = subprocess.Popen([sys.executable, "-m", "bpp3d.cli", "serve", "--port", "0",
                             "--policy", policy, "--plan-on", "grid"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("listening"), (line, proc.stderr.read())
        out = []
        with ServiceClient("127.0.0.1", int(line.split()[1])) as c:
            c.call("open", pallet="p", bin_cm=[10 * CELL_CM] * 3, cell_cm=CELL_CM)
            for b in boxes:
                cm = [CELL_CM * v for v in b]
                r = c.request({"op": "plan", "pallet": "p", "items_cm": [cm]})
                if not r["ok"]:
                    assert r["code"] == "no_fit", r
                    break
                out.append((r["orientation"], *r["cell"]))
                assert c.call("place", pallet="p", item_cm=cm, pos_cm=r["pos_cm"],
                              orientation=r["orientation"])["stable"]
        return out
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@pytest.mark.parametrize("policy", ["br", "pretrained:rs-10"])
def test_the_same_sequence_gets_the_same_placements_through_env_packer_and_serve(policy):
    if policy.startswith("pretrained"):
        pytest.importorskip("torch")
    for seed in (0, 3):
        boxes, actions = _through_the_env(policy, seed)
        assert len(actions) >= 10
        assert _through_the_packer(policy, boxes) == actions
        if seed == 0:  # one server start per policy: the TCP door plans the same
            assert _through_serve(policy, boxes) == actions
